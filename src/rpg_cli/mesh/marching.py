"""Marching cubes on a decoded grid, and mesh clean-up (floaters, decimation).

Field convention: positive inside, surface at `level` (default 0). Faces are wound so that normals point
outward (a closed surface has positive signed volume). Grids are `[R+1, R+1, R+1]` over [-b, b]^3 in `ij`
order, as produced by `rpg_cli.mesh.volume`.

Vertex mapping: by default geometrically exact, `v = -b + idx * 2b / R` (the grid spacing). Upstream's
`MCSurfaceExtractor` uses `idx / (R + 1) * 2b - b`, which shrinks the mesh by R/(R+1) towards the (-b)^3
corner; pass `upstream_scaling=True` to reproduce official meshes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError


class EmptySurfaceError(InputError):
    """The decoded field has no surface at the requested level (all inside or all outside)."""


def _as_numpy_grid(grid: Any) -> np.ndarray:
    g = grid.detach().cpu().numpy() if isinstance(grid, Tensor) else np.asarray(grid)
    check_shape(g, "[N, N, N]", "grid")
    if g.shape[0] < 2:
        raise InputError(f"grid: needs at least 2 points per axis, got {list(g.shape)}")
    if not np.isfinite(g).all():
        raise InputError("grid: contains NaN or infinite values")
    return g.astype(np.float32, copy=False)


def extract_mesh(grid: Tensor | np.ndarray, bounds: float = 1.01, level: float = 0.0,
                 upstream_scaling: bool = False) -> tuple[Tensor, Tensor]:
    """Marching cubes (scikit-image, Lewiner, as upstream). `grid [R+1, R+1, R+1]` -> `(vertices, faces)`.

    Returns `vertices [V, 3]` float32 in world coordinates and `faces [F, 3]` int64, wound outward for a
    positive-inside field. Raises `EmptySurfaceError` when no grid value lies on each side of `level`.
    """
    from skimage import measure

    g = _as_numpy_grid(grid)
    lo, hi = float(g.min()), float(g.max())
    if not (lo < level < hi):
        raise EmptySurfaceError(f"the decoded field has no surface at level {level:g} "
                                f"(values range over [{lo:.4g}, {hi:.4g}])")
    verts, faces, _, _ = measure.marching_cubes(g, level=level, method="lewiner")
    r = g.shape[0] - 1
    scale = 2.0 * bounds / (r + 1 if upstream_scaling else r)
    verts = verts.astype(np.float64) * scale - bounds
    # skimage winds faces for a field increasing outward; ours increases inward, so flip
    faces = faces[:, ::-1].astype(np.int64)
    return torch.from_numpy(verts.astype(np.float32)), torch.from_numpy(np.ascontiguousarray(faces))


def signed_volume(vertices: Tensor, faces: Tensor) -> float:
    """Signed volume of a mesh (`[V, 3]`, `[F, 3]`): positive for a closed surface wound outward."""
    v = vertices.double()
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return float((a * torch.linalg.cross(b, c)).sum() / 6.0)


def _component_labels(num_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Per-face connected-component label (faces connected through shared vertices), labels 0..K-1."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    adj = coo_matrix((np.ones(rows.shape[0], dtype=np.int8), (rows, cols)),
                     shape=(num_vertices, num_vertices))
    _, vertex_label = connected_components(adj, directed=False)
    return vertex_label[faces[:, 0]]


def _compact(vertices: Tensor, faces: np.ndarray) -> tuple[Tensor, Tensor]:
    used, inverse = np.unique(faces.reshape(-1), return_inverse=True)
    return vertices[torch.from_numpy(used)], torch.from_numpy(inverse.reshape(-1, 3).astype(np.int64))


def _check_mesh(vertices: Tensor, faces: Tensor) -> None:
    check_shape(vertices, "[V, 3]", "vertices")
    check_shape(faces, "[F, 3]", "faces")


def remove_floaters(vertices: Tensor, faces: Tensor, keep: str | float = "largest") -> tuple[Tensor, Tensor]:
    """Drop small disconnected components. `vertices [V, 3]`, `faces [F, 3]` -> the cleaned mesh.

    `keep="largest"`: keep only the component with the most faces (ties: the one with the lowest vertex
    index). `keep=f` (0 < f <= 1): keep every component with at least `f * F` faces (upstream
    `FloaterRemover` uses 0.005). Unreferenced vertices are dropped and faces re-indexed; face order is kept.
    """
    _check_mesh(vertices, faces)
    f = faces.detach().cpu().numpy().astype(np.int64)
    if f.shape[0] == 0:
        raise EmptySurfaceError("faces: the mesh has no faces")
    labels = _component_labels(vertices.shape[0], f)
    counts = np.bincount(labels)
    if keep == "largest":
        kept = labels == int(np.argmax(counts))  # argmax: first maximum; labels follow vertex order
    elif isinstance(keep, (int, float)) and not isinstance(keep, bool) and 0 < float(keep) <= 1:
        kept = counts[labels] >= float(keep) * f.shape[0]
        if not kept.any():
            kept = labels == int(np.argmax(counts))
    else:
        raise InputError(f"keep: must be 'largest' or a face fraction in (0, 1], got {keep!r}")
    return _compact(vertices, f[kept])


def decimate(vertices: Tensor, faces: Tensor, max_faces: int) -> tuple[Tensor, Tensor]:
    """Quadric decimation to at most about `max_faces` faces (trimesh + the `fast-simplification` package).

    A mesh already within the budget is returned unchanged. Raises `InputError` when `fast-simplification`
    is not installed.
    """
    _check_mesh(vertices, faces)
    if int(max_faces) < 4:
        raise InputError(f"max_faces: must be >= 4, got {max_faces}")
    if faces.shape[0] <= max_faces:
        return vertices, faces
    try:
        import fast_simplification  # noqa: F401  (trimesh's backend)
    except ImportError as exc:
        raise InputError("max_faces: mesh decimation needs the 'fast-simplification' package "
                         "(pip install fast-simplification)") from exc
    import trimesh

    mesh = trimesh.Trimesh(vertices.detach().cpu().numpy().astype(np.float64),
                           faces.detach().cpu().numpy(), process=False)
    out = mesh.simplify_quadric_decimation(face_count=int(max_faces))
    return (torch.from_numpy(np.asarray(out.vertices, dtype=np.float32)),
            torch.from_numpy(np.asarray(out.faces, dtype=np.int64)))
