"""The DiT's image condition for a run: DINO tokens of the views ⊕ Plücker rays (method.md §5).

Shared by `invert` and `denoise` (and the anchor of `reconstruct --align anchor-icp`), so both
directions of the flow see exactly the same condition.
"""

from __future__ import annotations

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.geometry.crop import box_affine
from rpg_cli.stages.common import StageContext


def conditioning_params(p, ctx: StageContext) -> dict:
    """The parameters that decide the condition (part of invert's and denoise's keys)."""
    from rpg_cli.stages.model_configs import shape_config

    multi = p.diffusion == "multi" and shape_config(ctx).multiview
    return {"diffusion": "multi" if multi else "single", "cond_view": p.cond_view}


def cond_intrinsics(seg: Artifact, rec: Artifact) -> torch.Tensor:
    """Intrinsics of each conditioner input image `[V, 3, 3]`, from the reconstruction's intrinsics of the
    reconstruction input image, through the two crop boxes (both in original pixels)."""
    K_rec = torch.as_tensor(np.asarray(rec["intrinsics"]), dtype=torch.float64)
    H, W = seg["recon_images"].shape[-2:]
    S = seg["cond_images"].shape[-1]
    out = []
    for i in range(K_rec.shape[0]):
        A_rec = box_affine(seg["recon_boxes"][i], W, H)
        A_cond = box_affine(seg["cond_boxes"][i], S, S)
        out.append(A_cond @ torch.linalg.inv(A_rec) @ K_rec[i])
    return torch.stack(out)


def build_context(ctx: StageContext, seg: Artifact, rec: Artifact | None, mode: str, cond_view: int) -> torch.Tensor:
    """Context `[1, L, D]` for the DiT: all views with rays (mode "multi") or the condition view alone."""
    model = ctx.shape_model()
    cond = model.conditioner
    images = torch.from_numpy(np.asarray(seg["cond_images"], np.float32)).to(ctx.device)
    dtype = next(cond.parameters()).dtype
    with torch.no_grad():
        if not cond.multiview:
            return cond(images.to(dtype)[None], view_index=cond_view)
        S = images.shape[-1]
        if rec is None or "w2c" not in rec:
            # no cameras (a user cloud with bare images): the condition view with zero rays
            n_patch = (S // cond.patch_size) ** 2
            rays = torch.zeros(1, 1, n_patch, 6, device=ctx.device, dtype=dtype)
            return cond(images[cond_view : cond_view + 1].to(dtype)[None], rays)
        K = cond_intrinsics(seg, rec).float()
        w2c = torch.as_tensor(np.asarray(rec["w2c"]), dtype=torch.float32)
        rays = cond.patch_rays(K, w2c, S, S).to(ctx.device)
        if mode == "single":
            images, rays = images[cond_view : cond_view + 1], rays[cond_view : cond_view + 1]
        return cond(images.to(dtype)[None], rays.to(dtype)[None])
