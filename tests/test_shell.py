"""`geometry.shell.outer_shell`: the air-facing sheet of a double-shell sample, as the dataset's surface.npz holds it."""

from __future__ import annotations

import numpy as np

from rpg_cli.geometry.shell import outer_shell


def _sphere(n: int, r: float, rng) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * r


def _box_faces(n: int, half: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """n samples on the faces of an axis-aligned box of half-extents `half`, with outward normals."""
    axis = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    p = rng.uniform(-1, 1, (n, 3)) * half
    p[np.arange(n), axis] = sign * half[axis]
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = sign
    return p, nrm


def test_keeps_the_outer_sheet_of_a_sphere_and_of_a_box():
    rng = np.random.default_rng(0)
    outer = _sphere(20000, 1.0, rng)
    inner = _sphere(20000, 0.97, rng)
    pts = np.concatenate([outer, inner])
    nrm = np.concatenate([outer, -inner / 0.97])  # the inner sheet faces into the gap
    keep = outer_shell(pts, nrm)
    assert keep[:20000].mean() > 0.99 and keep[20000:].mean() < 0.01
    po, no = _box_faces(30000, np.array([1.0, 0.5, 0.8]), rng)
    pi, ni = _box_faces(30000, np.array([0.97, 0.47, 0.77]), rng)
    keep = outer_shell(np.concatenate([po, pi]), np.concatenate([no, -ni]))
    assert keep[:30000].mean() > 0.99 and keep[30000:].mean() < 0.02


def test_a_single_sheet_is_kept_and_a_sample_that_faces_no_one_is_not():
    rng = np.random.default_rng(1)
    p = _sphere(20000, 1.0, rng)
    assert outer_shell(p, p).mean() > 0.97  # one sheet, outward normals: all of it faces the air
    assert outer_shell(p, -p).mean() < 0.01  # normals turned inward: seen from behind only
    assert not outer_shell(np.zeros((4, 3)), np.ones((4, 3))).any()  # no extent
    assert outer_shell(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0,)
    bad = p.copy()
    bad[0] = np.nan
    assert not outer_shell(bad, p).any()  # not placeable: nothing kept, no warning
