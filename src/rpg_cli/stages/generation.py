"""A plain single-view generation from the run's random noise R, for the VGGT + ICP anchor
(method.md §4: the anchor is a single-view DiT sample on the reference view from the run's noise R).

Imports: `conditioning` (the condition), `extract` (latents → mesh), `model_configs`; none of them
imports this module or `reconstruct`, which calls it, so the stage modules' import graph stays acyclic.
"""

from __future__ import annotations

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.flow.noise_init import draw_noise
from rpg_cli.flow.solvers import sample, uniform_grid
from rpg_cli.stages.common import StageContext
from rpg_cli.stages.conditioning import build_context
from rpg_cli.stages.extract import latents_to_mesh
from rpg_cli.stages.model_configs import latent_tokens, shape_config


def generate_single_view(ctx: StageContext, seg: Artifact) -> torch.Tensor:
    """DiT-space latents `[T, C]` sampled from R on the condition view alone (a multi-view DiT gets the
    view with zero rays: the cameras are not canonical yet)."""
    from rpg_cli.models.hunyuan.velocity import make_velocity

    p = ctx.params
    model = ctx.shape_model()
    R = draw_noise(latent_tokens(ctx), shape_config(ctx).embed_dim, p.seed).to(ctx.device)
    context = build_context(ctx, seg, None, "single", p.cond_view)
    v = make_velocity(model.dit, context, guidance=p.guidance)
    return sample(v, R[None], uniform_grid(p.steps), order=p.order)[0]


def decode_mesh_points(ctx: StageContext, z: torch.Tensor, n: int = 20_000) -> np.ndarray:
    """Surface samples `[n, 3]` of the mesh decoded from latents `z [T, C]` (coarse grid: an anchor)."""
    from rpg_cli.metrics.sampling import sample_surface

    params = {"octree_resolution": 96, "hierarchical": False, "band": 0.95, "bounds": 1.01, "level": 0.0,
              "keep_floaters": False, "max_faces": None}
    v, f, _, _ = latents_to_mesh(ctx, z, params)
    pts, _ = sample_surface(v.numpy(), f.numpy(), n=n, seed=0)
    return pts
