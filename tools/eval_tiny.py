"""Evaluation figures of the shipped rpg-tiny models on test-split corpus shapes (never trained on).

Data: runs/data/test/{geo,views}_*.npz from tools/make_tiny_data.py (test split, 4 renders per shape).
All models are loaded from src/rpg_cli/weights/rpg-tiny through the official `from_pretrained` paths.
Metrics: `rpg_cli.metrics.evaluate_points` (CD-L1 = mean of both directions, F-score at tau) between
points sampled on the extracted mesh and the GT surface samples; predictions and GT share the canonical
(or relative canonical) frame, so no ICP alignment is applied.

Sections (each can be skipped):
  vae        full-cloud reconstructions (pc_size points, T FPS queries from index 0): CD-L1, F@0.05;
             4-view partial clouds (GT-visible surface samples, T/2 explicit FPS queries): CD-L1 against
             the full GT and accuracy (pred -> GT mean distance).
  vggt       CA-VGGT-tiny on the 4 views: CD-L1 of the predicted visible points (depth x predicted
             cameras, GT masks) to the GT surface, median camera rotation error (deg).
  dit        DiT-tiny from random noise given the 4 views (GT cameras in the relative canonical frame):
             CD-L1, F@0.1.
  ablation   the four initialisations (random, inv, pad, interp) with GT-visible points and with
             CA-VGGT-tiny points: CD-L1, F@0.1.
  inversion  relative round-trip error ||sample(invert(z)) - z|| / ||z|| for orders 1, 2, 3.
Usage: python tools/eval_tiny.py --shapes 50 --sections vae,vggt,dit,ablation,inversion
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

import tiny_common as C
from rpg_cli.flow.mapping import map_confidence
from rpg_cli.flow.noise_init import draw_noise, modulate
from rpg_cli.flow.solvers import invert, sample, uniform_grid
from rpg_cli.geometry.cameras import camera_centers, canonical_yaw_k, rot_y_quarter, transform_cameras
from rpg_cli.geometry.fps import farthest_point_sample
from rpg_cli.geometry.knn import knn_mean_confidence
from rpg_cli.geometry.plucker import patch_ray_embedding
from rpg_cli.geometry.unproject import depth_to_world_points
from rpg_cli.mesh.marching import EmptySurfaceError, extract_mesh, remove_floaters
from rpg_cli.stages.extract import FLOATER_FRACTION
from rpg_cli.mesh.volume import decode_dense
from rpg_cli.metrics import evaluate_points, nearest_distances, sample_surface
from rpg_cli.models.hunyuan.loader import from_pretrained as load_shape
from rpg_cli.models.hunyuan.velocity import make_velocity
from rpg_cli.models.vggt.vggt import from_pretrained as load_vggt

import train_dit as D
import train_vggt as V

OUT = C.RUNS / "eval" / "figures.json"
"""Per-run files are figures_<tag>.json beside it; `--merge` combines them into figures.json."""


def load_split(kind: str, split: str = "test") -> dict[str, np.ndarray]:
    files = sorted(p for p in (C.DATA / split).glob(f"{kind}_*.npz") if ".tmp" not in p.name)
    parts = [dict(np.load(p)) for p in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def rows_with_normals(points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    return torch.cat([points, normals, torch.zeros(points.shape[0], 1)], 1).float()


def resample(rows: torch.Tensor, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    if rows.shape[0] >= n:
        return rows[torch.randperm(rows.shape[0], generator=g)[:n]]
    return rows[torch.randint(rows.shape[0], (n,), generator=g)]


@torch.no_grad()
def encode(vae, rows: torch.Tensor, q: int) -> tuple[torch.Tensor, torch.Tensor]:
    """rows [pc, 7] -> (unscaled latents [q, C], query xyz [q, 3]); FPS from index 0 (exact)."""
    idx = farthest_point_sample(rows[:, :3], q, start=0)
    z = vae.encode(rows[None], rows[idx][None])[0]
    return z, rows[idx, :3]


@torch.no_grad()
def mesh_points(vae, z: torch.Tensor, res: int, n: int = 20000) -> np.ndarray | None:
    """Unscaled latents [T, C] -> surface samples [n, 3] of the decoded mesh (None if no surface)."""
    tokens = vae.decode(z[None])
    vol = decode_dense(vae.sdf_fn(tokens), resolution=res, bounds=1.01, batch_size=65536)
    try:
        v, f = extract_mesh(vol.grid, bounds=1.01)
    except EmptySurfaceError:
        return None
    if f.shape[0] == 0:
        return None
    v, f = remove_floaters(v, f, keep=FLOATER_FRACTION)  # as the pipeline's extract stage
    pts, _ = sample_surface(v.numpy(), f.numpy(), n=n, seed=0)
    return pts


def metric(pred: np.ndarray | None, gt: np.ndarray, tau: float) -> dict[str, float]:
    if pred is None:
        return {"chamfer_l1": 1.0, "fscore": 0.0, "empty": 1.0}
    r = evaluate_points(pred, gt, tau=tau)
    return {"chamfer_l1": r["chamfer_l1"], "fscore": r["fscore"], "accuracy": float(nearest_distances(pred, gt).mean())}


def rel_frame(w2c: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Views' w2c [V, 4, 4] (canonical world) -> (R [3, 3] world rotation, w2c in the relative frame)."""
    w = torch.from_numpy(w2c).float()
    R = rot_y_quarter(-canonical_yaw_k(camera_centers(w[0])))
    S = torch.eye(4)
    S[:3, :3] = R
    return R, transform_cameras(w, S)


