"""Plücker ray maps for the multi-view DiT conditioning (method.md §5).

A pixel (u, v) (column, row) is sampled at its centre (u + 0.5, v + 0.5); its ray is the unit world
direction d = normalize(Rᵀ·K⁻¹·[u + 0.5, v + 0.5, 1]) from the camera centre o = −Rᵀt, and its
Plücker vector is (d, o × d) [6]. Cameras: OpenCV axes, camera-from-world, K in pixels of the image.
"""

from __future__ import annotations

import torch

from rpg_cli.errors import InputError
from rpg_cli.geometry.cameras import _as_4x4


def ray_map(intrinsics: torch.Tensor, w2c: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """K [V, 3, 3], w2c [V, 3|4, 4] -> [V, H, W, 6] float32 Plücker rays (d, o × d), d unit length.

    [v, row, col] is the ray through pixel centre (col + 0.5, row + 0.5), on w2c's device.
    """
    if intrinsics.dim() != 3 or tuple(intrinsics.shape[1:]) != (3, 3):
        raise InputError(f"intrinsics must have shape [V, 3, 3], got {list(intrinsics.shape)}")
    m4 = _as_4x4(w2c, "w2c").to(torch.float32)
    if m4.dim() != 3 or m4.shape[0] != intrinsics.shape[0]:
        raise InputError(f"w2c must have shape [V, 3|4, 4] with V = {intrinsics.shape[0]}, got {list(w2c.shape)}")
    h, w = int(height), int(width)
    if h < 1 or w < 1:
        raise InputError(f"image size: must be positive, got {width}x{height}")
    k = intrinsics.to(device=m4.device, dtype=torch.float32)
    ar = dict(dtype=torch.float32, device=m4.device)
    vv, uu = torch.meshgrid(torch.arange(h, **ar) + 0.5, torch.arange(w, **ar) + 0.5, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # [H, W, 3]
    r, t = m4[:, :3, :3], m4[:, :3, 3]
    d_cam = torch.einsum("vij,hwj->vhwi", torch.linalg.inv(k), pix)
    d = torch.einsum("vji,vhwj->vhwi", r, d_cam)  # Rᵀ·d_cam
    d = d / d.norm(dim=-1, keepdim=True)
    o = -(r.transpose(1, 2) @ t[:, :, None])[:, :, 0]  # [V, 3]
    m = torch.cross(o[:, None, None, :].expand_as(d), d, dim=-1)
    return torch.cat([d, m], dim=-1)


def patch_ray_embedding(
    intrinsics: torch.Tensor, w2c: torch.Tensor, height: int, width: int, patch: int
) -> torch.Tensor:
    """K [V, 3, 3], w2c [V, 3|4, 4] -> [V, (H/p)·(W/p), 6]: mean Plücker vector of each p x p patch.

    Patches in row-major order (as a ViT's patch tokens); H and W must be multiples of p.
    """
    p = int(patch)
    if p < 1 or int(height) % p or int(width) % p:
        raise InputError(f"patch: image {width}x{height} is not a multiple of patch size {patch}")
    rays = ray_map(intrinsics, w2c, height, width)  # [V, H, W, 6]
    v, h, w, _ = rays.shape
    rays = rays.view(v, h // p, p, w // p, p, 6).mean(dim=(2, 4))
    return rays.reshape(v, (h // p) * (w // p), 6)
