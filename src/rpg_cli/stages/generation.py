"""A plain single-view generation from the run's random noise R, for the VGGT + ICP anchor
(method.md §4: the anchor is a single-view DiT sample on the reference view from the run's noise R)."""

from __future__ import annotations

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.flow.noise_init import draw_noise
from rpg_cli.flow.solvers import sample, uniform_grid
from rpg_cli.stages.common import StageContext


def generate_single_view(ctx: StageContext, seg: Artifact) -> torch.Tensor:
    """DiT-space latents `[T, C]` sampled from R on the condition view alone."""
    from rpg_cli.models.hunyuan.velocity import make_velocity
    from rpg_cli.stages.conditioning import build_context
    from rpg_cli.stages.model_configs import shape_config

    p = ctx.params
    model = ctx.shape_model()
    cfg = shape_config(ctx)
    R = draw_noise(cfg.num_latents, cfg.embed_dim, p.seed).to(ctx.device)
    cond = model.conditioner
    images = torch.from_numpy(np.asarray(seg["cond_images"], np.float32)).to(ctx.device)
    with torch.no_grad():
        if cond.multiview:
            # the reference view with no usable rays yet (cameras are not canonical): zero rays
            n_patch = (images.shape[-1] // cond.patch_size) ** 2
            rays = torch.zeros(1, 1, n_patch, 6, device=ctx.device)
            context = cond(images[p.cond_view : p.cond_view + 1][None], rays)
        else:
            context = cond(images[None], view_index=p.cond_view)
    v = make_velocity(model.dit, context, guidance=p.guidance)
    return sample(v, R[None], uniform_grid(p.steps), order=p.order)[0]


def decode_mesh_points(ctx: StageContext, z: torch.Tensor, n: int = 20_000) -> np.ndarray:
    """Surface samples `[n, 3]` of the mesh decoded from latents `z [T, C]` (coarse grid: an anchor)."""
    from rpg_cli.metrics.sampling import sample_surface
    from rpg_cli.stages.extract import latents_to_mesh

    params = {"octree_resolution": 96, "hierarchical": False, "band": 0.95, "bounds": 1.01, "level": 0.0,
              "keep_floaters": False, "max_faces": None}
    v, f, _ = latents_to_mesh(ctx, z, params)
    pts, _ = sample_surface(v.numpy(), f.numpy(), n=n, seed=0)
    return pts
