"""Projecting mesh vertices into a view: pixel positions, image samples, visibility by a depth test.

Conventions as `render/raster.py`: OpenCV camera axes, `w2c [4, 4]` camera-from-world, `K [3, 3]` in
pixels of the image it is used with, pixel (row i, column j) is the sample point (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from rpg_cli.checks import check_shape

Tensor = torch.Tensor


def project(vertices: Tensor, w2c: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """vertices [V, 3], w2c [4, 4], K [3, 3] -> (uv [V, 2] continuous pixel coordinates, z [V] camera depth).

    Points at z ≤ 0 get uv = nan (they are behind the camera).
    """
    check_shape(vertices, "[V, 3]", "vertices")
    check_shape(w2c, "[4, 4]", "w2c")
    check_shape(K, "[3, 3]", "K")
    cam = vertices @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    pix = cam @ K.T
    uv = pix[:, :2] / z[:, None]
    uv = torch.where((z > 0)[:, None], uv, torch.full_like(uv, float("nan")))
    return uv, z


def inside_image(uv: Tensor, width: int, height: int) -> Tensor:
    """uv [V, 2] -> bool [V]: the point projects onto the image (finite, within [0, W) × [0, H))."""
    u, v = uv[:, 0], uv[:, 1]
    return torch.isfinite(u) & torch.isfinite(v) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def pixel_index(uv: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """uv [V, 2] -> (column [V], row [V]) long: the pixel each point falls in, clamped into the image
    (non-finite positions map to pixel 0; mask them with `inside_image`)."""
    uv = torch.nan_to_num(uv, nan=0.0, posinf=0.0, neginf=0.0)
    col = uv[:, 0].floor().clamp(0, width - 1).long()
    row = uv[:, 1].floor().clamp(0, height - 1).long()
    return col, row


def sample_bilinear(image: Tensor, uv: Tensor) -> Tensor:
    """image [H, W, C] float, uv [V, 2] pixel coordinates -> [V, C] bilinear samples (edge-clamped).

    A pixel centre (j + 0.5, i + 0.5) returns exactly `image[i, j]`.
    """
    check_shape(image, "[H, W, C]", "image")
    check_shape(uv, "[V, 2]", "uv")
    H, W, _ = image.shape
    grid = torch.nan_to_num(uv, nan=0.0).clone()
    grid[:, 0] = grid[:, 0] * (2.0 / W) - 1.0
    grid[:, 1] = grid[:, 1] * (2.0 / H) - 1.0
    img = image.permute(2, 0, 1)[None].float()
    out = F.grid_sample(img, grid[None, None].float(), mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].T


def min_filter(depth: Tensor, radius: int = 1) -> Tensor:
    """depth [H, W] -> [H, W]: the minimum over each (2r+1)² neighbourhood (+inf stays where all are empty)."""
    k = 2 * int(radius) + 1
    return -F.max_pool2d(-depth[None, None], k, stride=1, padding=int(radius))[0, 0]


def visible_by_depth(z: Tensor, uv: Tensor, depth: Tensor, tolerance: Tensor | float) -> Tensor:
    """Which points are visible in a view, by a depth test against that view's z-buffer.

    z [V] camera depth of the points, uv [V, 2] their pixel positions, depth [H, W] the z-buffer of
    the mesh itself from this camera (+inf where empty), tolerance [V] or a scalar in depth units.
    A point is visible when it projects into the image and lies no more than `tolerance` behind the
    nearest surface in its pixel's 3×3 neighbourhood (the minimum keeps points just behind an
    occluding edge hidden). Returns bool [V].
    """
    check_shape(depth, "[H, W]", "depth")
    H, W = depth.shape
    inside = inside_image(uv, W, H) & (z > 0)
    col, row = pixel_index(uv, W, H)
    front = min_filter(depth, 1)[row, col]
    return inside & torch.isfinite(front) & (z <= front + tolerance)
