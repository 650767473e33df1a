"""How much a view's pixel is trusted for a vertex: facing, distance from the mask's edge, view quality.

Per vertex and view: `facing` (|cos| of the angle between the vertex normal and the ray to the
camera) and `edge` (how far inside the view's mask the vertex lands, saturating at a few pixels).
Per view: the IoU between the mesh's silhouette from that camera and the view's mask, a moment-based
2D correction of the camera (centroid + scale of the silhouette onto the mask's; `warp_nearest`
applies it to a z-buffer without rendering again), and the weight the IoU gives the view.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from rpg_cli.checks import check_shape

Tensor = torch.Tensor


def facing(normals: Tensor, vertices: Tensor, w2c: Tensor) -> Tensor:
    """normals [V, 3] (unit), vertices [V, 3], w2c [4, 4] -> [V] |n · d| with d the unit direction to the
    camera centre (1 = the surface faces the camera, 0 = seen edge-on; either winding)."""
    check_shape(normals, "[V, 3]", "normals")
    check_shape(vertices, "[V, 3]", "vertices")
    R, t = w2c[:3, :3], w2c[:3, 3]
    centre = -R.T @ t
    d = centre - vertices
    d = d / d.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    return (normals * d).sum(-1).abs()


def mask_edge_distance(mask: Tensor, max_px: int) -> Tensor:
    """mask [H, W] bool -> [H, W] float: how many pixels inside the mask each pixel lies (chessboard
    distance to the nearest pixel outside, counting the image border as outside), capped at `max_px`;
    0 outside the mask."""
    check_shape(mask, "[H, W]", "mask")
    m = mask.float()[None, None]
    dist = torch.zeros_like(m)
    for _ in range(int(max_px)):
        dist = dist + m
        # erosion by a 3×3 square; zero padding makes the image border count as background
        m = -F.max_pool2d(-F.pad(m, (1, 1, 1, 1), value=0.0), 3, stride=1)
        if not bool(m.any()):
            break
    return dist[0, 0]


def silhouette_iou(silhouette: Tensor, mask: Tensor) -> float:
    """IoU of two bool [H, W] masks (0 when both are empty)."""
    check_shape(silhouette, "[H, W]", "silhouette")
    check_shape(mask, f"[{silhouette.shape[0]}, {silhouette.shape[1]}]", "mask")
    union = int((silhouette | mask).sum())
    return float(int((silhouette & mask).sum()) / union) if union else 0.0


def _moments(mask: Tensor) -> tuple[Tensor, float]:
    ii, jj = mask.nonzero(as_tuple=True)
    centre = torch.stack([jj.double().mean() + 0.5, ii.double().mean() + 0.5])
    return centre, float(ii.numel())


def align_to_mask(silhouette: Tensor, mask: Tensor, max_scale: float = 1.5) -> Tensor:
    """The 2D correction of a camera: A [3, 3] (float64), the scale + shift of pixel coordinates that
    moves the silhouette's centroid onto the mask's and its area onto the mask's area (scale clamped
    to [1/max_scale, max_scale]); the corrected intrinsics are A·K.

    It removes the part of a camera's error that a small translation / focal error, or a misplaced,
    mis-scaled mesh, causes; rotations are left alone. The identity when either mask is empty.
    """
    check_shape(silhouette, "[H, W]", "silhouette")
    check_shape(mask, f"[{silhouette.shape[0]}, {silhouette.shape[1]}]", "mask")
    A = torch.eye(3, dtype=torch.float64)
    if not bool(silhouette.any()) or not bool(mask.any()):
        return A
    c_s, a_s = _moments(silhouette)
    c_m, a_m = _moments(mask)
    s = min(max((a_m / a_s) ** 0.5, 1.0 / max_scale), max_scale)
    A[0, 0] = A[1, 1] = s
    A[:2, 2] = c_m - s * c_s
    return A


def warp_nearest(image: Tensor, A: Tensor, fill: float) -> Tensor:
    """image [H, W] -> [H, W]: the image whose pixel centre p' shows the input at A⁻¹·p' (nearest pixel;
    `fill` outside). Warping a z-buffer by A is rendering with intrinsics A·K, resampled."""
    check_shape(image, "[H, W]", "image")
    H, W = image.shape
    jj, ii = torch.meshgrid(torch.arange(W, dtype=torch.float64) + 0.5, torch.arange(H, dtype=torch.float64) + 0.5,
                            indexing="xy")
    Ainv = torch.linalg.inv(A.double())
    u = Ainv[0, 0] * jj + Ainv[0, 1] * ii + Ainv[0, 2]
    v = Ainv[1, 0] * jj + Ainv[1, 1] * ii + Ainv[1, 2]
    col, row = u.floor().long(), v.floor().long()
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    out = torch.full_like(image, fill)
    out[inside] = image[row[inside], col[inside]]
    return out


def quality_weight(iou: Tensor, iou_min: float) -> Tensor:
    """iou [S] -> [S] weight in [0, 1]: 0 at or below `iou_min` (the view is dropped), rising linearly to
    1 at IoU 1."""
    return ((iou - iou_min) / (1.0 - iou_min)).clamp(0.0, 1.0)
