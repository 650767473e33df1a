"""Blending the views' colours per vertex, and filling the vertices no view sees.

`blend` is a weighted mean over views. `diffuse` spreads known colours over the mesh graph (edges of
the faces): every reachable unknown vertex takes the colour of its nearest known vertex along the
edges, then Jacobi sweeps relax the filled values towards their neighbours' mean (the known
vertices stay fixed). `fill_unseen` adds a nearest-known-vertex fallback for parts of the mesh with
no coloured vertex at all, so no vertex is ever left without a colour.
"""

from __future__ import annotations

import numpy as np
import torch

from rpg_cli.checks import check_shape

Tensor = torch.Tensor


def blend(colors: Tensor, weights: Tensor, sharpness: float = 1.0) -> tuple[Tensor, Tensor]:
    """colors [S, V, C], weights [S, V] ≥ 0 -> (blended [V, C], total weight [V]).

    blended = Σ_s w_s^p · c_s / Σ_s w_s^p with p = `sharpness` (p > 1 favours the best view more);
    0 where no view has weight.
    """
    check_shape(colors, "[S, V, C]", "colors")
    check_shape(weights, f"[{colors.shape[0]}, {colors.shape[1]}]", "weights")
    w = weights.clamp(min=0.0) ** float(sharpness)
    total = w.sum(0)
    out = (w[:, :, None] * colors).sum(0) / total.clamp(min=1e-12)[:, None]
    return torch.where((total > 0)[:, None], out, torch.zeros_like(out)), total


def mesh_edges(faces: Tensor) -> Tensor:
    """faces [F, 3] -> [E, 2] long: each undirected edge once, (low, high), sorted."""
    check_shape(faces, "[F, 3]", "faces")
    f = faces.long()
    e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = torch.sort(e, dim=1).values
    n = int(f.max()) + 1 if f.numel() else 1
    key = torch.unique(e[:, 0] * n + e[:, 1])  # 1-D unique: far faster than unique(dim=0)
    return torch.stack([key // n, key % n], 1)


def diffuse(
    colors: Tensor, known: Tensor, vertices: Tensor, faces: Tensor, smooth_iters: int = 10
) -> tuple[Tensor, Tensor]:
    """Spread known vertex colours over the mesh graph.

    colors [V, C] (only rows where `known [V]` is True are used), vertices [V, 3], faces [F, 3] ->
    (colors [V, C], filled [V] bool). Known vertices keep their colour. Every unknown vertex connected
    to a known one takes the colour of the nearest known vertex along the mesh's edges (multi-source
    Dijkstra over edge lengths), then `smooth_iters` Jacobi sweeps replace each such vertex by its
    neighbours' mean, blurring the seams between regions grown from different sources. Vertices of
    components without any known vertex stay unfilled (0).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    check_shape(colors, "[V, C]", "colors")
    check_shape(known, f"[{colors.shape[0]}]", "known")
    check_shape(vertices, f"[{colors.shape[0]}, 3]", "vertices")
    V = colors.shape[0]
    c = torch.where(known[:, None], colors, torch.zeros_like(colors)).double()
    if faces.numel() == 0 or not bool(known.any()) or bool(known.all()):
        return c.to(colors.dtype), known.clone()
    e = mesh_edges(faces)
    length = (vertices[e[:, 0]].double() - vertices[e[:, 1]].double()).norm(dim=1) + 1e-12
    graph = coo_matrix((length.numpy(), (e[:, 0].numpy(), e[:, 1].numpy())), shape=(V, V)).tocsr()
    src = known.nonzero().squeeze(1).numpy()
    dist, _, nearest = dijkstra(graph, directed=False, indices=src, return_predecessors=True, min_only=True)
    filled = torch.from_numpy(np.isfinite(dist))
    free = filled & ~known
    c[free] = c[torch.from_numpy(nearest.astype(np.int64))[free]]
    if smooth_iters > 0 and bool(free.any()):
        sel = free[e[:, 0]] | free[e[:, 1]]
        a, b = e[sel, 0], e[sel, 1]
        deg = torch.zeros(V, dtype=torch.float64).index_add_(0, a, torch.ones(a.shape[0], dtype=torch.float64))
        deg.index_add_(0, b, torch.ones(b.shape[0], dtype=torch.float64))
        for _ in range(int(smooth_iters)):
            acc = torch.zeros_like(c).index_add_(0, a, c[b]).index_add_(0, b, c[a])
            c = torch.where(free[:, None], acc / deg.clamp(min=1)[:, None], c)
    return c.to(colors.dtype), filled


def fill_unseen(vertices: Tensor, faces: Tensor, colors: Tensor, known: Tensor, smooth_iters: int = 10) -> Tensor:
    """vertices [V, 3], faces [F, 3], colors [V, C], known [V] (at least one True) -> colors [V, C] for
    every vertex: `diffuse` over the mesh, then the colour of the nearest filled vertex (3D distance)
    for what the graph cannot reach."""
    from rpg_cli.geometry.knn import knn_indices

    check_shape(vertices, "[V, 3]", "vertices")
    if not bool(known.any()):
        raise ValueError("fill_unseen: needs at least one vertex with a known colour")
    out, filled = diffuse(colors, known, vertices, faces, smooth_iters)
    if not bool(filled.all()):
        src = filled.nonzero().squeeze(1)
        dst = (~filled).nonzero().squeeze(1)
        nearest = knn_indices(vertices[dst].float(), vertices[src].float(), 1)[:, 0]
        out[dst] = out[src[nearest]]
    return out
