"""How good is the reconstruct stage's point cloud S, as the pipeline feeds it to the VAE?

For every `<object>/render_cond/` of a dataset folder (images + transforms.json + mesh.ply): run the
pipeline up to `reconstruct` on `--views` (default dora4 = 9,18,19,20) for each `--points-from` source
and each `--mask-refine` mode, at the pipeline's default confidence drop, then compare S with the GT in
the same relative canonical frame (method.md §4: the transforms.json cameras mapped by
`dataset_cameras_to_canonical(ref_index=0)`), with NO alignment: this is the frame the VAE encodes in.

Per source (and mode), the mean over objects of:
    accuracy             S -> GT surface, mean distance (50,000 area-uniform GT samples)
    completeness         GT surface visible from the chosen views -> S, mean distance; the visible GT is
                         exactly what `--gt-points` feeds the pipeline (100,000 samples kept where the
                         first ray hit from a chosen camera lies within 1e-3)
    chamfer_l1, fscore   against the whole GT surface (F@0.1)
    rot_err_median_deg   median absolute rotation error of the predicted cameras (degrees)
    rel_rot_err_median_deg  median rotation error of the relative rotations R_i R_jᵀ over view pairs
                         (observable even where the absolute yaw is not: spheres, cylinders)
    conf_spearman        Spearman ρ between confidence and −error over all masked points before the
                         confidence drop (error = distance to the GT surface, no alignment)
    recon_s              seconds of the reconstruct stage
Keys are the source names (`depth`, `point_head`), with `+<mode>` appended for a mode given other than
none (without `--mask-refine`, each run uses the checkpoint's recommendation, `rpg.mask_refine`).

`hull` takes neither source (its points are placed inside the visual hull by the depth head's map, whatever
`--points-from` says), so its rows differ only in name.

Usage: python tools/bench_recon.py DATASET [--points-from depth,point_head] [--mask-refine none,carve,hull]
           [--recon-weights DIR] [--json [OUT]]     (--json alone: one JSON object on stdout)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from rpg_cli.geometry.cameras import dataset_cameras_to_canonical, load_transforms
from rpg_cli.io.mesh import load_mesh
from rpg_cli.metrics import evaluate_points, nearest_distances, sample_surface
from rpg_cli.pipeline import RunParams, run_pipeline
from rpg_cli.render.dataset import yup_to_world
from rpg_cli.views import parse_views


def rotation_errors_deg(w2c_pred: np.ndarray, w2c_gt: np.ndarray) -> list[float]:
    out = []
    for a, b in zip(w2c_pred, w2c_gt):
        r = a[:3, :3] @ b[:3, :3].T
        out.append(math.degrees(math.acos(float(np.clip((np.trace(r) - 1) / 2, -1, 1)))))
    return out


def relative_rotation_errors_deg(w2c_pred: np.ndarray, w2c_gt: np.ndarray) -> list[float]:
    """Per view pair i < j: the angle between the predicted and the GT relative rotation R_i R_jᵀ."""
    out = []
    n = len(w2c_pred)
    for i in range(n):
        for j in range(i + 1, n):
            rp = w2c_pred[i][:3, :3] @ w2c_pred[j][:3, :3].T
            rg = w2c_gt[i][:3, :3] @ w2c_gt[j][:3, :3].T
            r = rp @ rg.T
            out.append(math.degrees(math.acos(float(np.clip((np.trace(r) - 1) / 2, -1, 1)))))
    return out


def dataset_objects(dataset: Path) -> list[Path]:
    """The `<object>/render_cond/` folders (with a transforms.json) of a dataset folder, sorted; none is a
    one-line error (exit 2)."""
    objects = sorted(p.parent for p in dataset.glob("*/render_cond/transforms.json"))
    if not objects:
        print(f"error: {dataset}: no <object>/render_cond/transforms.json", file=sys.stderr)
        sys.exit(2)
    return objects


def row_key(src: str, mode: str | None) -> str:
    return src if mode in (None, "none") else f"{src}+{mode}"


def canonical_gt(rc: Path, files: list[Path], ids: list[int], n: int = 50_000) -> tuple[torch.Tensor, np.ndarray]:
    """The GT of one dataset object in the relative canonical frame of the chosen views (method.md §4: the
    transforms.json cameras mapped by `dataset_cameras_to_canonical(ref_index=0)`, the frame `--gt-points`
    and the VAE work in) -> (the views' cameras w2c `[V, 4, 4]` float64, `n` area-uniform surface samples)."""
    cams = load_transforms(rc / "transforms.json")
    by_name = {Path(f).name: i for i, f in enumerate(cams.files)}
    idx = [by_name[files[i].name] for i in ids]
    w2c_can, S = dataset_cameras_to_canonical(cams.w2c[idx].double(), ref_index=0)
    v, f = load_mesh(rc / "mesh.ply")
    gt_world = yup_to_world(torch.from_numpy(np.asarray(v, np.float32))).double()
    gt_rel = (gt_world @ S[:3, :3].T.double() + S[:3, 3].double()).float().numpy()
    return w2c_can, sample_surface(gt_rel, np.asarray(f), n=n, seed=0)[0]


def bench_object(rc: Path, views: str, sources: list[str], recon_weights: str | None,
                 modes: tuple[str | None, ...] = (None,)) -> dict[str, dict]:
    files = sorted(p for p in rc.iterdir() if p.suffix.lower() == ".png")
    ids = parse_views(views, len(files))
    w2c_can, gt_pts = canonical_gt(rc, files, ids)
    base = RunParams(images=tuple(str(files[i]) for i in ids), view_ids=tuple(ids),
                     **({"recon_weights": recon_weights} if recon_weights else {}))
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "w"
        visible = np.asarray(run_pipeline(replace(base, gt_points=str(rc / "mesh.ply")), work, until="reconstruct")
                             .artifacts["reconstruct"]["points"], np.float32)
        for mode in modes:
            for src in sources:
                p = replace(base, points_from=src, mask_refine=mode)
                res = run_pipeline(p, work, until="reconstruct")
                art = res.artifacts["reconstruct"]
                pts = np.asarray(art["points"], np.float32)
                m = evaluate_points(pts, gt_pts, tau=0.1)
                w2c = np.asarray(art["w2c"])
                # calibration over every masked point: no confidence drop, no carving
                resolved = res.params.mask_refine  # None: the checkpoint's recommendation
                cal = run_pipeline(replace(p, conf_drop_percentile=0.0,
                                           mask_refine="cameras" if resolved == "carve" else resolved), work,
                                   until="reconstruct").artifacts["reconstruct"]
                err = nearest_distances(np.asarray(cal["points"], np.float32), gt_pts)
                rho = float(spearmanr(np.asarray(cal["conf"], np.float64), -np.asarray(err, np.float64)).statistic)
                out[row_key(src, mode)] = {
                    "accuracy": float(nearest_distances(pts, gt_pts).mean()),
                    "completeness": float(nearest_distances(visible, pts).mean()),
                    "chamfer_l1": m["chamfer_l1"], "fscore": m["fscore"],
                    "rot_err_median_deg": float(np.median(rotation_errors_deg(w2c, w2c_can.numpy()))),
                    "rel_rot_err_median_deg": float(np.median(relative_rotation_errors_deg(w2c, w2c_can.numpy())))
                    if len(ids) > 1 else 0.0,
                    "conf_spearman": rho,
                    "recon_s": float(next(r.seconds for r in res.records if r.stage == "reconstruct")),
                }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--views", default="9,18,19,20")
    ap.add_argument("--points-from", default="depth,point_head")
    ap.add_argument("--mask-refine", default="",
                    help="comma list of none,cameras,carve (default: the checkpoint's recommendation, rpg.mask_refine)")
    ap.add_argument("--recon-weights", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", nargs="?", const="-", default=None, metavar="OUT",
                    help="write {summary, objects} to OUT; alone: print it as one JSON object on stdout")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    sources = a.points_from.split(",")
    modes = tuple(a.mask_refine.split(",")) if a.mask_refine else (None,)
    to_stdout = a.json == "-"
    log = sys.stderr if to_stdout else sys.stdout
    rows = {}
    for rc in sorted(a.dataset.glob("*/render_cond")):
        rows[rc.parent.name] = bench_object(rc, a.views, sources, a.recon_weights, modes)
        print(rc.parent.name, {s: {k: round(x, 3) for k, x in r.items()} for s, r in rows[rc.parent.name].items()},
              file=log, flush=True)
    if not rows:
        raise SystemExit(f"{a.dataset}: no */render_cond folders")
    keys = list(next(iter(rows.values())))
    summary: dict = {s: {k: round(float(np.nanmean([r[s][k] for r in rows.values()])), 4)
                         for k in next(iter(rows.values()))[s]} for s in keys}
    summary["objects"] = len(rows)
    doc = {"summary": summary, "objects": rows, "views": a.views, "recon_weights": a.recon_weights}
    if to_stdout:
        print(json.dumps(doc))
        return
    print(json.dumps(summary, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
