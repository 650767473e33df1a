"""8. extract: latents → SDF (positive inside) on the grid over [-1.01, 1.01]³, decoded coarse-to-fine
near the surface, then marching cubes at 0; small floating fragments removed, optional decimation."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.stages.common import StageContext, StageOutput

FLOATER_FRACTION = 0.02
"""Components with fewer than this fraction of the faces are floaters."""


def inputs(p) -> tuple[str, ...]:
    return ("denoise",)


def params(p, ctx: StageContext) -> dict[str, Any]:
    from rpg_cli.stages.model_configs import shape_config

    return {
        "octree_resolution": p.octree_resolution,
        "band": shape_config(ctx).decode_band,
        "hierarchical": p.hierarchical,
        "bounds": 1.01,
        "level": 0.0,
        "keep_floaters": p.keep_floaters,
        "max_faces": p.max_faces,
    }


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {"shape": ctx.identity("shape"), "shape_dtype": ctx.dtype("shape")}


def latents_to_mesh(ctx: StageContext, z_scaled: torch.Tensor, params: Mapping[str, Any]):
    """DiT-space latents `[T, C]` → (vertices [V, 3], faces [F, 3], decoder queries)."""
    from rpg_cli.mesh.budget import decode_batch_size
    from rpg_cli.mesh.marching import decimate, extract_mesh, remove_floaters
    from rpg_cli.mesh.volume import decode_dense, decode_hierarchical

    model = ctx.shape_model()
    vae = model.vae
    dtype = next(vae.parameters()).dtype
    with torch.no_grad():
        tokens = vae.decode((z_scaled / float(model.scale_factor)).to(ctx.device, dtype)[None])
    fn = vae.sdf_fn(tokens)
    R = int(params["octree_resolution"])
    # chunks of the grid sized to the free GPU memory on CUDA (8000 points on the CPU): same values either way
    cfg = vae.config
    batch = decode_batch_size(ctx.device, cfg.width // cfg.geo_decoder_downsample_ratio,
                              cfg.heads // cfg.geo_decoder_downsample_ratio, tokens.shape[1], tokens.element_size())
    if params["hierarchical"]:
        vol = decode_hierarchical(fn, R, bounds=params["bounds"], level=params["level"], band=params.get("band", 0.95),
                                  batch_size=batch)
    else:
        vol = decode_dense(fn, R, bounds=params["bounds"], batch_size=batch)
    v, f = extract_mesh(vol.grid, bounds=params["bounds"], level=params["level"])
    if not params["keep_floaters"]:
        v, f = remove_floaters(v, f, keep=FLOATER_FRACTION)
    if params["max_faces"]:
        v, f = decimate(v, f, int(params["max_faces"]))
    return v, f, vol.num_queries


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    z = torch.from_numpy(np.asarray(inputs["denoise"]["z_data"], np.float32))
    v, f, queries = latents_to_mesh(ctx, z, params)
    return StageOutput(
        arrays={"vertices": v.numpy().astype(np.float32), "faces": f.numpy().astype(np.int64)},
        meta={"decoder_queries": int(queries), "faces": int(f.shape[0])},
    )
