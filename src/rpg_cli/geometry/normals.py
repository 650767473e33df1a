"""Surface normals of point maps (image-space gradients) and of point clouds (PCA over k neighbours).

Conventions: OpenCV camera axes, extrinsics camera-from-world `[S, 3|4, 4]`. Normals are unit
vectors; where a normal is undefined (non-finite or degenerate neighbourhood) it is 0.
"""

from __future__ import annotations

import torch

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.geometry.knn import knn_indices
from rpg_cli.geometry.unproject import _w2c_4x4


def _gradient(p: torch.Tensor, dim: int) -> torch.Tensor:
    """Central differences along `dim` (one-sided at the borders) of `[S, H, W, 3]`."""
    n = p.shape[dim]
    if n < 2:
        return torch.zeros_like(p)
    g = torch.empty_like(p)
    mid = p.narrow(dim, 2, n - 2) - p.narrow(dim, 0, n - 2) if n > 2 else None
    if mid is not None:
        g.narrow(dim, 1, n - 2).copy_(0.5 * mid)
    g.narrow(dim, 0, 1).copy_(p.narrow(dim, 1, 1) - p.narrow(dim, 0, 1))
    g.narrow(dim, n - 1, 1).copy_(p.narrow(dim, n - 1, 1) - p.narrow(dim, n - 2, 1))
    return g


def point_map_normals(world_points: torch.Tensor, w2c: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """world_points `[S, H, W, 3]`, w2c `[S, 3|4, 4]` -> normals `[S, H, W, 3]` facing each view's camera.

    n = normalize(∂P/∂row × ∂P/∂col) (central differences), flipped so that n · (c − P) ≥ 0 with
    c = −Rᵀt the camera centre. Zero where undefined.
    """
    check_shape(world_points, "[S, H, W, 3]", "world_points")
    s = world_points.shape[0]
    m4 = _w2c_4x4(w2c)
    check_shape(m4, f"[{s}, 4, 4]", "w2c")
    p = world_points.to(torch.float64)
    n = torch.cross(_gradient(p, 1), _gradient(p, 2), dim=-1)
    r, t = m4[:, :3, :3].to(torch.float64), m4[:, :3, 3].to(torch.float64)
    centres = -(r.transpose(1, 2) @ t[..., None])[..., 0]  # [S, 3]
    to_cam = centres[:, None, None, :] - p
    n = torch.where(((n * to_cam).sum(-1, keepdim=True) < 0), -n, n)
    norm = n.norm(dim=-1, keepdim=True)
    ok = torch.isfinite(norm) & (norm > eps)
    n = torch.where(ok, n / norm.clamp(min=eps), torch.zeros_like(n))
    return n.to(world_points.dtype if world_points.is_floating_point() else torch.float32)


def pca_normals(points: torch.Tensor, k: int = 16, orient: str | None = "centroid") -> torch.Tensor:
    """points `[N, 3]` -> unit normals `[N, 3]`: smallest-eigenvalue direction of the covariance of each
    point's k nearest neighbours (itself included, k clipped to N).

    orient "centroid": flipped to point away from the cloud's centroid (n · (p − centroid) ≥ 0), suited
    to closed, roughly star-shaped objects; None: the sign is arbitrary.
    """
    check_shape(points, "[N, 3]", "points")
    if orient not in ("centroid", None):
        raise InputError(f"orient: must be 'centroid' or None, got {orient!r}")
    if int(k) < 3:
        raise InputError(f"k: must be >= 3, got {k}")
    n = points.shape[0]
    if n == 0:
        return torch.zeros_like(points, dtype=torch.float32)
    idx = knn_indices(points, points, k)  # [N, k]
    p = points.to(torch.float64)
    nb = p[idx]  # [N, k, 3]
    centred = nb - nb.mean(dim=1, keepdim=True)
    cov = centred.transpose(1, 2) @ centred / nb.shape[1]
    _, vecs = torch.linalg.eigh(cov)
    normals = vecs[..., 0]  # eigenvalues ascending
    if orient == "centroid":
        out = p - p.mean(dim=0, keepdim=True)
        normals = torch.where((normals * out).sum(-1, keepdim=True) < 0, -normals, normals)
    return normals.to(torch.float32)
