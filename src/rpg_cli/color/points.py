"""Camera-free colours: from the nearest points of a coloured cloud, or one mean colour."""

from __future__ import annotations

import torch

from rpg_cli.checks import check_shape

Tensor = torch.Tensor


def nearest_point_colors(vertices: Tensor, points: Tensor, colors: Tensor, k: int = 8) -> Tensor:
    """vertices [V, 3], points [N, 3], colors [N, C] -> [V, C]: inverse-distance-weighted mean colour of
    each vertex's k nearest points (k clipped to N; a point on the vertex dominates)."""
    from rpg_cli.geometry.knn import knn_indices

    check_shape(vertices, "[V, 3]", "vertices")
    check_shape(points, "[N, 3]", "points")
    check_shape(colors, f"[{points.shape[0]}, C]", "colors")
    idx = knn_indices(vertices, points, k)  # [V, k]
    d = (points[idx].float() - vertices[:, None].float()).norm(dim=-1)
    w = 1.0 / (d + 1e-4)
    w = w / w.sum(1, keepdim=True)
    return (w[:, :, None] * colors[idx].float()).sum(1)


def mean_color(images: list[Tensor], masks: list[Tensor]) -> Tensor:
    """images [H, W, C] float and masks [H, W] bool (one pair per view) -> [C]: the mean colour of all
    foreground pixels (the constant colour a mesh gets when nothing better is known)."""
    total, count = None, 0
    for img, m in zip(images, masks):
        check_shape(m, f"[{img.shape[0]}, {img.shape[1]}]", "mask")
        px = img[m].double()
        total = px.sum(0) if total is None else total + px.sum(0)
        count += px.shape[0]
    if total is None or count == 0:
        raise ValueError("mean_color: no foreground pixel in any view")
    return (total / count).float()
