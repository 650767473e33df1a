"""Shape-model v2 tooling: tools/train_dit_v2.py (frame of the targets, resumable run, export) and
tools/ship_tiny.py's v2 shipping into the official layout."""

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

td = load_tool("train_dit_v2")

TINY_VAE = dict(td.C.VAE_PARAMS, num_latents=16, embed_dim=4, width=32, heads=2, num_decoder_layers=1, pc_size=256)


def _look_at(center: np.ndarray) -> np.ndarray:
    z = -center / np.linalg.norm(center)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    w = np.eye(4, dtype=np.float32)
    w[:3, :3] = np.stack([x, y, z])
    w[:3, 3] = -w[:3, :3] @ center
    return w


def _sphere_surface(n: int, rng: np.random.Generator, r: float = 0.7) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([d * r, d], 1).astype(np.float16)


def _write_data(root: Path, split: str, items: range, views: int = 4, size: int = 112) -> None:
    rng = np.random.default_rng(items.start)
    out = root / split
    out.mkdir(parents=True)
    n = len(items)
    surf = np.stack([_sphere_surface(1024, rng) for _ in items])
    np.savez(out / f"geo_{items.start:07d}.npz", surf=surf, item=np.arange(items.start, items.stop),
             seed=np.arange(items.start, items.stop) + 100)
    rgba = np.full((n, views, size, size, 4), 255, np.uint8)
    depth = np.zeros((n, views, size, size), np.float16)
    depth[..., 30:80, 35:75] = 3.0  # a foreground box: the crop follows it
    rgba[..., 30:80, 35:75, :3] = 90
    K = np.tile(np.array([[120.0, 0, 56], [0, 120.0, 56], [0, 0, 1]], np.float32), (n, views, 1, 1))
    w2c = np.stack([[_look_at(np.array([3 * math.sin(a), 1.0, 3 * math.cos(a)]))
                     for a in rng.uniform(0, 2 * math.pi, views)] for _ in items])
    np.savez(out / f"views_{items.start:07d}.npz", rgba=rgba, depth=depth, K=K, w2c=w2c.astype(np.float32),
             item=np.arange(items.start, items.stop), seed=np.arange(items.start, items.stop) + 100,
             camera_seed=np.arange(items.start, items.stop) + 7)


def _tiny_vae(path: Path) -> None:
    from rpg_cli.models.hunyuan.vae import ShapeVAE

    torch.manual_seed(0)
    vae = ShapeVAE(**TINY_VAE)
    torch.save({"params": dict(TINY_VAE, scale_factor=0.5), "state_dict": vae.state_dict(),
                "meta": {"step": 7, "val": {"full": 0.1, "partial_half": 0.2}, "latent_std": 2.0, "size": "test",
                         "shapes": 3, "wall_s": 1.0, "bf16": True}}, path)


def test_targets_are_the_latents_of_the_turn_that_puts_view_0_in_front():
    """sample_condition picks latent turn j with R_j moving the first camera into canonical_yaw_k == 0,
    and the rays are those of the cameras turned by R_j (so the shape and the cameras turn together)."""
    from rpg_cli.geometry.cameras import camera_centers, canonical_yaw_k, rot_y_quarter, transform_cameras

    views = {"imgs": np.zeros((1, 4, 3, 112, 112), np.float16), "item": np.array([5]),
             "K": np.tile(np.array([[120.0, 0, 56], [0, 120.0, 56], [0, 0, 1]], np.float32), (1, 4, 1, 1))}
    lat = {5: torch.arange(4, dtype=torch.float32)[:, None, None].expand(4, 2, 3).clone()}
    for az in (10.0, 100.0, 190.0, 280.0):
        a = math.radians(az)
        cams = [_look_at(np.array([3 * math.sin(a + k), 0.5, 3 * math.cos(a + k)])) for k in (0.0, 1.0, 2.0, 3.0)]
        views["w2c"] = np.stack(cams)[None]
        rng = np.random.default_rng(0)
        _, rays, target = td.sample_condition(views, np.array([0]), lat, 1, rng)
        j = int(target[0, 0, 0])
        rng = np.random.default_rng(0)  # the same view draw
        vs = rng.permutation(np.sort(rng.choice(4, 1, replace=False)))
        S = torch.eye(4)
        S[:3, :3] = rot_y_quarter(j)
        turned = transform_cameras(torch.from_numpy(views["w2c"][0, vs]), S)
        assert canonical_yaw_k(camera_centers(turned[0])) == 0
        from rpg_cli.geometry.plucker import patch_ray_embedding

        expect = patch_ray_embedding(torch.from_numpy(views["K"][0, vs]), turned, 112, 112, 14)
        torch.testing.assert_close(rays[0], expect)


def test_dino_inputs_follow_the_rendered_mask_and_are_cached(tmp_path):
    _write_data(tmp_path, "train", range(0, 2))
    vs = td.WorldViews(tmp_path, "train")
    assert vs.cat["imgs"].shape == (2, 4, 3, 112, 112) and vs.cat["imgs"].dtype == np.float16
    # the 40 x 50 foreground box fills (1 - 0.15) of the crop's side: f scales by 112 / ceil(50 / 0.85)
    side = math.ceil(50 / 0.85)
    np.testing.assert_allclose(vs.cat["K"][0, 0, 0, 0], 120.0 * 112 / side, rtol=1e-5)
    cache = tmp_path / "train" / "dino112_views_0000000.npz"
    assert cache.is_file()
    again = td.WorldViews(tmp_path, "train")
    np.testing.assert_array_equal(again.cat["imgs"], vs.cat["imgs"])


