"""The outer side of a double-shell surface sample, as Hunyuan3D-2.1's dataset `surface.npz` holds it.

That dataset samples `random_surface` on its watertight mesh, which wraps the object's surface in two sheets a
small gap apart (about 1/64 of the box): one faces the air with outward normals, the other faces into the gap
with the opposite normals, and each holds about half of the samples (48-49 % inward on the three objects of
`../shared/data/real`). A ShapeVAE expects one sheet with outward normals; fed both, it decodes the cube of that
folder at CD-L1 0.066, the outer sheet alone at 0.028 (`python tools/bench_invert_cloud.py`).

`outer_shell` keeps the samples seen from outside: orthographic z-buffers of the samples along 26 directions (the
faces, edges and corners of a cube), a grid of `resolution` pixels per extent each (fewer for a sparse cloud, so that
a pixel holds a few samples of the front sheet); a sample is kept when, in some direction its normal faces, it
lies within `tolerance` (a fraction of the extent) of its pixel's front-most sample. The inner sheet lies a gap behind the outer one wherever the outer is seen, so it is never in
front; the outer sheet faces some direction within 35° of its normal, where a pixel's depth spread stays under
the tolerance."""

from __future__ import annotations

import itertools

import numpy as np

VIEW_DIRECTIONS = np.asarray([d for d in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(d)], np.float64)
"""The 26 viewing directions (unnormalised): a cube's faces, edges and corners."""


def outer_shell(points: np.ndarray, normals: np.ndarray, resolution: int = 64, tolerance: float = 1.0 / 128
                ) -> np.ndarray:
    """Which samples of a double-shell cloud face the air: a boolean mask `[N]`.

    Args:
        points: `[N, 3]` samples.
        normals: `[N, 3]` unit normals (each sheet's own: outward on the outer one).
        resolution: z-buffer pixels along the cloud's extent (the sheets' gap should span more than `tolerance`).
        tolerance: depth slack behind a pixel's front-most sample, as a fraction of the extent.
    """
    p = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    keep = np.zeros(len(p), bool)
    if len(p) == 0 or not (np.isfinite(p).all() and np.isfinite(n).all()):
        return keep  # nothing a z-buffer can place (the readers reject such clouds themselves)
    extent = float((p.max(0) - p.min(0)).max())
    if extent <= 0:
        return keep
    p = (p - p.mean(0)) / extent  # within a unit ball of radius sqrt(3)/2
    resolution = max(4, min(int(resolution), int(np.sqrt(len(p) / 24))))  # a few front samples a pixel
    for d in VIEW_DIRECTIONS:
        d = d / np.linalg.norm(d)
        a = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        cells = np.floor((np.stack([p @ a, p @ b], 1) + 1.0) * resolution).astype(np.int64)
        pix = cells[:, 0] * (2 * resolution + 1) + cells[:, 1]
        depth = p @ d  # toward the viewer, who looks along -d from far out
        front = np.full(int(pix.max()) + 1, -np.inf)
        np.maximum.at(front, pix, depth)
        keep |= (depth >= front[pix] - tolerance) & (n @ d > 0.0)
    return keep
