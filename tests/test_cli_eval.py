"""`rpg eval`: JSON output, exit codes and one-line errors, the error mesh."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from rpg_cli.cli.app import app
from rpg_cli.metrics.evaluate import JSON_KEYS

runner = CliRunner()


def _sphere_file(tmp_path, name, radius, shift=(0.0, 0.0, 0.0)):
    m = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    m.apply_translation(shift)
    p = tmp_path / name
    m.export(p)
    return p


def _invoke(*args):
    return runner.invoke(app, ["eval", *map(str, args)])


def test_json_keys_and_values(tmp_path):
    gt = _sphere_file(tmp_path, "gt.ply", 1.0)
    pred = _sphere_file(tmp_path, "pred.obj", 1.05)
    r = _invoke(pred, gt, "--no-align", "--samples", 20000, "--json")
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1  # exactly one JSON object on stdout
    out = json.loads(lines[0])
    assert set(out) == set(JSON_KEYS)
    assert out["chamfer_l1"] == pytest.approx(0.05, rel=0.1)
    assert out["chamfer_l1_sum"] == pytest.approx(2 * out["chamfer_l1"])
    assert out["fscore"] == 1.0 and out["precision"] == 1.0 and out["recall"] == 1.0
    assert out["aligned"] is False and out["samples"] == 20000 and out["threshold"] == 0.1
    assert np.asarray(out["similarity"]).shape == (4, 4)
    # a tighter threshold through the flag
    r2 = _invoke(pred, gt, "--no-align", "--samples", 20000, "--threshold", 0.04, "--json")
    assert json.loads(r2.stdout)["fscore"] == 0.0


def test_aligned_point_cloud_pred_and_error_mesh(tmp_path):
    gt = _sphere_file(tmp_path, "gt.ply", 1.0)
    pts = trimesh.creation.icosphere(subdivisions=4, radius=2.0).sample(5000, seed=0) + 3.0
    pred = tmp_path / "pred.npy"
    np.save(pred, pts.astype(np.float32))
    err = tmp_path / "err.ply"
    r = _invoke(pred, gt, "--samples", 5000, "--json", "--error-mesh", err)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["aligned"] is True and out["scale"] == pytest.approx(0.5, rel=0.02)
    assert out["chamfer_l1"] < 0.03 and out["fscore"] > 0.99
    from rpg_cli.io import load_point_cloud

    pc = load_point_cloud(err)
    assert len(pc) == 5000 and pc.colors is not None
    assert np.abs(np.linalg.norm(pc.points, axis=1) - 1).max() < 0.05  # in the normalised GT frame


def test_error_mesh_for_mesh_pred(tmp_path):
    gt = _sphere_file(tmp_path, "gt.ply", 1.0)
    pred = _sphere_file(tmp_path, "pred.ply", 1.05)
    err = tmp_path / "err.ply"
    r = _invoke(pred, gt, "--no-align", "--samples", 5000, "--error-mesh", err)
    assert r.exit_code == 0, r.output
    assert "F-score" in r.stderr  # the human table goes to stderr with everything human-readable
    m = trimesh.load(err, process=False)
    assert len(m.faces) == len(trimesh.creation.icosphere(4).faces)
    assert m.visual.vertex_colors.shape[0] == len(m.vertices)


def test_missing_file_exit_2(tmp_path):
    gt = _sphere_file(tmp_path, "gt.ply", 1.0)
    r = _invoke(tmp_path / "nope.ply", gt, "--json")
    assert r.exit_code == 2
    assert r.stdout == ""
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and "nope.ply" in err and "not found" in err


def test_gt_without_faces_exit_2(tmp_path):
    pred = _sphere_file(tmp_path, "pred.ply", 1.0)
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(100, 3))).export(cloud)
    r = _invoke(pred, cloud)
    assert r.exit_code == 2
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and "cloud.ply" in err and "faces" in err


def test_bad_flags_exit_2(tmp_path):
    gt = _sphere_file(tmp_path, "gt.ply", 1.0)
    r = _invoke(gt, gt, "--threshold", -1)
    assert r.exit_code == 2 and "--threshold" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _invoke(gt, gt, "--samples", 0)
    assert r.exit_code == 2 and "--samples" in r.stderr


def test_figure_png(tmp_path):
    """The figure itself, at a small size (the CPU renderer is the slow part); the CLI path is checked
    for its argument errors only, to keep this file fast."""
    from PIL import Image

    from rpg_cli.metrics.figure import error_figure

    m = trimesh.creation.icosphere(subdivisions=2)
    err = np.linspace(0, 0.2, len(m.vertices))
    fig = tmp_path / "fig.png"
    error_figure(fig, m.vertices, m.faces, err, size=64)
    img = np.asarray(Image.open(fig).convert("RGB"))
    assert img.shape[1] == 4 * 64 and img.shape[0] > 64
    views = img[:64].reshape(64, 4, 64, 3)
    assert (views.min(axis=(0, 2, 3)) < 200).all()  # every view shows the object (not blank white)
    assert not (views == 255).all(axis=-1).all()
    gt = _sphere_file(tmp_path, "gt.ply", 1.0)
    r = _invoke(gt, gt, "--figure", tmp_path / "fig.jpg")
    assert r.exit_code == 2 and "--figure" in r.stderr
    cloud = tmp_path / "pred.npy"
    np.save(cloud, np.random.default_rng(0).normal(size=(50, 3)))
    r = _invoke(cloud, gt, "--figure", fig)
    assert r.exit_code == 2 and "point cloud" in r.stderr