def test_dit_trainer_runs_resumes_exports_and_ships(tmp_path):
    data = tmp_path / "data"
    _write_data(data, "train", range(0, 3))
    _write_data(data, "val", range(0, 2))
    vae = tmp_path / "vae.pt"
    _tiny_vae(vae)
    run = tmp_path / "checkpoints" / "dit_v2-s"
    export = tmp_path / "export"
    cmd = [sys.executable, str(TOOLS / "train_dit_v2.py"), "--size", "s", "--vae", str(vae), "--total-steps", "3",
           "--batch", "2", "--val-every", "2", "--val-shapes", "2", "--threads", "1", "--data", str(data),
           "--run", str(run), "--export", str(export), "--warmup", "2", "--latents", str(tmp_path / "lat")]
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["step"] == 3 and ck["run"]["cursor"] == {"n": 3, "seed": 0, "epoch": 1, "pos": 3}
    # 6 draws over 3 shapes: the second epoch is used up (it wraps at the next draw)
    hist = json.loads((run / "curve.json").read_text())
    assert [h["step"] for h in hist] == [2, 3] and all(h["val"] > 0 and h["val_ema"] > 0 for h in hist)
    assert all(h["val_ema_uncond"] > 0 and h["val_ema_uncond"] != h["val_ema"] for h in hist)  # the zeroed context differs
    ema = torch.load(run / "ema.pt", weights_only=False)
    assert ema["step"] == 3 and ema["updates"] == 3 and set(ema["shadow"]) <= set(ck["model"])
    lat_dirs = list((tmp_path / "lat" / "train").glob("*"))
    assert [p.name for p in lat_dirs] == [td.vae_tag(vae)] and len(list((tmp_path / "lat" / "val").glob("*/lat_*")))
    assert len(lat_dirs) == 1 and len(list(lat_dirs[0].glob("lat_*.pt"))) == 1
    blob = torch.load(next(lat_dirs[0].glob("lat_*.pt")), weights_only=True)
    assert blob["lat"].shape == (3, 4, 16, 4)  # 3 shapes x 4 quarter turns x T x C
    best = torch.load(export / "best.pt", weights_only=False)
    assert best["meta"]["vae_tag"] == td.vae_tag(vae) and best["dit_params"]["input_size"] == 16
    assert best["meta"]["weights"] in ("raw", "ema")
    resume = cmd[:2] + cmd[4:]  # without --size: the run's own size is kept, and named so in the log
    subprocess.run(resume, check=True, capture_output=True, env=env)
    log = (export / "train.log").read_text()
    assert "resumed at step 3" in log and "weight EMA resumed (3 updates)" in log
    assert "size s: DiT" in log.split("resumed at step 3")[1] and "size m" not in log

    # the sample-quality benchmark runs on the same data and scores every shape for each export
    report = tmp_path / "samples.json"
    subprocess.run([sys.executable, str(TOOLS / "eval_dit_v2.py"), str(export / "best.pt"), "--vae", str(vae),
                    "--data", str(data), "--latents", str(tmp_path / "lat"), "--shapes", "2", "--steps", "2",
                    "--resolution", "16", "--unconditional", "--pad", "--seen-tol", "1.0", "--from-path", "0.3,0.999",
                    "--json", str(report)],
                   check=True, capture_output=True,
                   env=env)
    rep = json.loads(report.read_text())
    assert rep["shapes"] == 2 and len(rep["ceiling"]) == 2
    assert [r["item"] for r in rep["exports"][str(export / "best.pt")]["rows"]] == [0, 1]
    fm = rep["exports"][str(export / "best.pt")]["flow_mse"]
    assert fm["conditional"] > 0 and fm["unconditional"] > 0 and fm["conditional"] != fm["unconditional"]
    assert [r["item"] for r in rep["exports"][str(export / "best.pt")]["rows_unconditional"]] == [0, 1]
    # --pad: the visible half's T/2 = 8 tokens inverted, padded to 16 and sampled, for every shape
    ex = rep["exports"][str(export / "best.pt")]
    assert rep["pad_skipped"] == [] and [r["item"] for r in rep["ceiling_half"]] == [0, 1]
    assert [r["item"] for r in ex["rows_pad"]] == [0, 1]
    assert all(r["roundtrip_rmse"] >= 0 for r in ex["rows_half_roundtrip"])
    # --from-path: a start next to the shape's own latent decodes like the VAE ceiling
    assert sorted(ex["rows_from_path"]) == ["0.3", "0.999"]
    near = ex["rows_from_path"]["0.999"]
    assert [r["item"] for r in near] == [0, 1]
    assert all(abs(r["cd"] - c["cd"]) < 0.02 * max(c["cd"], 0.05) for r, c in zip(near, rep["ceiling"]))
    assert all(0 < r["seen_points"] < 1024 for r in rep["ceiling_half"])  # the front of the sphere only

    ship = load_tool("ship_tiny")
    out = ship.ship_shape_v2(vae, export / "best.pt", tmp_path / "shipped")
    from rpg_cli.models.hunyuan.loader import from_pretrained

    m = from_pretrained(out)
    assert m.multiview and m.vae.config.num_latents == 16
    got = m.dit.state_dict()
    assert set(got) == set(best["dit"]) and all(torch.equal(got[k].float(), v.float()) for k, v in best["dit"].items())
    assert m.scale_factor == 0.5
    import yaml

    cfg = yaml.safe_load((out / "hunyuan3d-dit-v2-1" / "config.yaml").read_text())
    tr = cfg["rpg"]["training"]
    assert tr["generation"] == "v2" and tr["vae"]["steps"] == 7 and tr["dit"]["vae_tag"] == td.vae_tag(vae)
    # the command line records measured pipeline defaults in the rpg block, which the pipeline reads
    cli_out = tmp_path / "shipped_cli"
    res = subprocess.run([sys.executable, str(TOOLS / "ship_tiny.py"), "shape-v2", str(vae), str(export / "best.pt"),
                          str(cli_out), "--set", "guidance=3", "--set", "decode_band=null", "--set", "cpu_dtype=fp32",
                          "--set", "candidates=3"],
                         capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    from rpg_cli.stages.model_configs import read_shape_config

    summary = read_shape_config(str(cli_out))
    assert (summary.guidance, summary.decode_band, summary.cpu_dtype, summary.candidates) == (3.0, None, "fp32", 3)
    assert read_shape_config(str(out)).guidance == 5.0  # nothing recorded: Hunyuan3D-2.1's default
    bad = subprocess.run([sys.executable, str(TOOLS / "ship_tiny.py"), "shape-v2", str(vae), str(export / "best.pt"),
                          str(tmp_path / "bad"), "--set", "steps=9"], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "KEY one of guidance" in bad.stderr and not (tmp_path / "bad").exists()
    for wrong, says in (("decode_band=-1", "decode_band"), ("cpu_dtype=fp8", "cpu_dtype"), ("guidance=high", "guidance"),
                        ("candidates=0", "candidates")):
        bad = subprocess.run([sys.executable, str(TOOLS / "ship_tiny.py"), "shape-v2", str(vae), str(export / "best.pt"),
                              str(tmp_path / "bad"), "--set", wrong], capture_output=True, text=True, env=env)
        assert bad.returncode == 2 and says in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
        assert not (tmp_path / "bad").exists()
    other = tmp_path / "other.pt"
    _tiny_vae(other)
    torch.save({**torch.load(other, weights_only=False), "meta": {"step": 8}}, other)  # a different file
    try:
        ship.ship_shape_v2(other, export / "best.pt", tmp_path / "wrong")
    except SystemExit as e:
        assert "trained on VAE" in str(e)
    else:
        raise AssertionError("a DiT shipped with a VAE it was not trained on")


def test_seen_mask_keeps_what_the_rendered_depth_shows():
    ev = load_tool("eval_dit_v2")
    w2c = _look_at(np.array([0.0, 0.0, 3.0]))  # on +Z looking at the origin; camera z = 3 - world z
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]], np.float32)
    depth = np.full((1, 64, 64), 2.0, np.float32)
    depth[0, :, :8] = 0.0  # background at the left border
    pts = np.array([[0.0, 0.0, 1.0],     # depth 2.0: the visible surface
                    [0.0, 0.0, -1.0],    # depth 4.0: behind it, occluded
                    [5.0, 0.0, 1.0],     # projects outside the image
                    [0.0, 0.0, 4.0],     # behind the camera
                    [-1.2, 0.0, 1.0]])   # at depth 2.0 but over a background pixel (u = 32 - 30)
    assert ev.seen_mask(pts, depth, K[None], w2c[None]).tolist() == [True, False, False, False, False]
    both = ev.seen_mask(pts, np.concatenate([depth, np.full((1, 64, 64), 4.0, np.float32)]), np.stack([K, K]),
                        np.stack([w2c, w2c]))
    assert both.tolist() == [True, True, False, False, False]  # a second view sees what the first hid


