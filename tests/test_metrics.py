"""Surface sampling, Chamfer-L1 / F-score, the evaluation protocol and error colouring."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from rpg_cli.errors import InputError
from rpg_cli.geometry.icp import apply_similarity, yaw_rotations
from rpg_cli.metrics import (
    chamfer_l1,
    chamfer_l1_sum,
    error_colormap,
    error_per_vertex,
    error_vertex_colors,
    evaluate_meshes,
    evaluate_points,
    nearest_distances,
    precision_recall_fscore,
    sample_surface,
)
from rpg_cli.metrics.evaluate import JSON_KEYS

from conftest import asymmetric_mesh


def _sphere(r: float):
    m = trimesh.creation.icosphere(subdivisions=5, radius=r)
    return np.asarray(m.vertices), np.asarray(m.faces)




# --- sampling -----------------------------------------------------------------------------------


def test_sample_surface_shapes_seeded_and_on_surface():
    v, f = _sphere(1.0)
    p, fi = sample_surface(v, f, n=5000, seed=3)
    assert p.shape == (5000, 3) and fi.shape == (5000,) and fi.dtype == np.int64
    q, _ = sample_surface(v, f, n=5000, seed=3)
    r, _ = sample_surface(v, f, n=5000, seed=4)
    assert np.array_equal(p, q) and not np.allclose(p, r)
    # every point lies in the triangle it names (barycentric coordinates in [0, 1])
    tri = v[f[fi]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.abs(((p - tri[:, 0]) * n).sum(1)).max() < 1e-9  # on the plane
    radius = np.linalg.norm(p, axis=1)
    assert radius.max() <= 1.0 + 1e-9 and radius.min() > 0.99


def test_sample_surface_is_area_uniform():
    # two triangles with areas 1 and 3 → 1/4 and 3/4 of the samples; uniform within a triangle
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [5, 0, 0], [8, 0, 0], [5, 2, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    p, fi = sample_surface(v, f, n=40_000, seed=0)
    assert abs((fi == 0).mean() - 0.25) < 0.01
    # the centroid of uniform samples on a triangle is its centroid
    second = p[fi == 1]
    assert np.allclose(second.mean(0), v[3:].mean(0), atol=0.02)
    # uniform density: the fraction in the sub-triangle cut at half height is 1/4 (area ratio)
    first = p[fi == 0]
    assert abs((first[:, 1] > 1.0).mean() - 0.25) < 0.01


@pytest.mark.parametrize(
    "faces, msg",
    [
        (np.zeros((0, 3), dtype=np.int64), "no faces"),
        (np.array([[0, 0, 1]]), "zero surface area"),
        (np.array([[0, 1, 7]]), "indices"),
    ],
)
def test_sample_surface_rejects_degenerate(faces, msg):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    with pytest.raises(InputError, match=msg):
        sample_surface(v, faces, n=10)


# --- distances ----------------------------------------------------------------------------------


def test_metrics_match_bruteforce_cdist():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(300, 3, generator=g, dtype=torch.float64)
    b = torch.rand(200, 3, generator=g, dtype=torch.float64) * 1.2 + 0.1
    D = torch.cdist(a, b)
    d_ab, d_ba = D.min(1).values, D.min(0).values
    assert np.allclose(nearest_distances(a.numpy(), b.numpy()), d_ab.numpy(), atol=1e-12)
    cd = 0.5 * (d_ab.mean() + d_ba.mean()).item()
    assert chamfer_l1(a.numpy(), b.numpy()) == pytest.approx(cd, rel=1e-10)
    assert chamfer_l1_sum(a.numpy(), b.numpy()) == pytest.approx(2 * cd, rel=1e-10)
    tau = 0.08
    P = (d_ab < tau).double().mean().item()
    R = (d_ba < tau).double().mean().item()
    p, r, fs = precision_recall_fscore(a.numpy(), b.numpy(), tau)
    assert (p, r) == pytest.approx((P, R)) and 0 < P < 1 and 0 < R < 1 and P != R
    assert fs == pytest.approx(2 * P * R / (P + R))
    m = evaluate_points(a.numpy(), b.numpy(), tau)
    assert set(m) == {"chamfer_l1", "chamfer_l1_sum", "precision", "recall", "fscore"}
    assert m["chamfer_l1"] == pytest.approx(cd) and m["precision"] == pytest.approx(P)
    assert m["recall"] == pytest.approx(R) and m["fscore"] == pytest.approx(fs)


def test_precision_recall_directions():
    # pred is a subset of gt: perfect precision, recall = fraction of gt near pred
    gt = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], 1)
    pred = gt[:4]
    p, r, f = precision_recall_fscore(pred, gt, tau=0.5)
    assert p == 1.0 and r == pytest.approx(0.4) and f == pytest.approx(2 * 0.4 / 1.4)
    assert precision_recall_fscore(pred + 100, gt, 0.5) == (0.0, 0.0, 0.0)


# --- the protocol --------------------------------------------------------------------------------


def test_spheres_no_align():
    pred, gt = _sphere(1.05), _sphere(1.0)
    r = evaluate_meshes(pred, gt, samples=50_000, threshold=0.1, align=False)
    assert r.chamfer_l1 == pytest.approx(0.05, rel=0.03)
    assert r.chamfer_l1_sum == pytest.approx(2 * r.chamfer_l1)
    assert r.fscore == 1.0 and r.precision == 1.0 and r.recall == 1.0
    assert not r.aligned and r.scale == pytest.approx(1.0, abs=1e-6)
    r04 = evaluate_meshes(pred, gt, samples=50_000, threshold=0.04, align=False)
    assert r04.fscore == 0.0
    assert set(r.to_dict()) == set(JSON_KEYS)
    assert np.asarray(r.to_dict()["similarity"]).shape == (4, 4)


def test_no_align_uses_gt_frame():
    # GT and PRED the same sphere of radius 3 centred at (5, 0, 0): N_gt maps both to the unit sphere
    v, f = _sphere(3.0)
    v = v + np.array([5.0, 0, 0])
    r = evaluate_meshes((v, f), (v, f), samples=20_000, align=False)
    assert r.scale == pytest.approx(2 / 6, rel=1e-6)
    assert np.allclose(apply_similarity(r.similarity, np.array([[5.0, 0, 3]])), [[0, 0, 1]])
    self_cd = r.chamfer_l1  # sampling noise only (two different sample sets of one surface)
    assert self_cd < 0.015
    assert np.abs(r.gt_points).max() <= 1 + 1e-9
    # shifting PRED away is penalised when not aligned …
    far = evaluate_meshes((v + [0.6, 0, 0], f), (v, f), samples=20_000, align=False)
    assert far.chamfer_l1 > 5 * self_cd
    # … and recovered by alignment
    near = evaluate_meshes((v + [0.6, 0, 0], f), (v, f), samples=20_000, align=True)
    assert near.chamfer_l1 < 1.2 * self_cd


def test_aligned_rotated_scaled_copy():
    v, f = asymmetric_mesh()
    S = np.eye(4)
    S[:3, :3] = 2.5 * yaw_rotations(4)[1]  # 90° about +Y
    S[:3, 3] = (1.0, -3.0, 0.5)
    pred = (apply_similarity(S, v), f)
    raw = evaluate_meshes(pred, (v, f), samples=30_000, align=False)
    r = evaluate_meshes(pred, (v, f), samples=30_000, align=True)
    assert raw.chamfer_l1 > 0.3
    assert r.chamfer_l1 < 0.01 and r.fscore > 0.999
    # similarity maps PRED's original coordinates onto the normalised GT: r.similarity · S = N_gt
    assert np.allclose(r.similarity @ S, r.gt_normalization, atol=5e-3)
    assert r.scale == pytest.approx(r.gt_normalization[0, 0] / 2.5, rel=5e-3)


def test_point_cloud_pred_is_used_as_is():
    v, f = _sphere(1.0)
    pts, _ = sample_surface(*_sphere(1.05), n=20_000, seed=7)
    r = evaluate_meshes(pts, (v, f), samples=30_000, align=False)
    assert r.pred_points.shape == (20_000, 3)
    assert np.allclose(r.pred_points, pts)  # N_gt is the identity for this GT
    assert r.chamfer_l1 == pytest.approx(0.05, rel=0.1)
    sub = evaluate_meshes((pts, None), (v, f), samples=1000, align=False)
    assert sub.pred_points.shape == (1000, 3)


def test_gt_point_cloud_rejected():
    v, f = _sphere(1.0)
    with pytest.raises(InputError, match="gt.*faces"):
        evaluate_meshes((v, f), v, samples=100)
    with pytest.raises(InputError, match="threshold"):
        evaluate_meshes((v, f), (v, f), samples=100, threshold=0)


def test_evaluate_is_deterministic():
    v, f = asymmetric_mesh()
    pred = (apply_similarity(np.diag([1.3, 1.3, 1.3, 1.0]), v), f)
    a = evaluate_meshes(pred, (v, f), samples=3000, seed=1)
    b = evaluate_meshes(pred, (v, f), samples=3000, seed=1)
    assert a.to_dict() == b.to_dict()


# --- error colouring -----------------------------------------------------------------------------


def test_error_per_vertex_definition():
    gt = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0]], float)
    pred = np.array([[0, 0.1, 0], [1, 0.3, 0]], float)
    err = error_per_vertex(pred, gt)
    # vertex 0: 0.1 from GT; owns GT sample 0 (0.1). vertex 1: 0.3 from GT; owns samples 1 (0.3) and 2
    # (the far GT part it is responsible for: ‖(5,0,0) − (1,0.3,0)‖)
    assert err[0] == pytest.approx(0.1)
    assert err[1] == pytest.approx(np.hypot(4.0, 0.3))
    # a custom surface distance replaces the sample distance
    err2 = error_per_vertex(pred, gt, gt_surface_distance=lambda p: np.full(len(p), 10.0))
    assert np.allclose(err2, 10.0)


def test_error_colormap_clipped_viridis():
    c = error_colormap(np.array([-1.0, 0.0, 0.05, 0.1, 3.0]), vmax=0.1)
    assert c.shape == (5, 3) and c.dtype == np.uint8
    assert c[0].tolist() == c[1].tolist() == [68, 1, 84]  # viridis 0
    assert c[3].tolist() == c[4].tolist() == [253, 231, 37]  # viridis 1, clipped above 0.1
    assert c[2].tolist() == [33, 145, 140]  # viridis 0.5


def test_error_vertex_colors_on_spheres():
    pred, gt = _sphere(1.05), _sphere(1.0)
    r = evaluate_meshes(pred, gt, samples=50_000, align=False)
    v_n, err, col = error_vertex_colors(r, pred[0])
    assert v_n.shape == pred[0].shape and col.shape == (len(pred[0]), 3)
    assert np.median(err) == pytest.approx(0.05, abs=0.01)
