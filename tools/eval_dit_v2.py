"""Sample quality of DiT v2 exports on val shapes of the shape world: what the flow MSE does not say.

For each of the first `--shapes` val shapes that have latents: four of its renders (views 0, 2, 4, 6) with
their GT cameras, prepared exactly as tools/train_dit_v2.py trains (DINO input cache, Plücker rays in the
relative canonical frame of the first view), the DiT samples from seeded noise (`--steps` intervals,
RF-Solver order `--order`, guidance `--guidance`: 1 = conditional only, as rpg-tiny ships), the VAE decodes the sample
hierarchically at `--resolution` (sign-change test), and the mesh is scored against the shape's surface
samples (turned into the same frame): CD-L1 and F@0.1 on 20k points each. Beside it, the VAE ceiling: the
same decoding of the shape's encoded latent (the DiT's training target). Each export is scored on the
same shapes, views and noise, so runs and steps compare like for like.
Also per export, on the same shapes: the trainer's validation flow MSE with the condition and with the
context zeroed (CFG's unconditional branch). Their difference is what the images and rays buy the DiT; a
DiT that ignores its condition samples the world's prior whatever it is shown.
`--from-path T0,...`: also, per t0, the sample that starts at x_t0 = t0·x1 + (1 − t0)·x0 (x1 the shape's encoded
latent, x0 the same seeded noise) and integrates the grid's intervals above t0: 0 scores like the plain sample,
near 1 like the ceiling, and the t0 where the score falls is where sampling loses the shape.
`--pad`: also the pipeline's `pad` initialisation (method.md §3) from the GT visible surface, like `rpg bench
--gt-points --init pad`: the shape's surface samples seen by the four views (z-buffer test against the rendered
depth), resampled to pc_size (seed 0), T/2 FPS queries from index 0, the posterior mean × scale_factor,
inverted alone over the same grid (guidance 1), padded with T/2 seeded random tokens, sampled, decoded. Beside
it, the same T/2 tokens regenerated alone from their inversion (no padding; what the inversion round trip
keeps) and the T/2 latent decoded directly (the VAE ceiling of the visible half). The pad score is what the
DiT's completion costs: the visible half is known exactly.

Usage: python tools/eval_dit_v2.py runs/dit_v2-s/best.pt [other.pt ...] --vae checkpoints/vae_v2-s/best.pt
                                   [--shapes 12] [--steps 25] [--json runs/bench/dit_v2_samples.json]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tiny_common as C  # noqa: E402
import train_dit_v2 as D  # noqa: E402
from rpg_cli.flow.noise_init import draw_noise, modulate  # noqa: E402
from rpg_cli.flow.solvers import invert, sample, uniform_grid  # noqa: E402
from rpg_cli.geometry.fps import farthest_point_sample  # noqa: E402
from rpg_cli.geometry.cameras import rot_y_quarter  # noqa: E402
from rpg_cli.mesh.marching import extract_mesh  # noqa: E402
from rpg_cli.mesh.volume import decode_hierarchical  # noqa: E402
from rpg_cli.metrics.distance import evaluate_points  # noqa: E402
from rpg_cli.metrics.sampling import sample_surface, subsample  # noqa: E402
from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner  # noqa: E402
from rpg_cli.models.hunyuan.dit import ShapeDiT  # noqa: E402
from rpg_cli.models.hunyuan.velocity import make_velocity  # noqa: E402
from rpg_cli.models.hunyuan.vae import ShapeVAE  # noqa: E402
from rpg_cli.stages.select import FPS_START, RESAMPLE_SEED, resample_surface  # noqa: E402

VIEWS = (0, 2, 4, 6)
POINTS = 20_000


def raw_views(split_dir: Path) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """item -> (depth [V, H, W], K [V, 3, 3], w2c [V, 4, 4]) of the split's views shards (canonical world)."""
    out = {}
    for f in sorted(split_dir.glob("views_*.npz")):
        with np.load(f) as d:
            for i, item in enumerate(d["item"]):
                out[int(item)] = (d["depth"][i], d["K"][i], d["w2c"][i])
    return out


def condition(views: dict, row: int, patch_size: int = D.DINO_V2["patch_size"]) -> tuple[torch.Tensor, torch.Tensor, int]:
    """One val row -> images [1, V, 3, S, S], rays [1, V, P, 6] (per `patch_size` patch), quarter turn j of its
    relative canonical frame."""
    vs = np.asarray([v for v in VIEWS if v < views["imgs"].shape[1]])
    imgs, rays, j = D.view_condition(views, row, vs, patch_size)
    return imgs[None], rays[None], j


