"""`rpg invert`: a user point cloud through select → encode → invert → modulate, with the noise file."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from rpg_cli.cli.app import app
from rpg_cli.io.pointcloud import PointCloud, save_point_cloud


def _sphere_cloud(path, n=3000, conf=True):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(n, 3)).astype(np.float32)
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    c = (1 + rng.random(n)).astype(np.float32) if conf else None
    save_point_cloud(path, PointCloud(points=0.8 * p, normals=p, confidence=c))


def test_invert_writes_noise_with_alpha_and_split(random_models, tmp_path):
    shape, _ = random_models
    cloud = tmp_path / "c.ply"
    _sphere_cloud(cloud)
    out = tmp_path / "noise.npz"
    res = CliRunner().invoke(app, ["invert", str(cloud), "-o", str(out), "--weights", str(shape), "--steps", "2", "-q"])
    assert res.exit_code == 0, res.output
    z = np.load(out)
    T = z["z_noise"].shape[0]
    q, r = z["token_split"]
    assert q + r == T and q == T // 2
    assert z["alpha"].shape == (q,) and 0.5 - 1e-6 <= z["alpha"].min() and z["alpha"].max() <= 1 + 1e-6
    # linear mapping with c_min 0.5: the lowest-confidence query gets exactly c_min, the highest 1
    assert abs(float(z["alpha"].min()) - 0.5) < 1e-5 and abs(float(z["alpha"].max()) - 1.0) < 1e-5
    assert np.isfinite(z["z_noise"]).all()
    # the same call again reuses everything and gives the same noise
    res2 = CliRunner().invoke(app, ["invert", str(cloud), "-o", str(tmp_path / "n2.npz"), "--weights", str(shape),
                                    "--steps", "2", "--work-dir", str(tmp_path / "noise.rpg"), "--json"])
    assert res2.exit_code == 0, res2.output
    import json

    doc = json.loads(res2.stdout)
    assert all(s["cached"] for s in doc["stages"])
    np.testing.assert_array_equal(np.load(tmp_path / "n2.npz")["z_noise"], z["z_noise"])


def test_invert_refuses_a_cloud_outside_the_cube(random_models, tmp_path):
    shape, _ = random_models
    cloud = tmp_path / "big.npy"
    np.save(cloud, np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32) * 5)
    res = CliRunner().invoke(app, ["invert", str(cloud), "-o", str(tmp_path / "n.npz"), "--weights", str(shape)])
    assert res.exit_code == 2 and "--normalize" in res.output
    assert not (tmp_path / "n.npz").exists()
    res = CliRunner().invoke(app, ["invert", str(cloud), "-o", str(tmp_path / "n.npz"), "--weights", str(shape),
                                   "--normalize", "--steps", "1", "--init", "pad", "-q"])
    assert res.exit_code == 0, res.output
    z = np.load(tmp_path / "n.npz")
    assert np.all(z["alpha"] == 1.0)  # pad: α = 1 for every inverted token
