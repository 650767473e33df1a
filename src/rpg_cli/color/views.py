"""Vertex colours from the input views: project, test visibility against the mesh itself, weight, blend.

For each view s (image [H, W, 3], mask [H, W], camera K_s, w2c_s):

1. the mesh's z-buffer and silhouette from the camera (`render.raster.rasterize`); the silhouette's
   IoU with the mask is the view's quality signal. With `align`, the camera's intrinsics are first
   corrected by the 2D scale + shift that moves the silhouette's moments onto the mask's (the
   z-buffer warped along, kept only when it raises the IoU). Views whose IoU is at most `iou_min` are dropped; the others are weighted
   by `quality_weight(IoU)`.
2. every vertex is projected; it is visible when it lies within a tolerance of the z-buffer (`depth
   tolerance` × the mean edge length, plus two pixels' footprint);
3. its weight is quality · facingᵖ · edge, where facing = |n · d| and edge = (the mask distance at its
   pixel − 1) / the edge band (a band of `edge_fraction` × the image's longer side; 0 on the mask's
   outermost ring, whose bilinear samples would mix in the background);
4. the colours sampled bilinearly are blended (`blend.blend`).

Vertices no usable view sees are left for `blend.fill_unseen`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import torch

from rpg_cli.checks import check_shape
from rpg_cli.color.blend import blend
from rpg_cli.color.projection import pixel_index, project, sample_bilinear, visible_by_depth
from rpg_cli.color.weights import (
    align_to_mask, facing, mask_edge_distance, quality_weight, silhouette_iou, warp_nearest,
)

Tensor = torch.Tensor


@dataclass(frozen=True)
class ViewSettings:
    """The constants of `color_from_views` (part of the colouring step's cache key)."""

    iou_min: float = 0.5
    """Views whose silhouette IoU is at most this are dropped."""
    align: bool = True
    """Correct each camera's intrinsics by silhouette moments before colouring."""
    edge_fraction: float = 0.015
    """Width of the mask-edge band (weights rise from 0 to 1 across it), × the image's longer side."""
    facing_power: float = 2.0
    """Exponent p of the facing term |n · d|ᵖ."""
    sharpness: float = 2.0
    """Exponent of the blend weights (> 1 favours the best view of each vertex)."""
    depth_tolerance: float = 1.5
    """Depth-test slack in mean mesh edge lengths."""

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class ViewColoring:
    """What `color_from_views` found.

    colors [V, 3] blended colours (0 where `seen` is False); seen [V] bool: some usable view sees the
    vertex; iou_raw [S] the silhouette IoU with the given camera, iou [S] after the correction;
    quality [S] the views' weights (0 = dropped); used [S] bool; K [S, 3, 3] the cameras used.
    """

    colors: Tensor
    seen: Tensor
    iou_raw: Tensor
    iou: Tensor
    quality: Tensor
    used: Tensor
    K: Tensor


def mean_edge_length(vertices: Tensor, faces: Tensor) -> float:
    """The mean length of the faces' edges (each edge counted once per face)."""
    tri = vertices[faces]
    e = torch.cat([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]])
    return float(e.norm(dim=-1).mean()) if e.numel() else 0.0


def color_from_views(
    vertices: Tensor,
    faces: Tensor,
    images: Sequence[Tensor],
    masks: Sequence[Tensor],
    Ks: Tensor,
    w2cs: Tensor,
    settings: ViewSettings = ViewSettings(),
) -> ViewColoring:
    """vertices [V, 3], faces [F, 3], per view images [H_s, W_s, 3] float in [0, 1] and masks [H_s, W_s]
    bool, Ks [S, 3, 3] (pixels of each image), w2cs [S, 4, 4] -> `ViewColoring` (steps in the module doc)."""
    from rpg_cli.render.raster import rasterize, vertex_normals

    vertices = torch.as_tensor(vertices, dtype=torch.float32)
    faces = torch.as_tensor(faces, dtype=torch.long)
    check_shape(vertices, "[V, 3]", "vertices")
    check_shape(faces, "[F, 3]", "faces")
    S = len(images)
    check_shape(Ks, f"[{S}, 3, 3]", "Ks")
    check_shape(w2cs, f"[{S}, 4, 4]", "w2cs")
    V = vertices.shape[0]
    normals = vertex_normals(vertices, faces)
    edge_len = mean_edge_length(vertices, faces)
    cols = torch.zeros(S, V, 3)
    wts = torch.zeros(S, V)
    iou_raw, iou_used, K_used = torch.zeros(S), torch.zeros(S), Ks.clone().double()
    for s in range(S):
        img = torch.as_tensor(images[s], dtype=torch.float32)
        mask = torch.as_tensor(masks[s], dtype=torch.bool)
        check_shape(img, "[H, W, 3]", f"images[{s}]")
        check_shape(mask, f"[{img.shape[0]}, {img.shape[1]}]", f"masks[{s}]")
        H, W = mask.shape
        K = Ks[s].float()
        w2c = w2cs[s].float()
        if not (bool(torch.isfinite(K).all()) and bool(torch.isfinite(w2c).all())):
            continue  # a degenerate predicted camera: the view is dropped (IoU 0)
        depth, _ = rasterize(vertices, faces, K, w2c, W, H)
        iou = iou_raw[s] = silhouette_iou(torch.isfinite(depth), mask)
        if settings.align:
            A = align_to_mask(torch.isfinite(depth), mask)
            depth2 = warp_nearest(depth, A, float("inf"))
            iou2 = silhouette_iou(torch.isfinite(depth2), mask)
            if iou2 > iou:
                K, depth, iou = (A @ K.double()).float(), depth2, iou2
        iou_used[s] = iou
        K_used[s] = K.double()
        q = float(quality_weight(torch.tensor(iou), settings.iou_min))
        if q <= 0:
            continue
        uv, z = project(vertices, w2c, K)
        tol = settings.depth_tolerance * edge_len + 2.0 * z.clamp(min=0) / K[0, 0].abs().clamp(min=1e-6)
        vis = visible_by_depth(z, uv, depth, tol)
        band = max(1, round(settings.edge_fraction * max(H, W)))
        col, row = pixel_index(uv, W, H)
        # the first ring inside the mask is 0 too: its bilinear samples would mix in the background
        edge = ((mask_edge_distance(mask, band + 1)[row, col] - 1) / band).clamp(min=0)
        face = facing(normals, vertices, w2c) ** settings.facing_power
        wts[s] = torch.where(vis, q * face * edge, torch.zeros(V))
        cols[s] = sample_bilinear(img, uv)
    colors, total = blend(cols, wts, settings.sharpness)
    quality = quality_weight(iou_used, settings.iou_min)
    return ViewColoring(colors=colors, seen=total > 0, iou_raw=iou_raw, iou=iou_used, quality=quality,
                        used=quality > 0, K=K_used)