def seen_mask(xyz: np.ndarray, depth: np.ndarray, K: np.ndarray, w2c: np.ndarray, tol: float = 0.03) -> np.ndarray:
    """Points `[N, 3]` (world) seen by any of the views (depth `[V, H, W]` with 0 = background, K `[V, 3, 3]` of
    those pixels, OpenCV camera-from-world `[V, 4, 4]`): the rendered depth at the point's pixel lies within
    `tol` of the point's own depth -> `[N]` bool."""
    seen = np.zeros(len(xyz), bool)
    H, W = depth.shape[1:]
    for d, k, m in zip(depth.astype(np.float32), K, w2c):
        cam = xyz @ m[:3, :3].T + m[:3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = (cam[:, 0] * k[0, 0]) / z + k[0, 2], (cam[:, 1] * k[1, 1]) / z + k[1, 2]
        ok = (z > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        px, py = np.clip(u[ok].astype(np.int64), 0, W - 1), np.clip(v[ok].astype(np.int64), 0, H - 1)
        hit = d[py, px]
        s = np.zeros(len(xyz), bool)
        s[ok] = (hit > 0) & (np.abs(hit - z[ok]) < tol)
        seen |= s
    return seen


def half_latent(vae: ShapeVAE, surf: np.ndarray, scale: float) -> torch.Tensor:
    """Visible surface `[N, 6]` (xyz + normal, DiT frame) -> the T/2 query-token latent × scale `[T/2, C]`,
    as the select and encode stages make it."""
    pc_size, feats, T = vae.config.pc_size, vae.config.point_feats, vae.config.num_latents
    rows = resample_surface(surf[:, :3].astype(np.float32), surf[:, 3:6].astype(np.float32), pc_size, RESAMPLE_SEED)
    if feats - 3 > 0:
        rows = np.concatenate([rows, np.zeros((len(rows), feats - 3), np.float32)], 1)
    S = torch.from_numpy(rows)
    idx = farthest_point_sample(S[:, :3], T // 2, start=FPS_START)
    with torch.no_grad():
        z = vae.encode(S[None], queries=S[idx][None], sample_posterior=False)[0]
    return z.float() * scale


def score(vae: ShapeVAE, z_scaled: torch.Tensor, scale: float, gt: np.ndarray, resolution: int) -> dict:
    """DiT-space latent [T, C] -> decoded mesh scored against `gt` points [N, 3]."""
    with torch.no_grad():
        tokens = vae.decode((z_scaled / scale)[None])
    vol = decode_hierarchical(vae.sdf_fn(tokens), resolution, band=None)
    try:
        v, f = extract_mesh(vol.grid, bounds=1.01)
        pts, _ = sample_surface(v.numpy(), f.numpy(), POINTS, seed=0)
    except Exception as e:  # an empty field is a (bad) result
        return {"cd": float("nan"), "f": 0.0, "error": str(e).splitlines()[0]}
    m = evaluate_points(pts, gt)
    return {"cd": m["chamfer_l1"], "f": m["fscore"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("exports", nargs="+", type=Path, help="tools/train_dit_v2.py exports (best.pt)")
    ap.add_argument("--vae", type=Path, required=True, help="the VAE export the DiT was trained on")
    ap.add_argument("--data", type=Path, default=C.RUNS / "world")
    ap.add_argument("--latents", type=Path, default=C.RUNS / "dit_v2_latents")
    ap.add_argument("--shapes", type=int, default=12)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--order", type=int, default=2)
    ap.add_argument("--guidance", type=float, default=1.0,
                    help="classifier-free guidance of the plain samples (1: conditional only, as rpg-tiny ships)")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-samples", action="store_true", help="only the conditional / unconditional flow MSE")
    ap.add_argument("--unconditional", action="store_true",
                    help="also sample each shape from the same noise with the context zeroed: a DiT that uses its "
                         "condition scores better with it")
    ap.add_argument("--pad", action="store_true",
                    help="also the pad initialisation from the GT visible surface (module doc)")
    ap.add_argument("--from-path", default="",
                    help="comma list of t0 in (0, 1): also sample from x_t0 = t0 x1 + (1 - t0) x0 on the path to the "
                         "shape's own latent (module doc)")
    ap.add_argument("--seen-tol", type=float, default=0.03,
                    help="--pad: a surface sample is seen when the rendered depth at its pixel is within this")
    a = ap.parse_args()
    try:
        starts = [float(x) for x in a.from_path.split(",") if x.strip()]
    except ValueError:
        starts = [-1.0]
    if any(not 0 < t0 < 1 for t0 in starts):
        ap.error(f"--from-path: a comma list of t0 in (0, 1), got {a.from_path!r}")
    torch.set_num_threads(a.threads)
    vx = torch.load(a.vae, weights_only=False)
    vae = ShapeVAE(**vx["params"]).eval()
    vae.load_state_dict(vx["state_dict"])
    scale = float(vx["params"]["scale_factor"])
    views, geo = D.WorldViews(a.data, "val"), D.GeoSurface(a.data, "val")
    items = [int(i) for i in views.cat["item"][: a.shapes]]
    lat = D.latent_table(vae, a.vae, scale, geo, a.latents / "val", False, Path("/dev/null"), set(items))
    surf = {int(i): s for i, s in zip(geo.cat["item"], geo.cat["surf"])}
    rows = [r for r in range(len(views.cat["item"])) if int(views.cat["item"][r]) in lat][: a.shapes]
    raw = raw_views(a.data / "val") if a.pad else {}
    cases, seen, row_of = [], {}, {}
    for r in rows:
        item = int(views.cat["item"][r])
        row_of[item] = r
        imgs, rays, j = condition(views.cat, r)
        R = rot_y_quarter(j).numpy()
        gt = subsample(surf[item][:, :3].astype(np.float64) @ R.T, POINTS, seed=0)
        cases.append((item, imgs, rays, j, gt))
        if a.pad:
            s = surf[item].astype(np.float32)
            depth, K, w2c = raw[item]
            vs = [v for v in VIEWS if v < depth.shape[0]]
            m = seen_mask(s[:, :3], depth[vs], K[vs], w2c[vs], a.seen_tol)
            if m.sum() >= 16:  # else the shape has no pad row (counted in the report)
                seen[item] = np.concatenate([s[m, :3] @ R.T, s[m, 3:6] @ R.T], 1)
    report: dict = {"vae": str(a.vae), "shapes": len(cases), "steps": a.steps, "order": a.order,
                    "resolution": a.resolution, "views": list(VIEWS), "ceiling": [], "exports": {}}
    t0 = time.perf_counter()
    half = {item: half_latent(vae, seen[item], scale) for item in seen}
    report["ceiling_half"], report["pad_skipped"] = [], [it for it, *_ in cases if a.pad and it not in seen]
    for item, _, _, j, gt in [] if a.no_samples else cases:
        report["ceiling"].append({"item": item, **score(vae, lat[item][j].float(), scale, gt, a.resolution)})
        if item in half:
            report["ceiling_half"].append({"item": item, "seen_points": len(seen[item]),
                                           **score(vae, half[item], scale, gt, a.resolution)})
    for path in a.exports:
        dx = torch.load(path, weights_only=False)
        if dx["meta"].get("vae_tag") not in (None, D.vae_tag(a.vae)):
            raise SystemExit(f"{path}: trained on VAE {dx['meta']['vae_tag']}, not {a.vae}")
        dit = ShapeDiT(**dx["dit_params"]).eval()
        dit.load_state_dict(dx["dit"])
        cond = MultiViewConditioner(dx["dino_config"], multiview=True).eval()
        cond.load_state_dict(dx["conditioner"])
        mse_c, mse_u = D.validate(dit, cond, views.cat, lat, len(rows), False, uncond=True)
        rows_out, rows_uncond, rows_pad, rows_half = [], [], [], []
        rows_path: dict[str, list[dict]] = {str(t0): [] for t0 in starts}
        for n, (item, imgs, rays, j, gt) in enumerate([] if a.no_samples else cases):
            if cond.patch_size != D.DINO_V2["patch_size"]:  # this export's conditioner: its own patches' rays
                rays = condition(views.cat, row_of[item], cond.patch_size)[1]
            ctx = cond(imgs, rays).detach()
            noise = torch.randn(lat[item][j].shape, generator=torch.Generator().manual_seed(1000 + n))
            if item in half:  # the pipeline's pad: invert the visible half alone, pad with random tokens, sample
                with torch.no_grad():
                    v = make_velocity(dit, ctx, guidance=1.0)
                    grid = uniform_grid(a.steps)
                    z_inv = invert(v, half[item][None], grid, order=a.order)[0]
                    R_noise = draw_noise(*lat[item][j].shape, seed=1000 + n)
                    z_pad = sample(v, modulate(z_inv, None, R_noise, "pad")[None], grid, order=a.order)[0]
                    z_half = sample(v, z_inv[None], grid, order=a.order)[0]
                rows_pad.append({"item": item, **score(vae, z_pad, scale, gt, a.resolution)})
                rows_half.append({"item": item, **score(vae, z_half, scale, gt, a.resolution),
                                  "roundtrip_rmse": float((z_half - half[item]).square().mean().sqrt())})
            for t0 in starts:  # part of the way along the path to this shape: what the DiT keeps of it
                with torch.no_grad():
                    v = make_velocity(dit, ctx, guidance=1.0)
                    grid = uniform_grid(a.steps)
                    ts = torch.cat([torch.tensor([t0]), grid[grid > t0]])
                    x1 = lat[item][j].float()
                    z = sample(v, (t0 * x1 + (1 - t0) * noise)[None], ts, order=a.order)[0]
                rows_path[str(t0)].append({"item": item, **score(vae, z, scale, gt, a.resolution)})
            for out, c in [(rows_out, ctx)] + ([(rows_uncond, torch.zeros_like(ctx))] if a.unconditional else []):
                with torch.no_grad():
                    v = make_velocity(dit, c, guidance=a.guidance if c is ctx else 1.0)
                    z = sample(v, noise[None], uniform_grid(a.steps), order=a.order)[0]
                out.append({"item": item, **score(vae, z, scale, gt, a.resolution)})
        report["exports"][str(path)] = {"step": dx["meta"].get("step"), "val": dx["meta"].get("val"),
                                        "weights": dx["meta"].get("weights", "raw"), "rows": rows_out,
                                        "flow_mse": {"conditional": mse_c, "unconditional": mse_u},
                                        **({"rows_unconditional": rows_uncond} if a.unconditional else {}),
                                        **({"rows_from_path": rows_path} if starts else {}),
                                        **({"rows_pad": rows_pad, "rows_half_roundtrip": rows_half} if a.pad else {})}
    report["seconds"] = round(time.perf_counter() - t0, 1)

    def summary(rs: list[dict]) -> str:
        if not rs:
            return "(no samples)"
        cd = np.array([x["cd"] for x in rs])
        return f"CD-L1 mean {np.nanmean(cd):.4f} median {np.nanmedian(cd):.4f}  F@0.1 {np.mean([x['f'] for x in rs]):.3f}"

    print(f"{len(cases)} val shapes, views {list(VIEWS)}, {a.steps} steps order {a.order}, octree {a.resolution}")
    print(f"  VAE ceiling (encoded GT latent): {summary(report['ceiling'])}")
    if report["ceiling_half"]:
        print(f"  VAE ceiling of the visible half (T/2 tokens): {summary(report['ceiling_half'])}")
    for path, e in report["exports"].items():
        fm = e["flow_mse"]
        print(f"  {path} (step {e['step']}, {e['weights']}, val {e['val']:.4f}): {summary(e['rows'])}; flow MSE "
              f"conditional {fm['conditional']:.4f}, unconditional {fm['unconditional']:.4f} "
              f"(gain {fm['unconditional'] - fm['conditional']:.4f})")
        if e.get("rows_unconditional"):
            print(f"    the same noise, context zeroed: {summary(e['rows_unconditional'])}")
        for t0, rs in e.get("rows_from_path", {}).items():
            print(f"    from x_t0 on the path to the shape's latent, t0 = {t0}: {summary(rs)}")
        if e.get("rows_pad"):
            rt = np.mean([x["roundtrip_rmse"] for x in e["rows_half_roundtrip"]])
            print(f"    pad (visible half inverted + T/2 random): {summary(e['rows_pad'])}")
            print(f"    visible half alone, inverted and regenerated: {summary(e['rows_half_roundtrip'])} "
                  f"(round-trip latent RMSE {rt:.4f})")
    if not a.no_samples:
        print("  CD-L1 per shape (item: ceiling / " + " / ".join(Path(p).name for p in report["exports"]) + "):")
    for n, (item, *_rest) in enumerate([] if a.no_samples else cases):
        cells = [f"{report['ceiling'][n]['cd']:.3f}"] + [f"{e['rows'][n]['cd']:.3f}" if e["rows"] else "-"
                                                       for e in report["exports"].values()]
        print(f"    {item:6d}: " + " / ".join(cells))
    print(f"{report['seconds']:.0f} s")
    if a.json:
        C.write_json(a.json, report)


if __name__ == "__main__":
    main()
