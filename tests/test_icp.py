"""Cube normalisation, Umeyama, scaled ICP and the multi-start alignment."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from rpg_cli.errors import InputError
from rpg_cli.geometry.icp import (
    align_multistart,
    apply_similarity,
    cube_rotations,
    normalize_to_cube,
    scaled_icp,
    similarity_scale,
    umeyama,
    yaw_rotations,
)
from rpg_cli.metrics.sampling import sample_surface

from conftest import asymmetric_mesh





def _similarity(scale: float, R: np.ndarray, t) -> np.ndarray:
    S = np.eye(4)
    S[:3, :3] = scale * R
    S[:3, 3] = t
    return S


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@pytest.fixture(scope="module")
def shape_samples():
    v, f = asymmetric_mesh()
    a, _ = sample_surface(v, f, n=8000, seed=0)
    b, _ = sample_surface(v, f, n=8000, seed=1)
    return v, f, a, b


def test_normalize_to_cube():
    p = np.array([[1.0, 2.0, 3.0], [5.0, 3.0, 4.0], [3.0, 2.5, 3.2]])
    q, S = normalize_to_cube(p)
    assert np.allclose(q, apply_similarity(S, p))
    assert np.allclose(q.min(0) + q.max(0), 0)  # bbox centred
    assert (q.max(0) - q.min(0)).max() == pytest.approx(2.0)  # longest side 2
    assert np.allclose(S[:3, :3], 0.5 * np.eye(3))
    with pytest.raises(InputError, match="zero size"):
        normalize_to_cube(np.ones((4, 3)))


def test_rotation_sets():
    yaws = yaw_rotations(4, up_axis=1)
    assert yaws.shape == (4, 3, 3)
    y = np.array([0.0, 1.0, 0.0])
    for R in yaws:
        assert np.allclose(R @ y, y) and np.isclose(np.linalg.det(R), 1)
    assert np.allclose(yaws[1] @ [1, 0, 0], [0, 0, -1])  # right-handed 90° about +Y: x → −z
    cube = cube_rotations()
    assert cube.shape == (24, 3, 3) and np.allclose(cube[0], np.eye(3))
    flat = {tuple(np.round(R).astype(int).ravel()) for R in cube}
    assert len(flat) == 24
    for R in cube:
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)


def test_umeyama_exact():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 3))
    S = _similarity(0.7, _rot([1, 2, 3], 2.0), [1, -2, 0.5])
    est = umeyama(X, apply_similarity(S, X))
    assert np.allclose(est, S, atol=1e-10)
    assert similarity_scale(est) == pytest.approx(0.7)
    # a mirrored target still yields a proper rotation
    mirror = X * [-1, 1, 1]
    assert np.linalg.det(umeyama(X, mirror)[:3, :3]) > 0


def test_scaled_icp_from_nearby_start(shape_samples):
    _, _, a, b = shape_samples
    S_true = _similarity(1.4, _rot([0.2, 1, 0.1], 0.25), [0.1, 0.05, -0.08])
    tgt = apply_similarity(S_true, b)
    S, rms = scaled_icp(a, tgt, init=np.eye(4), iters=60)
    assert np.allclose(S, S_true, atol=2e-2)
    assert similarity_scale(S) == pytest.approx(1.4, rel=5e-3)
    assert rms < 0.02
    # one-sided ICP also works from a close start
    S1, _ = scaled_icp(a, tgt, init=S_true, iters=10, symmetric=False)
    assert np.allclose(S1, S_true, atol=2e-2)


@pytest.mark.parametrize("yaw_deg", [37.0, 250.0])
def test_multistart_recovers_similarity(shape_samples, yaw_deg):
    _, _, a, b = shape_samples
    S_true = _similarity(0.6, yaw_rotations(360)[int(yaw_deg)], [2.0, -1.0, 0.3])
    src = apply_similarity(S_true, a)  # source is a moved copy; the alignment must undo S_true
    S, err = align_multistart(src, b, yaw_starts=4, up_axis=1, seed=0, refine_points=6000)
    assert np.allclose(S @ S_true, np.eye(4), atol=1e-2)
    assert err < 0.02  # sample noise of the 6k-point refinement subsamples
    # plain single-start ICP from the identity-yaw start gets trapped for large yaws
    if yaw_deg > 90:
        _, err1 = align_multistart(src, b, yaw_starts=1, seed=0, refine_points=0)
        assert err1 > 5 * err


def test_multistart_full_rotation_group(shape_samples):
    _, _, a, b = shape_samples
    # tipped over (90° about x), not recoverable by yaw starts alone
    S_true = _similarity(1.0, _rot([1, 0, 0], np.pi / 2) @ _rot([0, 1, 0], 0.3), [0, 0, 0])
    src = apply_similarity(S_true, a)
    S24, err24 = align_multistart(src, b, yaw_starts=24, max_points=1000, iters=15, refine_points=3000)
    assert np.allclose(S24 @ S_true, np.eye(4), atol=2e-2)
    _, err4 = align_multistart(src, b, yaw_starts=4, max_points=1000, iters=15, refine_points=3000)
    assert err24 < err4


def test_multistart_deterministic(shape_samples):
    _, _, a, b = shape_samples
    src = apply_similarity(_similarity(2.0, yaw_rotations(4)[2], [1, 1, 1]), a)
    S1, e1 = align_multistart(src, b, seed=5, max_points=1000, refine_points=2000)
    S2, e2 = align_multistart(src, b, seed=5, max_points=1000, refine_points=2000)
    assert np.array_equal(S1, S2) and e1 == e2


def test_one_sided_icp_on_partial_source(shape_samples):
    # a partial scan (only the x < 0.2 part) registers onto the full shape with one-sided, trimmed ICP
    _, _, a, b = shape_samples
    part = a[a[:, 0] < 0.2]
    S_true = _similarity(1.2, _rot([0, 1, 0], 0.15), [0.05, 0.0, -0.05])
    tgt = apply_similarity(S_true, b)
    S, _ = scaled_icp(part, tgt, init=np.eye(4), iters=60, symmetric=False, trim=0.9)
    assert np.allclose(S, S_true, atol=3e-2)
    with pytest.raises(InputError, match="trim"):
        scaled_icp(part, tgt, trim=0.0)
