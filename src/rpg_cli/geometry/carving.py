"""The visual hull as a signed distance: how far a point lies inside every view's silhouette cone.

A surface seen by calibrated views lies inside the cone of each view's mask (Laurentini, "The visual hull
concept for silhouette-based image understanding", PAMI 1994). Intersecting a generated solid with that
hull (the minimum of the two fields, both positive inside) keeps the solid from spilling over the input
silhouettes where the shape model's prior overshoots them, and leaves it unchanged where it lies inside.

For a point X and view k with camera-frame depth z_k and projection π_k(X), the mask's signed distance map
sd_k (pixels, positive inside: the distance from a mask pixel's centre to the nearest background pixel's edge;
negative outside: minus the distance to the nearest mask pixel's edge), bilinearly sampled at π_k(X), is turned
into world units by the pixel's footprint at that depth, z_k / f_k:

    hull(X) = min_k  sd_k(π_k(X)) · z_k / f_k

(a first-order distance to the cone's surface, exact for a ray perpendicular to the cone's wall, and a
bound within the view's field). Points behind a camera or outside its image are outside. Pure torch (scipy
for the distance transforms), deterministic. Conventions: OpenCV camera-from-world `w2c [V, 4, 4]`,
intrinsics `[V, 3, 3]` in the masks' pixels, pixel (u, v) centred at (u + 0.5, v + 0.5).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.geometry.silhouette import outside_distance


def signed_mask_distance(masks: torch.Tensor) -> torch.Tensor:
    """masks `[V, H, W]` bool -> `[V, H, W]` float32 signed distance in pixels to the mask's boundary:
    positive inside (distance from the pixel's centre to the nearest background pixel's centre, minus half
    a pixel), negative outside (the same to the nearest mask pixel); an empty mask is −(H + W) everywhere."""
    from scipy.ndimage import distance_transform_edt

    check_shape(masks, "[V, H, W]", "masks")
    if masks.dtype != torch.bool:
        raise InputError(f"masks must be a bool tensor, got {masks.dtype}")
    outside_all = outside_distance(masks).numpy()
    out = []
    for m, outside in zip(masks.cpu().numpy(), outside_all):
        H, W = m.shape
        if not m.any():
            out.append(np.full(m.shape, -float(H + W), np.float32))
            continue
        inside = distance_transform_edt(np.pad(m, 1))[1:-1, 1:-1]  # the image's border counts as background
        out.append(np.where(m, inside - 0.5, -(outside - 0.5)).astype(np.float32))
    return torch.from_numpy(np.stack(out))


def visual_hull_sdf(points: torch.Tensor, signed_dist: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor,
                    margin_px: float = 0.0) -> torch.Tensor:
    """points `[N, 3]` (world) -> `[N]` float32: the visual hull's signed distance (module doc; positive
    inside every cone) given `signed_dist [V, H, W]` (`signed_mask_distance` of the masks) and the cameras;
    `margin_px` widens every silhouette by that many pixels (the hull of masks dilated by it)."""
    check_shape(points, "[N, 3]", "points")
    V, H, W = signed_dist.shape
    check_shape(w2c, f"[{V}, 4, 4]", "w2c")
    check_shape(K, f"[{V}, 3, 3]", "K")
    X = points.to(torch.float64)
    R, t = w2c[:, :3, :3].to(torch.float64), w2c[:, :3, 3].to(torch.float64)
    K = K.to(torch.float64)
    xc = torch.einsum("vij,nj->vni", R, X) + t[:, None, :]  # [V, N, 3]
    z = xc[..., 2]
    zs = z.clamp(min=1e-6)
    u = K[:, 0, 0, None] * xc[..., 0] / zs + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * xc[..., 1] / zs + K[:, 1, 2, None]
    uc, vc = u.clamp(0.5, W - 0.5), v.clamp(0.5, H - 0.5)
    beyond = torch.sqrt((u - uc) ** 2 + (v - vc) ** 2)
    grid = torch.stack([uc / W * 2 - 1, vc / H * 2 - 1], -1)[:, :, None, :].float()  # align_corners=False
    sd = F.grid_sample(signed_dist[:, None].float(), grid, mode="bilinear", padding_mode="border",
                       align_corners=False)[:, 0, :, 0].to(torch.float64)
    sd = torch.where(beyond > 0, torch.minimum(sd, torch.zeros_like(sd)) - beyond, sd) + float(margin_px)
    focal = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    world = sd * zs / focal[:, None]
    world = torch.where(z > 1e-6, world, torch.full_like(world, -1e3))  # behind the camera: outside
    return world.min(dim=0).values.float()
