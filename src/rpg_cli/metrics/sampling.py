"""Area-uniform surface sampling of triangle meshes (OccNet protocol: 100k points per shape).

NumPy in, NumPy out: evaluation works on file-boundary data (meshes loaded by `rpg_cli.io`) and its
nearest-neighbour engine is scipy's cKDTree, so converting to torch would only add copies.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError


def face_areas(vertices: Any, faces: Any) -> np.ndarray:
    """Triangle areas `[F]` (float64) of a mesh `vertices [V, 3]`, `faces [F, 3]` (vertex indices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(
    vertices: Any, faces: Any, n: int = 100_000, seed: int = 0, name: str = "mesh"
) -> tuple[np.ndarray, np.ndarray]:
    """`n` points drawn uniformly by area on a triangle mesh.

    Args:
        vertices: `[V, 3]` vertex positions (any float dtype, NumPy or torch-convertible).
        faces: `[F, 3]` integer vertex indices, F ≥ 1.
        n: number of samples (≥ 1).
        seed: seed of the `numpy.random.Generator` (PCG64); equal seeds give identical samples.
        name: how error messages name the mesh (e.g. its file name).

    Returns:
        `points [n, 3]` float64 and `face_index [n]` int64 (the face each point lies on).

    A face is chosen with probability area / total area (inverse CDF on the cumulative areas), and
    a point inside it by the square-root trick: with r1, r2 ~ U[0, 1), s = √r1,
    p = (1 − s)·a + s·(1 − r2)·b + s·r2·c, which is uniform over the triangle.

    Raises:
        InputError: no faces, out-of-range indices, non-finite vertices or zero total area.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    check_shape(v, "[V, 3]", f"{name}: vertices")
    if f.size == 0:
        raise InputError(f"{name}: mesh has no faces (cannot sample a surface)")
    check_shape(f, "[F, 3]", f"{name}: faces")
    if not np.issubdtype(f.dtype, np.integer):
        raise InputError(f"{name}: faces must hold integer vertex indices, got {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"{name}: face indices must lie in [0, {len(v) - 1}], got [{f.min()}, {f.max()}]")
    if not np.isfinite(v).all():
        raise InputError(f"{name}: vertices contain NaN or infinite values")
    if int(n) < 1:
        raise InputError(f"samples: must be at least 1, got {n}")
    areas = face_areas(v, f)
    total = float(areas.sum())
    if not total > 0.0:
        raise InputError(f"{name}: mesh has zero surface area (all {len(f)} faces are degenerate)")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(areas)
    face_index = np.searchsorted(cdf, rng.random(int(n)) * cdf[-1], side="right")
    face_index = np.minimum(face_index, len(f) - 1)  # guards the r == 1.0 rounding edge
    r = rng.random((int(n), 2))
    s = np.sqrt(r[:, :1])
    tri = v[f[face_index]]  # [n, 3 corners, 3]
    points = (1.0 - s) * tri[:, 0] + (s * (1.0 - r[:, 1:])) * tri[:, 1] + (s * r[:, 1:]) * tri[:, 2]
    return points, face_index.astype(np.int64)


def subsample(points: Any, n: int, seed: int = 0) -> np.ndarray:
    """At most `n` rows of `points [N, 3]`, chosen without replacement by a seeded permutation.

    Returns the points themselves (as float64) when N ≤ n; the chosen rows keep their original order.
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) <= n:
        return p
    idx = np.sort(np.random.default_rng(seed).choice(len(p), size=int(n), replace=False))
    return p[idx]