def _write_geo(root: Path, split: str, items: range, n_surf: int = 8192, n_vol: int = 4096) -> None:
    """Spheres of radius 0.5-0.8 in the make_world_data.py geo layout (exact SDFs, positive inside)."""
    rng = np.random.default_rng(items.start + 7)
    rows = {k: [] for k in ("surf", "near", "near_sdf", "vol", "vol_sdf")}
    for _ in items:
        r = rng.uniform(0.5, 0.8)
        s = _sphere_surface(n_surf, rng, r).astype(np.float32)
        near = s[:, :3] + rng.normal(size=(n_surf, 3)) * np.where(np.arange(n_surf) < n_surf // 2, 0.01, 0.05)[:, None]
        vol = rng.uniform(-1.05, 1.05, (n_vol, 3))
        for k, v in (("surf", s), ("near", near), ("near_sdf", r - np.linalg.norm(near, axis=1)), ("vol", vol),
                     ("vol_sdf", r - np.linalg.norm(vol, axis=1))):
            rows[k].append(v.astype(np.float16))
    (root / split).mkdir(parents=True, exist_ok=True)
    np.savez(root / split / f"geo_{items.start:07d}.npz", item=np.arange(items.start, items.stop),
             seed=np.arange(items.start, items.stop), **{k: np.stack(v) for k, v in rows.items()})


def test_vae_trainer_runs_resumes_extends_tails_and_exports(tmp_path):
    data = tmp_path / "data"
    _write_geo(data, "train", range(0, 3))
    _write_geo(data, "val", range(0, 2))
    run, export = tmp_path / "checkpoints" / "vae_v2-s", tmp_path / "export"
    cmd = [sys.executable, str(TOOLS / "train_vae_v2.py"), "--size", "s", "--total-steps", "2", "--batch", "2",
           "--val-every", "2", "--val-shapes", "2", "--threads", "1", "--data", str(data), "--run", str(run),
           "--export", str(export), "--warmup", "1"]
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["step"] == 2 and ck["run"]["total"] == 2 and (run / "optim.pt").is_file()
    assert ck["run"]["cursor"] == {"n": 3, "seed": 0, "epoch": 1, "pos": 1}
    best = torch.load(export / "best.pt", weights_only=False)
    from rpg_cli.models.hunyuan.vae import ShapeVAE

    ShapeVAE(**best["params"]).load_state_dict(best["state_dict"])
    assert best["meta"]["step"] == 2 and 0 < best["params"]["scale_factor"] < 100
    subprocess.run(cmd + ["--extend-to", "3"], check=True, capture_output=True, env=env)
    log = (export / "train.log").read_text()
    assert "resumed at step 2" in log and "extended from 2 to 3" in log
    assert torch.load(run / "ckpt.pt", weights_only=False)["run"]["step"] == 3
    bad = subprocess.run(cmd + ["--tail", "0"], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "--tail 0: a tail is at least one step" in bad.stderr and "Traceback" not in bad.stderr
    subprocess.run(cmd + ["--tail", "1"], check=True, capture_output=True, env=env)  # one more step, to the floor
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["step"] == 4 and ck["run"]["total"] == 4 and ck["run"]["tail"]["start"] == 3
    assert "cosine tail: from step 3" in (export / "train.log").read_text()


def _cond_pretrain_data(root: Path) -> None:
    """Views of the DiT trainer's fixture, with geo shards that carry exact sphere SDF samples."""
    for split, items in (("train", range(0, 3)), ("val", range(0, 2))):
        _write_data(root, split, items)
        _write_geo(root, split, items, n_surf=1024, n_vol=512)  # replaces the views fixture's surface-only geo


def _fit_field(pc, vae, model, batch, steps: int, lr: float):
    """AdamW on one batch -> (first loss, last loss, last sign accuracy); every step must reach the conditioner."""
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    first, _ = pc.field_loss(vae, model, *batch, False)
    for _ in range(steps):
        loss, _ = pc.field_loss(vae, model, *batch, False)
        opt.zero_grad()
        loss.backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.cond.parameters())
        opt.step()
    last, sign = pc.field_loss(vae, model, *batch, False)
    return first, last, sign


def test_conditioner_pretraining_learns_through_the_frozen_decoder(tmp_path):
    pc = load_tool("pretrain_conditioner_v2")
    from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner
    from rpg_cli.models.hunyuan.vae import ShapeVAE

    data = tmp_path / "data"
    _cond_pretrain_data(data)
    torch.manual_seed(0)
    vae = ShapeVAE(**TINY_VAE).eval().requires_grad_(False)
    before = {k: v.clone() for k, v in vae.state_dict().items()}
    cond = MultiViewConditioner(td.DINO_V2, multiview=True)
    model = pc.ConditionerPretrain(cond, pc.LatentHead(16, 4, cond.context_dim, layers=1))
    views, geo = td.WorldViews(data, "train").cat, pc.GeoSDF(data, "train").cat
    geo_row = {int(i): r for r, i in enumerate(geo["item"])}
    b = pc.make_batch(views, geo, geo_row, np.arange(3), 2, 64, 32, np.random.default_rng(0))
    assert b[0].shape[:2] == (3, 2) and b[2].shape == (3, 96, 3) and b[3].shape == (3, 96)
    first, last, sign = _fit_field(pc, vae, model, b, steps=30, lr=3e-3)
    # the best this random decoder can do for these shapes: the latents optimised directly
    z = torch.zeros(3, 16, 4, requires_grad=True)
    zopt = torch.optim.Adam([z], lr=3e-2)
    target = (b[3] * 10).clamp(-1, 1)
    for _ in range(200):
        floor = (vae.query_sdf(b[2], vae.decode(z)) - target).abs().mean()
        zopt.zero_grad()
        floor.backward()
        zopt.step()
    assert last.item() - floor.item() < 0.3 * (first.item() - floor.item()) and 0 <= sign.item() <= 1
    assert all(torch.equal(before[k], v) for k, v in vae.state_dict().items())  # the decoder stays frozen
    # the SDF points are turned with the frame of the first view: |x| is unchanged, the coordinates are not
    xyz0, sdf0 = pc.sdf_points(geo, 0, 0, 8, 4, None)
    xyz1, sdf1 = pc.sdf_points(geo, 0, 1, 8, 4, None)
    assert torch.equal(sdf0, sdf1) and torch.allclose(xyz0.norm(dim=1), xyz1.norm(dim=1), atol=1e-5)
    assert not torch.allclose(xyz0, xyz1)

    # the point head reads the field from the images alone: it fits these three spheres (no decoder floor)
    torch.manual_seed(0)
    model = pc.ConditionerPretrain(MultiViewConditioner(td.DINO_V2, multiview=True), pc.PointHead(128, layers=1))
    first, last, sign = _fit_field(pc, vae, model, b, steps=40, lr=1e-3)
    assert last.item() < 0.5 * first.item() and sign.item() > 0.8


def test_conditioner_pretraining_runs_resumes_and_initialises_the_dit(tmp_path):
    data = tmp_path / "data"
    _cond_pretrain_data(data)
    vae = tmp_path / "vae.pt"
    _tiny_vae(vae)
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    run, export = tmp_path / "checkpoints" / "cond_v2", tmp_path / "cond_export"
    cmd = [sys.executable, str(TOOLS / "pretrain_conditioner_v2.py"), "--vae", str(vae), "--data", str(data),
           "--total-steps", "3", "--batch", "2", "--val-every", "2", "--val-shapes", "2", "--near", "32",
           "--vol", "16", "--head-layers", "1", "--threads", "1", "--run", str(run), "--export", str(export)]
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    hist = json.loads((run / "curve.json").read_text())
    assert [h["step"] for h in hist] == [2, 3]
    assert all(h["val"] > 0 and 0 <= h["val_sign"] <= 1 and h["val_zero_context"] > 0 for h in hist)
    best = torch.load(export / "best.pt", weights_only=False)
    assert best["dino_config"] == td.DINO_V2 and best["meta"]["vae_tag"] == td.vae_tag(vae)
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    assert "resumed at step 3" in (export / "train.log").read_text()

    # the DiT trainer takes the pretrained conditioner once per run, with fresh moments for it
    dit_run, dit_export = tmp_path / "checkpoints" / "dit_v2-s", tmp_path / "dit_export"
    dcmd = [sys.executable, str(TOOLS / "train_dit_v2.py"), "--size", "s", "--vae", str(vae), "--total-steps", "2",
            "--warmup", "1", "--val-every", "5", "--batch", "2", "--threads", "1", "--data", str(data), "--run",
            str(dit_run), "--export", str(dit_export), "--latents", str(tmp_path / "lat"), "--init-conditioner",
            str(export / "best.pt"), "--freeze-conditioner-steps", "5", "--pair-tokens"]
    subprocess.run(dcmd, check=True, capture_output=True, env=env)
    ck = torch.load(dit_run / "ckpt.pt", weights_only=False)
    assert ck["run"]["step"] == 2 and ck["run"]["args"]["init_conditioner_step"] == 0
    # two steps trained, the conditioner held fixed (--freeze-conditioner-steps 5) while the DiT moved
    assert all(torch.equal(ck["model"][f"cond.{k}"], v) for k, v in best["conditioner"].items())
    ema = torch.load(dit_run / "ema.pt", weights_only=False)["shadow"]
    assert all(torch.equal(ema[f"cond.{k}"], v.float()) for k, v in best["conditioner"].items()
               if v.dtype.is_floating_point)
    assert ck["run"]["args"]["init_conditioner"] == str(export / "best.pt")
    subprocess.run(dcmd, check=True, capture_output=True, env=env)
    log = (dit_export / "train.log").read_text()
    assert log.count("conditioner initialised from") == 1  # not again on resume
    assert log.count("data tokens paired with the noise tokens") == 2 and ck["run"]["args"]["pair_tokens"] is True
    # a paired run is validated, and its best weights chosen, with its targets paired
    hist = json.loads((dit_run / "curve.json").read_text())
    assert hist and all(h["val_paired"] > 0 and h["val_ema_paired_uncond"] > 0 and "val" not in h for h in hist)
    assert ck["run"]["args"]["best_metric"] == "val_paired" and ck["run"]["best_val"] == pytest.approx(
        min(min(h["val_paired"], h["val_ema_paired"]) for h in hist))
    assert (dit_export / "best.pt").exists() and "now chosen by" not in log
    # an unpaired run that turns pairing on starts its best anew
    plain_run = tmp_path / "checkpoints" / "dit_v2-plain"
    pcmd = [c for c in dcmd if c not in ("--pair-tokens",)]
    pcmd[pcmd.index(str(dit_run))] = str(plain_run)
    subprocess.run(pcmd, check=True, capture_output=True, env=env)
    assert "val" in json.loads((plain_run / "curve.json").read_text())[-1]
    subprocess.run(pcmd + ["--extend-to", "3", "--pair-tokens"], check=True, capture_output=True, env=env)
    log = (dit_export / "train.log").read_text()
    assert "best weights now chosen by val_paired" in log
    last = json.loads((plain_run / "curve.json").read_text())[-1]
    assert last["step"] == 3 and "val_paired" in last


def test_flow_times_uniform_or_logit_normal():
    gen = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    u = td.draw_t(20000, gen())
    assert torch.equal(u, td.draw_t(20000, gen()))  # the run's generator decides the draws
    assert 0 <= float(u.min()) and float(u.max()) < 1 and abs(float(u.mean()) - 0.5) < 0.01
    ln = td.draw_t(20000, gen(), "logit-normal", -0.5, 1.0)
    assert 0 < float(ln.min()) and float(ln.max()) < 1
    assert float(ln.median()) == pytest.approx(float(torch.sigmoid(torch.tensor(-0.5))), abs=0.01)  # toward noise
    assert float((ln < 0.35).float().mean()) > 0.45 > float((u < 0.35).float().mean())
    assert float(torch.logit(ln).std()) == pytest.approx(1.0, abs=0.03)
    with pytest.raises(ValueError):
        td.draw_t(4, gen(), "cosine")


def test_pair_tokens_reorders_each_set_onto_its_noise():
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(2, 32, 8, generator=g)
    perm = torch.stack([torch.randperm(32, generator=g) for _ in range(2)])
    x1 = torch.stack([x0[b, perm[b]] for b in range(2)]) + 0.01 * torch.randn(2, 32, 8, generator=g)
    paired = td.pair_tokens(x1, x0)
    assert torch.allclose(paired, x0, atol=0.05)  # a shuffled copy of the noise goes back to the noise's order
    for b in range(2):  # always a reordering of the same set
        assert torch.equal(paired[b][torch.argsort(paired[b][:, 0])], x1[b][torch.argsort(x1[b][:, 0])])
    far = torch.randn(2, 32, 8, generator=g) * 2 + 1
    cost = lambda z: float((z - x0).square().sum())  # noqa: E731
    assert cost(td.pair_tokens(far, x0)) < cost(far)  # never farther than the order it came in



def _small_dit_run(tmp_path: Path, steps: int):
    """Three train and two val shapes, a tiny VAE and the DiT trainer's command for a `steps`-step s run that
    validates at its end -> (data, vae, run, export, cmd, env)."""
    data = tmp_path / "data"
    _write_data(data, "train", range(0, 3))
    _write_data(data, "val", range(0, 2))
    vae = tmp_path / "vae.pt"
    _tiny_vae(vae)
    run, export = tmp_path / "run", tmp_path / "export"
    cmd = [sys.executable, str(TOOLS / "train_dit_v2.py"), "--size", "s", "--vae", str(vae), "--total-steps",
           str(steps), "--batch", "2", "--val-every", str(steps), "--val-shapes", "2", "--threads", "1", "--data",
           str(data), "--run", str(run), "--export", str(export), "--warmup", "1", "--latents", str(tmp_path / "lat")]
    return data, vae, run, export, cmd, {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}


def test_the_dit_trainer_resumed_without_lr_keeps_the_rate_the_run_was_started_with(tmp_path):
    """A run started at --lr 1e-3 and extended without --lr trains on at 1e-3 (the trainer's default used to
    win: 4e-4); a later --lr is recorded and kept. One warm-up step: the base rate at steps 0 and 1 (the cosine's
    start), 0.525 of it at step 2 of 3 (halfway down to the floor 0.05)."""
    data, vae, run, export, cmd, env = _small_dit_run(tmp_path, steps=1)

    def rate() -> tuple[float, float]:
        ckpt = torch.load(run / "ckpt.pt", weights_only=False)
        opt = torch.load(run / "optim.pt", weights_only=False)["opt"]
        return ckpt["run"]["args"]["lr"], opt["param_groups"][0]["lr"]

    subprocess.run(cmd + ["--lr", "1e-3"], check=True, capture_output=True, env=env)
    assert rate() == (pytest.approx(1e-3), pytest.approx(1e-3))
    subprocess.run(cmd + ["--extend-to", "2"], check=True, capture_output=True, env=env)
    assert rate() == (pytest.approx(1e-3), pytest.approx(1e-3))
    subprocess.run(cmd + ["--extend-to", "3", "--lr", "2e-4"], check=True, capture_output=True, env=env)
    assert rate() == (pytest.approx(2e-4), pytest.approx(0.525 * 2e-4))
    assert "base lr 0.001 -> 0.0002 (--lr)" in (export / "train.log").read_text()


def test_a_finer_conditioner_patch_trains_evaluates_and_ships_with_its_own_rays(tmp_path):
    """`--patch-size 8`: 196 patches per 112 px view instead of 64; the run records it, feeds rays per 8 px patch,
    the sample benchmark rebuilds its rays for that conditioner, and the shipped folder loads with it."""
    data, vae, run, export, cmd, env = _small_dit_run(tmp_path, steps=1)
    bad = subprocess.run(cmd + ["--patch-size", "5"], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "--patch-size 5: it must divide the 112 px" in bad.stderr and not run.exists()
    subprocess.run(cmd + ["--patch-size", "8"], check=True, capture_output=True, env=env)
    args = torch.load(run / "ckpt.pt", weights_only=False)["run"]["args"]
    assert args["dino_config"]["patch_size"] == 8 and args["dit_params"]["text_len"] == 4 * (1 + 14 * 14)
    report = tmp_path / "samples.json"
    subprocess.run([sys.executable, str(TOOLS / "eval_dit_v2.py"), str(export / "best.pt"), "--vae", str(vae),
                    "--data", str(data), "--latents", str(tmp_path / "lat"), "--shapes", "1", "--steps", "1",
                    "--resolution", "16", "--json", str(report)], check=True, capture_output=True, env=env)
    assert len(json.loads(report.read_text())["exports"][str(export / "best.pt")]["rows"]) == 1
    shipped = load_tool("ship_tiny").ship_shape_v2(vae, export / "best.pt", tmp_path / "shipped")
    from rpg_cli.models.hunyuan.loader import from_pretrained

    m = from_pretrained(shipped)
    assert m.conditioner.patch_size == 8
    views = td.WorldViews(data, "val").cat
    imgs, rays, _ = td.view_condition(views, 0, np.arange(2), 8)
    assert rays.shape == (2, 196, 6)
    with torch.no_grad():
        ctx = m.conditioner(imgs[None], rays[None])
    assert ctx.shape[1] == 2 * (1 + 196)

def test_half_token_steps_train_on_the_pipelines_half_latents_and_the_ema_export_ships(tmp_path):
    """`--half-tokens 1`: every step's targets are T/2-token latents (the first T/2 farthest points, as the
    pipeline's pad/interp encode them), cached beside the full ones and validated; the run's weight EMA then
    exports (tools/export_dit_ema.py) with the lineage that shipping records."""
    data, vae, run, export, cmd, env = _small_dit_run(tmp_path, steps=2)
    cmd += ["--half-tokens", "1", "--pair-tokens"]
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    half_dir = tmp_path / "lat" / "train" / f"{td.vae_tag(vae)}-t8"
    blob = torch.load(next(half_dir.glob("lat_*.pt")), weights_only=True)
    assert blob["lat"].shape == (3, 4, 8, 4)  # 3 shapes x 4 quarter turns x T/2 x C
    full = torch.load(next((tmp_path / "lat" / "train" / td.vae_tag(vae)).glob("lat_*.pt")), weights_only=True)
    assert full["lat"].shape == (3, 4, 16, 4) and not torch.equal(full["lat"][:, :, :8], blob["lat"])
    log = (export / "train.log").read_text()
    assert "100% of the steps on 8-token latents" in log
    hist = json.loads((run / "curve.json").read_text())
    assert hist[-1]["val_ema_paired_half"] > 0 and hist[-1]["val_ema_paired_half"] != hist[-1]["val_ema_paired"]
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["args"]["half_tokens"] == 1.0
    # a resumed sitting keeps the run's share without the flag
    assert cmd[-3:] == ["--half-tokens", "1", "--pair-tokens"]
    subprocess.run(cmd[:-3] + ["--extend-to", "3"], check=True, capture_output=True, env=env)
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["step"] == 3 and ck["run"]["args"]["half_tokens"] == 1.0 and ck["run"]["args"]["pair_tokens"]

    out = tmp_path / "ema.pt"
    subprocess.run([sys.executable, str(TOOLS / "export_dit_ema.py"), str(run), str(vae), str(out)], check=True,
                   capture_output=True, env=env)
    meta = torch.load(out, weights_only=False)["meta"]
    assert meta["weights"] == "ema" and meta["step"] == 3 and meta["shapes"] == 3 and meta["wall_s"] > 0
    hist = json.loads((run / "curve.json").read_text())
    assert hist[-1]["step"] == 3 and meta["val"] == hist[-1]["val_ema_paired"] and meta["pair_tokens"]
    raw = tmp_path / "raw.pt"
    subprocess.run([sys.executable, str(TOOLS / "export_dit_ema.py"), "--raw", str(run), str(vae), str(raw)],
                   check=True, capture_output=True, env=env)
    rx, ex = torch.load(raw, weights_only=False), torch.load(out, weights_only=False)
    assert rx["meta"]["weights"] == "raw" and rx["meta"]["val"] == hist[-1]["val_paired"]
    model = torch.load(run / "ckpt.pt", weights_only=False)["model"]
    assert all(torch.equal(v, model["dit." + k]) for k, v in rx["dit"].items())
    assert any(not torch.equal(v, rx["dit"][k]) for k, v in ex["dit"].items())  # the EMA is another average
    shipped = load_tool("ship_tiny").ship_shape_v2(vae, out, tmp_path / "shipped")
    import yaml

    cfg = yaml.safe_load((shipped / "hunyuan3d-dit-v2-1" / "config.yaml").read_text())
    assert cfg["rpg"]["training"]["dit"]["steps"] == 3
    assert meta["val_step"] == 3 and cfg["rpg"]["training"]["dit"]["val_step"] == 3
    assert cfg["rpg"]["training"]["dit"]["recipe"]["half_tokens"] == 1.0 and meta["recipe"]["pair_tokens"] is True


def test_an_export_between_validations_records_the_latest_validation_and_the_recipe():
    """A run stopped at 13,625 with validation every 200 steps: the export's val is step 13,600's (not NaN), and
    the recipe (a resumed sitting keeps it) travels with the weights; the EMA and raw exports read their own keys."""
    meta_of = load_tool("export_dit_ema")._meta
    run = {"args": {"size": "s", "batch": 16, "lr": 4e-4, "pair_tokens": True, "family_repeat": {"legacy": 3},
                    "t_sampling": "logit-normal", "half_tokens": None},
           "cursor": {"n": 2284}, "elapsed": 10.0,
           "history": [{"step": 13400, "val_ema_paired": 0.18, "val_paired": 0.19},
                       {"step": 13600, "val_ema_paired": 0.17, "val_paired": 0.185},
                       {"step": 13800, "val_ema_paired": 0.16}]}  # a later sitting's line must not count
    m = meta_of(run, 13625, "tag")
    assert m["val"] == 0.17 and m["val_step"] == 13600 and m["shapes"] == 2284
    assert m["recipe"] == {"batch": 16, "pair_tokens": True, "family_repeat": {"legacy": 3}, "t_sampling": "logit-normal"}
    assert meta_of(run, 13625, "tag", raw=True)["val"] == 0.185
    never = meta_of({"args": {}, "history": [{"step": 5, "train": 1.0}]}, 5, "tag")
    assert math.isnan(never["val"]) and never["val_step"] is None


def _tiny_shipped(folder: Path) -> None:
    """A seeded multi-view shape model in the official layout, with the TINY_VAE (scale_factor 0.5)."""
    from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner
    from rpg_cli.models.hunyuan.dit import ShapeDiT
    from rpg_cli.models.hunyuan.loader import make_config, save_pretrained
    from rpg_cli.models.hunyuan.vae import ShapeVAE

    torch.manual_seed(0)
    vae_params = dict(TINY_VAE, scale_factor=0.5)
    dit_params = dict(td.dit_params("s", vae_params), hidden_size=32, depth=2, num_heads=2)
    modules = {"model": ShapeDiT(**dit_params), "vae": ShapeVAE(**vae_params),
               "conditioner": MultiViewConditioner(td.DINO_V2, multiview=True)}
    cfg = make_config(dit_params, vae_params, td.DINO_V2, rpg={"multiview": True, "guidance": 1.0,
                                                                "training": {"vae": {"steps": 7}}},
                      image_size=td.IMAGE_SIZE)
    save_pretrained(modules, folder, config=cfg)


def test_a_decoder_finetune_keeps_the_latent_space_and_ships_under_the_same_dit(tmp_path):
    """`train_vae_v2.py --init-from BASE --freeze-encoder` trains the decoder side only (the encoder, pre_kl and
    scale_factor stay BASE's, also in a resumed sitting without the flags); `ship_tiny.py shape-vae` puts that
    decoder under BASE's DiT and refuses a VAE whose encoder moved."""
    from rpg_cli.models.hunyuan.loader import from_pretrained

    base = tmp_path / "base"
    _tiny_shipped(base)
    data = tmp_path / "data"
    _write_geo(data, "train", range(0, 3))
    _write_geo(data, "val", range(0, 2))
    run, export = tmp_path / "run", tmp_path / "export"
    cmd = [sys.executable, str(TOOLS / "train_vae_v2.py"), "--total-steps", "2", "--batch", "2", "--val-every", "1",
           "--val-shapes", "2", "--threads", "1", "--data", str(data), "--run", str(run), "--export", str(export),
           "--warmup", "1", "--lr", "1e-2"]
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    subprocess.run(cmd + ["--init-from", str(base), "--freeze-encoder", "--latent-noise", "0.2"], check=True,
                   capture_output=True, env=env)
    subprocess.run(cmd + ["--extend-to", "3"], check=True, capture_output=True, env=env)  # flags kept by the run
    assert "decoder side" in (export / "train.log").read_text()
    before = from_pretrained(base)
    old = before.vae.state_dict()
    final = torch.load(run / "ckpt.pt", weights_only=False)
    assert final["run"]["step"] == 3 and final["run"]["args"]["freeze_encoder"]
    assert final["run"]["args"]["latent_noise"] == 0.2  # kept: the resumed sitting still noises and picks on noise
    last = final["run"]["history"][-1]
    assert last["val"] == last["val_full_noised"] and last["val_full_noised"] != last["val_full"]
    now = {k[len("model."):] if k.startswith("model.") else k: v for k, v in final["model"].items()}
    assert all(torch.equal(v, now[k]) for k, v in old.items() if k.startswith(("encoder.", "pre_kl.")))
    assert any(not torch.equal(v, now[k]) for k, v in old.items() if k.startswith("geo_decoder."))
    best = torch.load(export / "best.pt", weights_only=False)
    assert best["params"]["scale_factor"] == 0.5 and best["meta"]["freeze_encoder"]

    out = tmp_path / "shipped"  # through the command line: --base names the shipped folder it was tuned from
    subprocess.run([sys.executable, str(TOOLS / "ship_tiny.py"), "shape-vae", str(export / "best.pt"), str(out),
                    "--base", str(base)], check=True, capture_output=True, env=env)
    after = from_pretrained(out)
    assert all(torch.equal(v, before.dit.state_dict()[k]) for k, v in after.dit.state_dict().items())
    assert all(torch.equal(v, best["state_dict"][k]) for k, v in after.vae.state_dict().items())
    assert after.scale_factor == 0.5 and after.rpg["guidance"] == 1.0
    assert after.rpg["training"]["vae"]["steps"] == 7
    assert after.rpg["training"]["vae"]["decoder_finetune"]["steps"] == best["meta"]["step"]

    moved = dict(best, state_dict={k: (v + 1 if k.startswith("pre_kl.") else v) for k, v in best["state_dict"].items()})
    torch.save(moved, tmp_path / "moved.pt")
    with pytest.raises(SystemExit, match="encoder"):
        load_tool("ship_tiny").ship_decoder_finetune(tmp_path / "moved.pt", base, tmp_path / "refused")


def test_latent_noise_perturbs_the_decoded_latent_by_its_own_std_per_shape():
    """forward_loss's `latent_noise`: zero noise is the clean loss; a seeded generator gives the same noised loss twice;
    noise on one shape of two leaves the other's prediction unchanged."""
    tv = load_tool("train_vae_v2")
    torch.manual_seed(0)
    vae = tv.ShapeVAE(**TINY_VAE).eval()
    rng = np.random.default_rng(0)
    surf = torch.from_numpy(_sphere_surface(256, rng)).float()
    rows = torch.stack([torch.cat([surf, torch.zeros(256, 1)], 1)] * 2)
    xyz = torch.from_numpy(rng.uniform(-1, 1, (2, 64, 3)).astype(np.float32))
    sdf = 0.7 - xyz.norm(dim=-1)
    batch = (rows, rows[:, :16], xyz, sdf)
    clean = tv.forward_loss(vae, batch, 0.0, False, False)[1]
    zero = tv.forward_loss(vae, batch, 0.0, False, False, torch.zeros(2), torch.Generator().manual_seed(1))[1]
    assert torch.equal(clean, zero)
    a = tv.forward_loss(vae, batch, 0.0, False, False, torch.tensor([0.5, 0.5]), torch.Generator().manual_seed(1))[1]
    b = tv.forward_loss(vae, batch, 0.0, False, False, torch.tensor([0.5, 0.5]), torch.Generator().manual_seed(1))[1]
    assert torch.equal(a, b) and not torch.equal(a, clean)
    seen = []
    hook = vae.geo_decoder.register_forward_hook(lambda m, i, o: seen.append(o.detach().clone()))
    tv.forward_loss(vae, batch, 0.0, False, False)
    tv.forward_loss(vae, batch, 0.0, False, False, torch.tensor([0.0, 0.5]), torch.Generator().manual_seed(1))
    hook.remove()
    assert torch.equal(seen[0][0], seen[1][0]) and not torch.allclose(seen[0][1], seen[1][1])


def test_carry_comments_keeps_the_figures_behind_unchanged_defaults():
    carry = load_tool("ship_tiny").carry_comments
    old = "rpg:\n  guidance: 1.0  # w = 1 beats 2 and 5\n  candidates: 3  # c3 against c1\n  a: 1\n"
    new = "rpg:\n  guidance: 1.0\n  candidates: 1\n  a: 1\n  b: 2\n"
    assert carry(old, new) == "rpg:\n  guidance: 1.0  # w = 1 beats 2 and 5\n  candidates: 1\n  a: 1\n  b: 2\n"


def test_decoder_finetune_tools_refuse_bad_input_in_one_line_with_nothing_written(tmp_path):
    """A missing --init-from folder, or a file that is not a VAE export for `ship_tiny.py shape-vae`: exit 2, one
    line on stderr (no traceback), no run, export or shipped folder left behind."""
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    run, export = tmp_path / "run", tmp_path / "export"
    res = subprocess.run([sys.executable, str(TOOLS / "train_vae_v2.py"), "--init-from", str(tmp_path / "nope"),
                          "--run", str(run), "--export", str(export)], capture_output=True, text=True, env=env)
    assert res.returncode == 2 and "--init-from" in res.stderr and "Traceback" not in res.stderr
    assert not run.exists() and not export.exists()
    res = subprocess.run([sys.executable, str(TOOLS / "train_vae_v2.py"), "--size", "xs", "--latent-noise", "0.2",
                          "--run", str(run), "--export", str(export)], capture_output=True, text=True, env=env)
    assert res.returncode == 2 and "--latent-noise needs" in res.stderr and "Traceback" not in res.stderr
    assert not run.exists() and not export.exists()
    not_vae = tmp_path / "dit.pt"
    torch.save({"dit": {}, "meta": {}}, not_vae)
    out = tmp_path / "shipped"
    res = subprocess.run([sys.executable, str(TOOLS / "ship_tiny.py"), "shape-vae", str(not_vae), str(out)],
                         capture_output=True, text=True, env=env)
    assert res.returncode == 2 and "not a tools/train_vae_v2.py export" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not out.exists()
    res = subprocess.run([sys.executable, str(TOOLS / "ship_tiny.py"), "shape-vae", str(not_vae), str(out),
                          "--base", str(tmp_path / "no_base")], capture_output=True, text=True, env=env)
    assert res.returncode == 2 and "usage" in res.stderr and "--base DIR" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not out.exists()


def test_a_dit_run_may_warm_start_from_a_shipped_pair_in_another_vaes_latent_space(tmp_path):
    """`--init-from FOLDER --new-latent-space`: the run starts at FOLDER's DiT and conditioner although its VAE encodes
    otherwise (a VAE trained afresh, same tokens x channels); the exports and a `ship_tiny.py shape-v2` pair record
    the warm start, and `shape-dit` refuses to put it under FOLDER's VAE. Latents of another token shape, or the flag
    without --init-from: the argparse error line names it, exit 2, nothing written."""
    from rpg_cli.models.hunyuan.loader import from_pretrained
    from rpg_cli.models.hunyuan.vae import ShapeVAE

    base = tmp_path / "base"
    _tiny_shipped(base)
    fresh = tmp_path / "vae_fresh.pt"
    _vae_export_of(base, fresh, encoder_shift=0.05)  # another latent space of the same token shape
    data = tmp_path / "data"
    _write_data(data, "train", range(0, 3))
    _write_data(data, "val", range(0, 2))
    run, export = tmp_path / "run", tmp_path / "export"
    cmd = [sys.executable, str(TOOLS / "train_dit_v2.py"), "--batch", "2", "--val-every", "1", "--val-shapes", "2",
           "--threads", "1", "--data", str(data), "--warmup", "1", "--latents", str(tmp_path / "lat")]
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    res = subprocess.run(cmd + ["--vae", str(fresh), "--run", str(run), "--export", str(export), "--init-from",
                                str(base), "--new-latent-space", "--total-steps", "1", "--lr", "1e-12"],
                         capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    before = from_pretrained(base)
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["args"]["new_latent_space"] is True and ck["run"]["args"]["init_from"] == str(base)
    start = {**{f"dit.{k}": v for k, v in before.dit.state_dict().items()},
             **{f"cond.{k}": v for k, v in before.conditioner.state_dict().items()}}
    assert max((ck["model"][k] - v).abs().max().item() for k, v in start.items()) < 1e-6
    best = torch.load(export / "best.pt", weights_only=False)
    assert best["meta"]["new_latent_space"] is True and best["meta"]["init_from"] == str(base)
    ship = load_tool("ship_tiny")
    m = from_pretrained(ship.ship_shape_v2(fresh, export / "best.pt", tmp_path / "shipped"))
    dit_entry, vae_entry = m.rpg["training"]["dit"], m.rpg["training"]["vae"]
    assert dit_entry["init_from"] == str(base) and dit_entry["new_latent_space"] is True
    # the warm-started VAE's lineage too: where it began, and the architecture it kept (it has no --size)
    assert vae_entry["init_from"] == str(base) and vae_entry["size"] == "rpg-tiny (width 32, 16 x 4 tokens)"
    assert not torch.equal(m.vae.state_dict()["pre_kl.weight"], before.vae.state_dict()["pre_kl.weight"])
    with pytest.raises(SystemExit, match="encodes unlike"):  # its DiT reads the fresh VAE's latents, not base's
        ship.ship_dit_finetune(export / "best.pt", base, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()

    other = tmp_path / "vae_other_tokens.pt"
    params = dict(TINY_VAE, num_latents=8, scale_factor=0.5)
    torch.save({"params": params, "state_dict": ShapeVAE(**params).state_dict(), "meta": {}}, other)
    for extra, says, folder in ((["--vae", str(other), "--init-from", str(base), "--new-latent-space"], "tokens",
                                 "other_tokens"),
                                (["--vae", str(fresh), "--new-latent-space"], "only with --init-from", "no_init")):
        r2, e2 = tmp_path / folder / "run", tmp_path / folder / "export"
        res = subprocess.run(cmd + ["--run", str(r2), "--export", str(e2)] + extra, capture_output=True, text=True,
                             env=env)
        assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert says in res.stderr.strip().splitlines()[-1] and not (tmp_path / folder).exists()


def _vae_export_of(folder: Path, path: Path, decoder_shift: float = 0.0, encoder_shift: float = 0.0) -> None:
    """`folder`'s VAE as a train_vae_v2.py export, its decoder (and, to make a wrong one, its encoder) moved."""
    from rpg_cli.models.hunyuan.loader import from_pretrained

    m = from_pretrained(folder)
    sd = {k: v + (encoder_shift if k.startswith("pre_kl.") else decoder_shift if k.startswith("geo_decoder.") else 0.0)
          for k, v in m.vae.state_dict().items()}
    torch.save({"params": dict(TINY_VAE, scale_factor=m.scale_factor), "state_dict": sd,
                "meta": {"step": 5, "val": {"full": 0.1}, "latent_std": 1.0, "size": None, "init_from": str(folder),
                         "freeze_encoder": True, "shapes": 3, "wall_s": 1.0, "bf16": False}}, path)


def test_a_dit_run_from_a_shipped_model_starts_at_its_weights_in_its_latent_space(tmp_path):
    """`train_dit_v2.py --init-from FOLDER`: the run has FOLDER's DiT and conditioner sizes (not --size's) and starts
    at their weights; a resumed sitting without the flag keeps that architecture; the EMA export and ship_tiny carry
    it. A VAE of another latent space, or a folder given to a run that began elsewhere: one line, exit 2, nothing
    written."""
    from rpg_cli.models.hunyuan.loader import from_pretrained

    base = tmp_path / "base"
    _tiny_shipped(base)
    vae = tmp_path / "vae_dec.pt"
    _vae_export_of(base, vae, decoder_shift=0.01)  # a decoder fine-tune: same encoder, so the same latent space
    data = tmp_path / "data"
    _write_data(data, "train", range(0, 3))
    _write_data(data, "val", range(0, 2))
    run, export = tmp_path / "run", tmp_path / "export"
    cmd = [sys.executable, str(TOOLS / "train_dit_v2.py"), "--vae", str(vae), "--batch", "2", "--val-every", "1",
           "--val-shapes", "2", "--threads", "1", "--data", str(data), "--run", str(run), "--export", str(export),
           "--warmup", "1", "--latents", str(tmp_path / "lat")]
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    res = subprocess.run(cmd + ["--init-from", str(base), "--total-steps", "1", "--lr", "1e-12"],
                         capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    before = from_pretrained(base)
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["args"]["dit_params"]["hidden_size"] == 32 and ck["run"]["args"]["init_from"] == str(base)
    start = {**{f"dit.{k}": v for k, v in before.dit.state_dict().items()},
             **{f"cond.{k}": v for k, v in before.conditioner.state_dict().items()}}
    assert set(ck["model"]) == set(start)
    assert max((ck["model"][k] - v).abs().max().item() for k, v in start.items()) < 1e-6  # one step at lr 1e-12
    res = subprocess.run(cmd + ["--extend-to", "2", "--lr", "1e-3"], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr  # resumed without the flag: the recorded architecture, not --size m's
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert ck["run"]["step"] == 2 and any(not torch.equal(ck["model"][k], v) for k, v in start.items())
    best = torch.load(export / "best.pt", weights_only=False)
    assert best["dit_params"] == dict(before.config["model"]["params"]) and best["meta"]["init_from"] == str(base)
    ema_out = tmp_path / "ema.pt"
    subprocess.run([sys.executable, str(TOOLS / "export_dit_ema.py"), str(run), str(vae), str(ema_out)],
                   check=True, capture_output=True, env=env)
    ex = torch.load(ema_out, weights_only=False)
    assert ex["dit_params"]["hidden_size"] == 32 and ex["dino_config"] == best["dino_config"]
    shipped = load_tool("ship_tiny").ship_shape_v2(vae, ema_out, tmp_path / "shipped")
    m = from_pretrained(shipped)
    assert m.config["model"]["params"]["hidden_size"] == 32 and m.config["model"]["params"]["depth"] == 2
    assert all(torch.equal(m.dit.state_dict()[k].float(), v.float()) for k, v in ex["dit"].items())

    wrong = tmp_path / "vae_enc.pt"
    _vae_export_of(base, wrong, encoder_shift=0.01)  # another latent space
    for extra, says, folder in ((["--vae", str(wrong), "--init-from", str(base)], "encoder", "wrong_space"),
                                (["--init-from", str(tmp_path / "nope")], "--init-from", "missing")):
        r2, e2 = tmp_path / folder / "run", tmp_path / folder / "export"
        res = subprocess.run(cmd[:2] + ["--vae", str(vae), "--data", str(data), "--run", str(r2), "--export", str(e2)]
                             + extra, capture_output=True, text=True, env=env)
        assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not (tmp_path / folder).exists()
    scratch = tmp_path / "scratch_run"
    res = subprocess.run(cmd[:2] + ["--size", "s", "--vae", str(vae), "--data", str(data), "--run", str(scratch),
                                    "--export", str(tmp_path / "scratch_export"), "--total-steps", "1",
                                    "--val-every", "5", "--batch", "2", "--threads", "1", "--latents",
                                    str(tmp_path / "lat")], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    log_before = (tmp_path / "scratch_export" / "train.log").read_text()
    res = subprocess.run(cmd[:2] + ["--vae", str(vae), "--data", str(data), "--run", str(scratch), "--export",
                                    str(tmp_path / "scratch_export"), "--init-from", str(base)],
                         capture_output=True, text=True, env=env)
    assert res.returncode == 2 and "already holds a run" in res.stderr
    assert (tmp_path / "scratch_export" / "train.log").read_text() == log_before
    # ship_tiny shape-dit: the fine-tuned DiT and conditioner under the base's own VAE and config
    ship = load_tool("ship_tiny")
    out = ship.ship_dit_finetune(ema_out, base, tmp_path / "dit_ft")
    ft = from_pretrained(out)
    assert all(torch.equal(ft.dit.state_dict()[k].float(), v.float()) for k, v in ex["dit"].items())
    assert all(torch.equal(v, before.vae.state_dict()[k]) for k, v in ft.vae.state_dict().items())
    assert ft.rpg["guidance"] == 1.0 and ft.rpg["training"]["vae"]["steps"] == 7
    assert ft.rpg["training"]["dit"]["finetune"]["steps"] == 2
    with pytest.raises(SystemExit, match="architecture"):  # a run from scratch: another DiT
        ship.ship_dit_finetune(tmp_path / "scratch_export" / "best.pt", base, tmp_path / "refused")
    res = subprocess.run([sys.executable, str(TOOLS / "ship_tiny.py"), "shape-dit", str(vae), str(tmp_path / "r2")],
                         capture_output=True, text=True, env=env)  # a VAE export is not a DiT export
    assert res.returncode == 2 and "not a tools/train_dit_v2.py export" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "refused").exists()
    assert not (tmp_path / "r2").exists()


def test_a_patch_embedding_cut_finer_gives_the_old_tokens_of_every_patch_the_resize_keeps():
    """`repatched_embedding`: w' = pinv(Bᵀ) w, so <x, w> = <B x, w'> for every 14 px patch x in the span B keeps
    (x = Bᵀ y); at the same patch it is a copy. `repatched_positions`: the CLS entry kept, a constant grid stays
    constant, the same side is the identity."""
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(0)
    w = torch.randn(6, 3, 14, 14, generator=g, dtype=torch.float64)
    w8 = td.repatched_embedding(w, 8)
    assert w8.shape == (6, 3, 8, 8) and torch.equal(td.repatched_embedding(w, 14), w)
    eye = torch.eye(196, dtype=torch.float64).reshape(196, 1, 14, 14)
    b = F.interpolate(eye, size=(8, 8), mode="bilinear", align_corners=False, antialias=True).reshape(196, 64).T
    x = (b.T @ torch.randn(64, 3 * 5, generator=g, dtype=torch.float64)).T.reshape(5, 3, 14, 14)
    small = F.interpolate(x, size=(8, 8), mode="bilinear", align_corners=False, antialias=True)
    old = F.conv2d(x, w, stride=14).flatten()
    new = F.conv2d(small, w8, stride=8).flatten()
    assert torch.allclose(old, new, atol=1e-8 * float(old.abs().max()))
    assert not torch.allclose(F.conv2d(small, w[:, :, :8, :8], stride=8).flatten(), old, atol=1e-2)  # not a crop
    pos = torch.randn(1, 65, 4, generator=g)
    assert torch.equal(td.repatched_positions(pos, 8), pos)
    flat = torch.cat([pos[:, :1], torch.full((1, 64, 4), 0.3)], 1)
    out = td.repatched_positions(flat, 14)
    assert out.shape == (1, 197, 4) and torch.equal(out[:, :1], pos[:, :1])
    assert torch.allclose(out[:, 1:], torch.full((1, 196, 4), 0.3), atol=1e-6)


def test_a_shipped_pair_forked_to_a_finer_patch_keeps_its_dit_and_resizes_its_patch_embedding(tmp_path):
    """`--init-from FOLDER --patch-size 8`: the run records the 8 px conditioner and the DiT context of 4 x 197
    tokens, starts at FOLDER's weights but for the two resized embeddings, and ships a model whose conditioner
    reads 196 patches per view."""
    from rpg_cli.models.hunyuan.loader import from_pretrained

    base = tmp_path / "base"
    _tiny_shipped(base)
    vae = tmp_path / "vae_dec.pt"
    _vae_export_of(base, vae, decoder_shift=0.0)
    data = tmp_path / "data"
    _write_data(data, "train", range(0, 3))
    _write_data(data, "val", range(0, 2))
    run, export = tmp_path / "run", tmp_path / "export"
    res = subprocess.run([sys.executable, str(TOOLS / "train_dit_v2.py"), "--vae", str(vae), "--batch", "2",
                          "--val-every", "1", "--val-shapes", "2", "--threads", "1", "--data", str(data), "--run",
                          str(run), "--export", str(export), "--warmup", "1", "--latents", str(tmp_path / "lat"),
                          "--init-from", str(base), "--patch-size", "8", "--total-steps", "1", "--lr", "1e-12"],
                         capture_output=True, text=True, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr
    args = torch.load(run / "ckpt.pt", weights_only=False)["run"]["args"]
    assert args["dino_config"]["patch_size"] == 8 and args["dit_params"]["text_len"] == 4 * 197
    state = torch.load(run / "ckpt.pt", weights_only=False)["model"]
    before = from_pretrained(base)
    emb = "cond.main_image_encoder.model.embeddings."
    start = {**{f"dit.{k}": v for k, v in before.dit.state_dict().items()},
             **{f"cond.{k}": v for k, v in before.conditioner.state_dict().items()}}
    resized = {emb + "patch_embeddings.projection.weight", emb + "position_embeddings"}
    assert state[emb + "patch_embeddings.projection.weight"].shape[-2:] == (8, 8)
    assert state[emb + "position_embeddings"].shape[1] == 197
    assert max((state[k] - v).abs().max().item() for k, v in start.items() if k not in resized) < 1e-6
    m = from_pretrained(load_tool("ship_tiny").ship_shape_v2(vae, export / "best.pt", tmp_path / "shipped"))
    imgs, rays, _ = td.view_condition(td.WorldViews(data, "val").cat, 0, np.arange(2), 8)
    with torch.no_grad():
        assert m.conditioner(imgs[None], rays[None]).shape[1] == 2 * (1 + 196)
