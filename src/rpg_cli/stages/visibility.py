"""Which GT surface samples the chosen views see (the paper's "GT point cloud" upper bound, method.md §6):
a sample is visible from a camera when the first hit of the ray from the camera centre towards it lies
within `tol` of the sample. Confidence = the number of views that see it."""

from __future__ import annotations

import numpy as np


def visible_counts(
    vertices: np.ndarray,
    faces: np.ndarray,
    samples: np.ndarray,
    w2c: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    tol: float = 1e-3,
) -> np.ndarray:
    """vertices [V, 3], faces [F, 3], samples [N, 3], w2c [S, 4, 4] (OpenCV), K [S, 3, 3] → counts [N] int.

    Ray casting with embree (exact first hits); samples projecting outside a view's image are not seen
    by it.
    """
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    ray = RayMeshIntersector(mesh)
    pts = np.asarray(samples, np.float64)
    counts = np.zeros(pts.shape[0], np.int64)
    for T, k in zip(np.asarray(w2c, np.float64), np.asarray(K, np.float64)):
        R, t = T[:3, :3], T[:3, 3]
        centre = -np.linalg.solve(R, t)
        cam = pts @ R.T + t
        z = cam[:, 2]
        uv = cam[:, :2] / np.maximum(z[:, None], 1e-12) * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        idx = np.nonzero(inside)[0]
        if idx.size == 0:
            continue
        d = pts[idx] - centre
        dist = np.linalg.norm(d, axis=1)
        dirs = d / dist[:, None]
        locs, ray_idx, _ = ray.intersects_location(np.broadcast_to(centre, dirs.shape), dirs, multiple_hits=False)
        first = np.full(idx.size, np.inf)
        if len(ray_idx):
            first[ray_idx] = np.linalg.norm(locs - centre, axis=1)
        seen = first >= dist - tol
        counts[idx[seen]] += 1
    return counts