def gt_visible(surf: np.ndarray, w2c_rel: torch.Tensor, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GT-visible surface samples in the relative frame: (points [N, 3], normals [N, 3], conf [N] = views)."""
    pts = torch.from_numpy(surf[:, :3].astype(np.float32)) @ R.T
    nrm = torch.from_numpy(surf[:, 3:6].astype(np.float32)) @ R.T
    centers = camera_centers(w2c_rel).numpy()
    count = np.zeros(pts.shape[0])
    for c in centers:
        count += C.visible_mask(pts.numpy(), nrm.numpy(), c[None])
    keep = count > 0
    return pts[keep], nrm[keep], torch.from_numpy(count[keep]).float()


@torch.no_grad()
def vggt_points(model, views: dict, i: int) -> dict:
    s = V.canonical_sample(views["rgba"][i], views["depth"][i], views["K"][i], views["w2c"][i])
    out = model(s["images"][None])
    from rpg_cli.models.vggt.pose_enc import pose_encoding_to_extri_intri

    extr, intr = pose_encoding_to_extri_intri(out["pose_enc"][0], (V.IMAGE_SIZE, V.IMAGE_SIZE))
    depth = out["depth"][0, ..., 0]
    world = depth_to_world_points(depth, extr, intr)
    conf = out["depth_conf"][0]
    mask = s["valid"]
    pts, cf = world[mask], conf[mask]
    # drop the lowest-confidence 20 % as the pipeline's default percentile filter does
    thr = torch.quantile(cf, 0.2)
    keep = cf >= thr
    from rpg_cli.geometry.normals import point_map_normals

    nrm = point_map_normals(world, torch.cat([extr, torch.tensor([[[0, 0, 0, 1.0]]]).expand(extr.shape[0], 1, 4)], 1))[mask]
    w2c_gt = torch.from_numpy(views["w2c"][i]).float()
    _, w2c_rel = rel_frame(views["w2c"][i])
    rot_err = []
    for v in range(extr.shape[0]):
        Rd = extr[v, :3, :3] @ w2c_rel[v, :3, :3].T
        rot_err.append(math.degrees(math.acos(float(((Rd.trace() - 1) / 2).clamp(-1, 1)))))
    return dict(points=pts[keep], normals=nrm[keep], conf=cf[keep], rot_err=rot_err, w2c=extr, K=intr)


def context_for(shape, views: dict, i: int, w2c_rel: torch.Tensor) -> torch.Tensor:
    imgs, Ks = [], []
    for v in range(views["rgba"].shape[1]):
        img, Kc = D.cond_inputs(views["rgba"][i, v], views["K"][i, v])
        imgs.append(img)
        Ks.append(Kc)
    rays = patch_ray_embedding(torch.stack(Ks), w2c_rel, D.IMAGE_SIZE, D.IMAGE_SIZE, 14)
    with torch.no_grad():
        return shape.conditioner(torch.stack(imgs)[None], rays[None])


def generate(shape, ctx: torch.Tensor, x_noise: torch.Tensor, steps: int, guidance: float) -> torch.Tensor:
    vel = make_velocity(shape.dit, ctx, guidance)
    return sample(vel, x_noise[None], uniform_grid(steps), order=1)[0]


def invert_tokens(shape, ctx: torch.Tensor, z_scaled: torch.Tensor, steps: int, order: int = 2) -> torch.Tensor:
    vel = make_velocity(shape.dit, ctx, 1.0)
    return invert(vel, z_scaled[None], uniform_grid(steps), order=order)[0]


def summarize(rows: list[dict]) -> dict:
    keys = sorted({k for r in rows for k in r})
    return {k: round(float(np.mean([r[k] for r in rows if k in r])), 5) for k in keys} | {"n": len(rows)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shapes", type=int, default=50)
    ap.add_argument("--start", type=int, default=0, help="first test shape (to split a section over processes)")
    ap.add_argument("--ablation-shapes", type=int, default=50)
    ap.add_argument("--sections", default="vae,vggt,dit,ablation,inversion")
    ap.add_argument("--res", type=int, default=64, help="marching-cubes grid resolution")
    ap.add_argument("--steps", type=int, default=20, help="ODE steps for sampling / inversion")
    ap.add_argument("--guidance", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--suffix", default="", help="appended to every section name (e.g. _w1 for another guidance)")
    ap.add_argument("--tag", default="all", help="writes runs/eval/figures_<tag>.json (run sections in parallel)")
    ap.add_argument("--merge", action="store_true",
                    help="merge every runs/eval/figures_*.json into figures.json and the shipped training.json")
    args = ap.parse_args()
    if args.merge:
        merge()
        return
    global OUT
    OUT = OUT.parent / f"figures_{args.tag}.json"
    torch.set_num_threads(args.threads)
    secs = set(args.sections.split(","))
    geo, views = load_split("geo"), load_split("views")
    n = min(args.shapes, len(geo["seed"]))
    vi_of = {int(s): j for j, s in enumerate(views["seed"])}
    shape = load_shape(C.WEIGHTS)
    vae, scale, T = shape.vae, shape.scale_factor, shape.vae.config.num_latents
    pc = shape.vae.config.pc_size
    vggt = load_vggt(C.WEIGHTS / "ca-vggt") if (C.WEIGHTS / "ca-vggt").exists() else None
    res: dict = json.loads(OUT.read_text()) if OUT.exists() else {}
    res["setup"] = dict(shapes=n, split="test", views=4, mc_resolution=args.res, ode_steps=args.steps,
                        guidance=args.guidance, sample_order=1, inversion_order=2, frame="canonical / relative canonical, no ICP")
    t0 = time.time()
    acc: dict[str, list] = {}

    def add(name: str, value: dict) -> None:
        acc.setdefault(name + args.suffix, []).append(value)

    n = min(args.start + n, len(geo["seed"]))
    for i in range(args.start, n):
        seed = int(geo["seed"][i])
        surf = geo["surf"][i].astype(np.float32)
        gt = surf[:, :3]
        full_rows = resample(rows_with_normals(torch.from_numpy(surf[:, :3]), torch.from_numpy(surf[:, 3:6])), pc, seed)
        if "vae" in secs:
            z, _ = encode(vae, full_rows, T)
            add("vae_full", metric(mesh_points(vae, z, args.res), gt, 0.05))
        vj = vi_of.get(seed)
        if vj is None:
            continue
        R, w2c_rel = rel_frame(views["w2c"][vj])
        gt_rel = (torch.from_numpy(gt) @ R.T).numpy()
        vis_p, vis_n, vis_c = gt_visible(surf, w2c_rel, R)
        vis_rows = resample(rows_with_normals(vis_p, vis_n), pc, seed)
        if "vae" in secs:
            z, _ = encode(vae, vis_rows, T // 2)
            add("vae_partial4_half_tokens", metric(mesh_points(vae, z, args.res), gt_rel, 0.05))
        vg = None
        if vggt is not None and ("vggt" in secs or "ablation" in secs):
            vg = vggt_points(vggt, views, vj)
            if "vggt" in secs:
                r = evaluate_points(vg["points"].numpy(), gt_rel, tau=0.1)
                add("vggt", {"chamfer_l1": r["chamfer_l1"],
                             "accuracy": float(nearest_distances(vg["points"].numpy(), gt_rel).mean()),
                             "rot_err_median_deg": float(np.median(vg["rot_err"]))})
        need_ctx = {"dit", "ablation", "inversion"} & secs
        if not need_ctx:
            continue
        ctx = context_for(shape, views, vj, w2c_rel)
        R_noise = draw_noise(T, vae.config.embed_dim, seed)
        if "dit" in secs:
            x = generate(shape, ctx, R_noise, args.steps, args.guidance)
            add("dit_random_4v", metric(mesh_points(vae, x / scale, args.res), gt_rel, 0.1))
        if "ablation" in secs and i < args.start + args.ablation_shapes:
            sources = {"gt": (vis_rows, vis_p, vis_c)}
            if vg is not None:
                vrows = resample(rows_with_normals(vg["points"], vg["normals"]), pc, seed)
                sources["vggt"] = (vrows, vg["points"], vg["conf"])
            ctx_src = {"gt": ctx}
            if vg is not None:
                w_pred = torch.cat([vg["w2c"], torch.tensor([[[0, 0, 0, 1.0]]]).expand(vg["w2c"].shape[0], 1, 4)], 1)
                ctx_src["vggt"] = context_for(shape, views, vj, w_pred)  # predicted cameras, as the pipeline
            for src, (rows, pts, conf) in sources.items():
                ctx = ctx_src[src]
                z_t, _ = encode(vae, rows, T)
                z_h, q_h = encode(vae, rows, T // 2)
                inv_t = invert_tokens(shape, ctx, z_t * scale, args.steps)
                inv_h = invert_tokens(shape, ctx, z_h * scale, args.steps)
                c = knn_mean_confidence(q_h, pts, conf, k=15)
                alpha = map_confidence(c, "linear", c_min=0.5)
                inits = {"random": modulate(None, None, R_noise, "random"),
                         "inv": modulate(inv_t, None, R_noise, "inv"),
                         "pad": modulate(inv_h, None, R_noise, "pad"),
                         "interp": modulate(inv_h, alpha, R_noise, "interp")}
                for name, xn in inits.items():
                    x = generate(shape, ctx, xn, args.steps, args.guidance)
                    add(f"ablation_{src}_{name}", metric(mesh_points(vae, x / scale, args.res), gt_rel, 0.1))
        ctx = ctx_src["gt"] if "ablation" in secs and i < args.start + args.ablation_shapes else ctx
        if "inversion" in secs and i < 10:
            z, _ = encode(vae, full_rows, T)
            zs = z * scale
            for order in (1, 2, 3):
                vel = make_velocity(shape.dit, ctx, 1.0)
                xn = invert(vel, zs[None], uniform_grid(args.steps), order=order)
                back = sample(vel, xn, uniform_grid(args.steps), order=order)[0]
                add(f"inversion_order{order}", {"rel_err": float((back - zs).norm() / zs.norm())})
        if (i + 1) % 5 == 0:
            res.update({k: summarize(v) for k, v in acc.items()})
            res["wall_s"] = round(time.time() - t0, 1)
            C.write_json(OUT, res)
            print(f"{i + 1}/{n} shapes, {time.time() - t0:.0f}s", flush=True)
    res.update({k: summarize(v) for k, v in acc.items()})
    res["wall_s"] = round(time.time() - t0, 1)
    C.write_json(OUT, res)
    print(json.dumps(res, indent=1))


def merge() -> None:
    import ship_tiny

    merged: dict = {"runs": {}}
    for p in sorted(OUT.parent.glob("figures_*.json")):
        if "smoke" in p.name:
            continue
        d = json.loads(p.read_text())
        tag = p.stem.removeprefix("figures_")
        merged["runs"][tag] = {"setup": d.get("setup"), "wall_s": d.get("wall_s"),
                               "sections": [k for k in d if k not in ("setup", "wall_s")]}
        for k, v in d.items():
            if k in ("setup", "wall_s"):
                continue
            if k in merged and isinstance(v, dict) and "n" in v:  # the same section over other shapes
                a, na, nb = merged[k], merged[k]["n"], v["n"]
                merged[k] = {m: round((a[m] * na + v[m] * nb) / (na + nb), 5) for m in v if m != "n" and m in a}
                merged[k]["n"] = na + nb
            else:
                merged[k] = v
    C.write_json(OUT.parent / "figures.json", merged)
    shape_part = {k: v for k, v in merged.items() if not k.startswith("vggt")}
    ship_tiny._merge_training_json(ship_tiny.SHAPE_DIR / "hunyuan3d-dit-v2-1" / "training.json", "eval", shape_part)
    if "vggt" in merged:
        ship_tiny._merge_training_json(ship_tiny.VGGT_DIR / "training.json", "eval",
                                       {"vggt": merged["vggt"], "runs": merged["runs"]})
    print(json.dumps(merged, indent=1))


if __name__ == "__main__":
    main()
