"""CA-VGGT v2 tooling: tools/train_vggt_v2.py (frame, losses, metrics, resumable run), the recon test set
(tools/make_recon_testset.py) and tools/bench_recon.py's rotation metrics."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TOOLS, load_tool

_tool = load_tool


tv = _tool("train_vggt_v2")
br = _tool("bench_recon")


def look_at(center: np.ndarray) -> np.ndarray:
    z = -center / np.linalg.norm(center)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    w = np.eye(4)
    w[:3, :3] = np.stack([x, y, z])
    w[:3, 3] = -w[:3, :3] @ center
    return w.astype(np.float32)


def sphere_views(azimuths_deg, size: int = 112, radius: float = 0.8, dist: float = 4.0, cx: float = 50.0):
    """Exact views of a sphere at the origin: rgb [S, H, W, 3] uint8, depth [S, H, W], K [S, 3, 3], w2c [S, 4, 4]."""
    w2c, Ks, depth = [], [], []
    for az in azimuths_deg:
        a = math.radians(az)
        c = np.array([dist * math.sin(a), 0.7, dist * math.cos(a)])
        w = look_at(c)
        K = np.array([[140.0, 0, cx], [0, 140.0, size / 2], [0, 0, 1]], np.float32)
        vv, uu = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
        rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
        d = rays @ w[:3, :3]  # world directions, not normalised; z-depth = s
        b = 2 * d @ c
        aa = (d * d).sum(-1)
        disc = b * b - 4 * aa * (c @ c - radius**2)
        s = np.where(disc > 0, (-b - np.sqrt(np.clip(disc, 0, None))) / (2 * aa), 0.0)
        w2c.append(w), Ks.append(K), depth.append(s.astype(np.float32))
    rgb = np.zeros((len(w2c), size, size, 3), np.uint8)
    return rgb, np.stack(depth), np.stack(Ks), np.stack(w2c)


def test_canonical_frame_puts_the_first_camera_in_the_front_quadrant():
    rgb, depth, K, w2c = sphere_views([100.0, 200.0])
    b = tv.canonical_views(rgb, depth, K, w2c)
    from rpg_cli.geometry.cameras import camera_centers

    c0 = camera_centers(b["w2c"][0])
    assert math.degrees(math.atan2(float(c0[0]), float(c0[2]))) == pytest.approx(10.0, abs=1e-3)  # 100° -> k = 1
    # the target points are the depths unprojected: they project back onto their pixel centres
    v = b["valid"][1]
    P = b["points"][1][v]
    xc = P @ b["w2c"][1, :3, :3].T + b["w2c"][1, :3, 3]
    u = b["K"][1, 0, 0] * xc[:, 0] / xc[:, 2] + b["K"][1, 0, 2]
    rows, cols = v.nonzero(as_tuple=True)
    assert torch.allclose(u, cols.float() + 0.5, atol=1e-3)
    assert torch.allclose(xc[:, 2], b["depth"][1][v], atol=1e-4)
    assert torch.allclose(P.norm(dim=-1), torch.full((P.shape[0],), 0.8), atol=1e-4)  # on the sphere
    # the pose encoding holds the same rotation (any quaternion sign)
    from rpg_cli.models.vggt.pose_enc import quat_to_mat

    assert torch.allclose(quat_to_mat(b["pose"][:, 3:7]), b["w2c"][:, :3, :3], atol=1e-5)


def test_camera_loss_compares_rotations_as_matrices():
    q = torch.nn.functional.normalize(torch.tensor([[0.3, -0.5, 0.2, 0.8]]), dim=-1)
    target = torch.cat([torch.zeros(1, 3), q, torch.ones(1, 2)], -1)[None]
    for pred_q in (-q, 2.5 * q):  # the same rotation: the other sign, another norm
        pred = torch.cat([torch.zeros(1, 3), pred_q, torch.ones(1, 2)], -1)[None]
        assert tv.camera_loss(pred, target)[1] < 1e-6
    other = torch.cat([torch.zeros(1, 3), torch.tensor([[0.0, 0.0, 0.0, 1.0]]), torch.ones(1, 2)], -1)[None]
    assert tv.camera_loss(other, target)[1] > 0.1


def test_align_distance_takes_out_only_the_cameras_distance():
    # GT: a camera 3 units from the origin; the prediction sees the same image from twice as far with twice
    # the focal length (a dolly zoom), its depths shifted by the extra distance
    D = 3.0
    q = torch.nn.functional.normalize(torch.tensor([0.1, 0.2, -0.1, 0.95]), dim=-1)
    fov = torch.tensor([0.6, 0.5])
    target = torch.cat([torch.tensor([0.1, -0.2, D]), q, fov])[None, None]
    pred = torch.cat([2 * target[..., :3], q[None, None], 2 * torch.atan(torch.tan(fov / 2) / 2)[None, None]], -1)
    depth_gt = D + 0.3 * torch.rand(1, 1, 8, 8, 1)
    depth_pred = depth_gt + float(target[0, 0, 2])  # each point's camera z moves by the origin's
    aligned, depth = tv.align_distance(pred, depth_pred, target)
    assert torch.allclose(aligned, target, atol=1e-5)
    assert torch.allclose(depth, depth_gt, atol=1e-5)
    assert all(x.item() < 1e-5 for x in tv.camera_loss(aligned, target))
    assert tv.camera_loss(pred, target)[0] > 0.5 and tv.camera_loss(pred, target)[2] > 0.1
    assert tv.distance_loss(pred, target).item() == pytest.approx(math.log(2.0), abs=1e-5)
    # direction, rotation and relief errors survive the alignment
    off = pred.clone()
    off[..., 0] += 1.0
    assert tv.camera_loss(tv.align_distance(off, None, target)[0], target)[0] > 0.1
    _, bumpy = tv.align_distance(pred, depth_pred + 0.2 * torch.rand(1, 1, 8, 8, 1), target)
    assert (bumpy - depth).abs().max() > 0.05


def test_aleatoric_term_is_minimal_where_confidence_is_alpha_over_error():
    gt = torch.zeros(1, 1, 40, 40, 3)
    pred = gt.clone()
    pred[..., 0] = 0.05  # error 0.05 everywhere: the optimum is conf = 0.2 / 0.05 = 4
    valid = torch.ones(1, 1, 40, 40, dtype=torch.bool)
    losses = {c: tv.regression_terms(pred, gt, torch.full((1, 1, 40, 40), c), valid)[0].item() for c in (2.0, 4.0, 8.0)}
    assert losses[4.0] < losses[2.0] and losses[4.0] < losses[8.0]
    # a constant error has no gradient term; the outlier filter keeps a few wild pixels out of the error term
    _, reg, grad, _ = tv.regression_terms(pred, gt, torch.full((1, 1, 40, 40), 4.0), valid)
    assert grad.item() == pytest.approx(0.0, abs=1e-7)
    wild = pred.clone()
    wild[..., 0] = torch.linspace(0.04, 0.06, 1600).reshape(40, 40)
    wild[0, 0, :2, :4, 0] = 50.0
    assert tv.regression_terms(wild, gt, torch.full((1, 1, 40, 40), 4.0), valid)[1].item() == pytest.approx(0.05, rel=0.02)


def test_spearman_and_rotation_metrics():
    a = torch.randn(200, dtype=torch.float64)
    assert tv.spearman(a, 3 * a + 1) == pytest.approx(1.0)
    assert tv.spearman(a, -a.exp()) == pytest.approx(-1.0)
    from scipy.stats import spearmanr

    b = a + torch.randn(200, dtype=torch.float64)
    assert tv.spearman(a, b) == pytest.approx(spearmanr(a.numpy(), b.numpy()).statistic, abs=1e-9)
    # relative rotation errors ignore a rotation of the whole rig; absolute ones do not
    from rpg_cli.geometry.silhouette import _rodrigues

    R = _rodrigues(torch.randn(4, 3, dtype=torch.float64)).numpy()
    G = _rodrigues(torch.tensor([0.0, 1.0, 0.2], dtype=torch.float64)).numpy()
    w_gt = np.tile(np.eye(4), (4, 1, 1))
    w_gt[:, :3, :3] = R
    w_pred = w_gt.copy()
    w_pred[:, :3, :3] = R @ G
    assert max(br.relative_rotation_errors_deg(w_pred, w_gt)) < 1e-5
    assert min(br.rotation_errors_deg(w_pred, w_gt)) > 40.0
    assert len(br.relative_rotation_errors_deg(w_pred, w_gt)) == 6


def test_camera_elevation_is_the_centres_height_angle_and_ignores_yaw():
    # look_at puts the camera at `c` looking at the origin: elevation = asin(c_y / |c|)
    for c, want in [((0.0, 2.0, 2.0), 45.0), ((3.0, -3.0 * math.sqrt(3), 0.0), -60.0), ((0.0, 0.0, 5.0), 0.0)]:
        w = torch.from_numpy(look_at(np.array(c)))
        assert float(tv.camera_elevations_deg(w)) == pytest.approx(want, abs=1e-4)
    w = torch.from_numpy(np.stack([look_at(np.array([4 * math.sin(a), 1.5, 4 * math.cos(a)])) for a in np.linspace(0, 6, 5)]))
    el = tv.camera_elevations_deg(w)
    assert torch.allclose(el, el[0].expand(5), atol=1e-4)  # a turn about Y keeps the elevation
    assert float(el[0]) == pytest.approx(math.degrees(math.atan2(1.5, 4.0)), abs=1e-4)
    # the pose encoding's round trip: pose_w2c gives back the camera the encoding came from
    from rpg_cli.models.vggt.pose_enc import extri_intri_to_pose_encoding

    K = torch.tensor([[100.0, 0, 56], [0, 100.0, 56], [0, 0, 1]]).expand(5, 3, 3)
    pose = extri_intri_to_pose_encoding(w[None, :, :3], K[None], (112, 112))[0]
    assert torch.allclose(tv.pose_w2c(pose), w[:, :3], atol=1e-5)


def test_init_from_copies_matching_tensors_only(tmp_path):
    from rpg_cli.models.vggt.vggt import VGGT, save_pretrained

    torch.manual_seed(0)
    src = VGGT.from_config(tv.PRESETS["s"])
    save_pretrained(src, tmp_path / "s")
    dst = VGGT.from_config(tv.PRESETS["s"])
    got, total = tv.init_from(dst, tmp_path / "s")
    assert got == total
    assert all(torch.equal(a, b) for a, b in zip(src.state_dict().values(), dst.state_dict().values()))
    bigger = VGGT.from_config(tv.PRESETS["m"])
    got, total = tv.init_from(bigger, tmp_path / "s")
    assert 0 < got < total  # e.g. the camera/register tokens' shapes differ, LayerScale etc. match nothing


def _write_shards(root: Path, split: str, items: range, size: int = 112) -> None:
    (root / split).mkdir(parents=True)
    rows = [sphere_views([10.0 * i, 10.0 * i + 70, 10.0 * i + 150, 10.0 * i + 230], size=size, cx=56.0 + i)
            for i in items]
    rgb = np.stack([r[0] for r in rows])
    rgba = np.concatenate([rgb + 200, np.full(rgb.shape[:-1] + (1,), 255, np.uint8)], -1)
    np.savez(root / split / f"views_{items.start:07d}.npz", rgba=rgba, depth=np.stack([r[1] for r in rows]).astype(np.float16),
             K=np.stack([r[2] for r in rows]), w2c=np.stack([r[3] for r in rows]), item=np.arange(items.start, items.stop),
             seed=np.arange(items.start, items.stop), family=np.array(["sphere"] * len(items)),
             camera_seed=np.arange(items.start, items.stop) + 11)


def test_trainer_runs_resumes_and_exports(tmp_path):
    """Three steps on synthetic shards, validation, best export, then a resumed sitting that stops at once."""
    data = tmp_path / "data"
    _write_shards(data, "train", range(0, 3))
    _write_shards(data, "val", range(0, 1))
    run = tmp_path / "checkpoints" / "vggt_v2-s"
    cmd = [sys.executable, str(TOOLS / "train_vggt_v2.py"), "--size", "s", "--total-steps", "3", "--batch", "1",
           "--views", "1-2", "--val-every", "2", "--val-shapes", "1", "--threads", "1", "--data", str(data),
           "--run", str(run), "--export", str(tmp_path / "export"), "--warmup", "2"]
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["step"] == 3 and ck["run"]["cursor"] == {"n": 3, "seed": 0, "epoch": 0, "pos": 3}
    assert (run / "ckpt.pt").stat().st_size < 50e6
    hist = json.loads((run / "curve.json").read_text())
    assert [h["step"] for h in hist] == [2, 3] and all(h["val"] > 0 for h in hist)
    assert all(h["val_origin_err"] == pytest.approx(0.8, abs=0.01) for h in hist)  # the sphere of radius 0.8
    assert (run / "curve.png").is_file()
    best = torch.load(tmp_path / "export" / "best.pt", weights_only=False)
    from rpg_cli.models.vggt.vggt import VGGT

    VGGT.from_config(best["config"]).load_state_dict(best["state_dict"])
    assert best["config"]["rpg"]["kind"] == "ca-vggt" and best["meta"]["step"] in (2, 3)
    ship = _tool("ship_tiny")
    out = ship.ship_vggt(tmp_path / "export" / "best.pt", tmp_path / "shipped")
    shipped = json.loads((out / "config.json").read_text())["rpg"]
    assert shipped["training"]["generation"] == "v2" and shipped["training"]["trainer"] == "tools/train_vggt_v2.py"
    assert shipped["training"]["steps"] == best["meta"]["step"]
    assert shipped["points_from"] == json.loads((ship.VGGT_DIR / "config.json").read_text())["rpg"]["points_from"]
    from rpg_cli.models.vggt.vggt import from_pretrained

    assert from_pretrained(out).kind == "ca-vggt"
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    log = (tmp_path / "export" / "train.log").read_text()
    assert "resumed at step 3" in log and torch.load(run / "ckpt.pt", weights_only=False)["run"]["step"] == 3


def test_testset_is_two_rounds_of_fifty_test_shapes_across_families():
    ts = _tool("make_recon_testset")
    from rpg_cli.corpus import CATEGORIES, split_of

    fams = [f for f, _ in ts.TEST_SET]
    assert len(ts.TEST_SET) == 100 and len(set(fams)) == 50 and set(fams) <= set(CATEGORIES)
    assert len({s for _, s in ts.TEST_SET}) == 100  # every object its own shape
    assert ts.TEST_SET[:50] == ts.FIRST_ROUND and ts.FIRST_ROUND[0] == ("chair", 200101)  # the 50 (and 25) unchanged
    assert fams[:50] == fams[50:]  # the second round: the same families in the same order
    assert all(split_of(s) == "test" for _, s in ts.TEST_SET)
    assert not {s for _, s in ts.TEST_SET} & {200001, 200002, 200003, 200004}  # the shipped examples


@pytest.mark.parametrize("count", ["0", "101"])
def test_testset_count_outside_the_set_is_a_usage_error_and_writes_nothing(tmp_path, count):
    out = tmp_path / "ts"
    r = subprocess.run([sys.executable, str(TOOLS / "make_recon_testset.py"), "--out", str(out), "--count", count],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--count: between 1 and 100" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


def test_world_items_of_one_seed_get_their_own_cameras():
    """The world plan gives every family the same seeds; the cameras must still differ per item (the first
    world renders drew them from the seed alone: 28 camera rigs for 1,500 shapes)."""
    mwd = load_tool("make_world_data")
    a, b = mwd.camera_seed("chair", 1000), mwd.camera_seed("table", 1000)
    assert a != b and a == mwd.camera_seed("chair", 1000) and mwd.camera_seed("chair", 1001) not in (a, b)
    from rpg_cli.render.protocols import bench_cameras

    assert not torch.allclose(bench_cameras(4, 64, a).w2c, bench_cameras(4, 64, b).w2c)


def test_trainer_refuses_views_shards_without_per_item_cameras(tmp_path):
    data = tmp_path / "data"
    _write_shards(data, "train", range(0, 2))
    f = data / "train" / "views_0000000.npz"
    with np.load(f) as d:
        old = {k: d[k] for k in d.files if k != "camera_seed"}
    np.savez(f, **old)
    tv = load_tool("train_vggt_v2")
    with pytest.raises(SystemExit, match="views_0000000.npz: written without per-item cameras"):
        tv.WorldViews(data, "train")


def _box_points(half=(1.0, 0.3, 0.5), yaw_deg: float = 0.0, tilt_deg: float = 0.0, n: int = 4000) -> np.ndarray:
    """Points on the faces of a box of half-extents `half`, turned `yaw_deg` about Y after `tilt_deg` about X."""
    rng = np.random.default_rng(0)
    h = np.asarray(half)
    p = rng.uniform(-1, 1, (n, 3)) * h
    k = np.arange(n) % 3
    p[np.arange(n), k] = np.where(rng.uniform(size=n) < 0.5, -1, 1) * h[k]
    a, b = math.radians(yaw_deg), math.radians(tilt_deg)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    return p @ (Ry @ Rx).T


def test_yaw_alignment_ratio_tells_posed_shapes_from_turned_ones():
    """1 for an axis-aligned box, also after a quarter turn or a tilt about X (its X edges still show the
    turn about Y); above 1.1 when turned 10° or 30° about Y, tilted or not; 1 for a shape symmetric about Y
    (a sphere's visible points)."""
    r = tv.yaw_alignment_ratio
    assert r(_box_points()) == pytest.approx(1.0, abs=0.02)
    assert r(_box_points(yaw_deg=90.0)) == pytest.approx(1.0, abs=0.02)
    assert r(_box_points(tilt_deg=35.0)) == pytest.approx(1.0, abs=0.02)
    assert min(r(_box_points(yaw_deg=10.0)), r(_box_points(yaw_deg=30.0)), r(_box_points(yaw_deg=30.0, tilt_deg=35.0))) > 1.1
    rgb, depth, K, w2c = sphere_views([0.0, 90.0, 180.0, 270.0])
    pts = tv.visible_points(depth, K, w2c)
    assert np.allclose(np.linalg.norm(pts, axis=1), 0.8, atol=1e-3)  # the unprojection lands on the sphere
    assert r(pts) < 1.05


def test_canonical_rows_keep_the_shapes_under_the_ratio():
    class D:
        cat = {"yaw_ratio": np.array([1.0, 1.3, 1.05, 2.0], np.float32)}

        def __len__(self):
            return 4

    assert tv.canonical_rows(D(), 1.1).tolist() == [0, 2] and tv.canonical_rows(D(), 0).tolist() == [0, 1, 2, 3]


def test_orbit_cost_tells_a_search_failure_from_a_found_camera_set():
    # the shipped chair: the stage's search finds its cameras; the version-3 search (survivors ranked by
    # tangency, 8 kept) does not, though the true cameras are more coherent than what it returns
    boc = _tool("bench_orbit_cost")
    rc = Path(__file__).resolve().parents[1] / "examples" / "chair_200001" / "render_cond"
    found = boc.score_object(rc, "9,18,19,20", 20.0)
    assert found["verdict"] == "ok" and found["rel_rot_err_median_deg"] < 10.0
    old = boc.score_object(rc, "9,18,19,20", 20.0, solver={"keep": 8, "rank_pixels": None})
    assert old["verdict"] == "search", old
    assert old["cost_gt_px"] < old["cost_solution_px"]
    assert found["cost_solution_px"] <= old["cost_solution_px"]
    # its refined candidates: the first is the solution, so the nearest is at least as near (22° here)
    assert old["nearest_candidate_deg"] <= old["rel_rot_err_median_deg"]
    # on the reconstruction input's masks (cut 4x coarser, what the search used before version 5) one of the 8
    # is within 20° (16°: a better ranking among them would have fixed this search), "reachable"; and the
    # coarse masks tell the true cameras from that wrong solution less well
    coarse = boc.score_object(rc, "9,18,19,20", 20.0, solver={"keep": 8, "rank_pixels": None}, masks_from="recon")
    assert coarse["verdict"] == "search" and coarse["reachable"] is True
    assert coarse["nearest_candidate_deg"] <= 20.0 < coarse["rel_rot_err_median_deg"]
    assert old["cost_gt_px"] / old["cost_solution_px"] < 0.5 * coarse["cost_gt_px"] / coarse["cost_solution_px"]
    assert "nearest_candidate_deg" not in found  # the stage's own cameras: no candidates to report
