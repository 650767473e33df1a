"""How good is the reconstruct stage's point cloud S, as the pipeline feeds it to the VAE?

For every `<object>/render_cond/` of a dataset folder (images + transforms.json + mesh.ply): run the
pipeline up to `reconstruct` on `--views` (default dora4 = 9,18,19,20) for each `--points-from` source,
then compare S with the GT surface in the same relative canonical frame (method.md §4: the
transforms.json cameras mapped by `dataset_cameras_to_canonical(ref_index=0)`), with NO alignment:
this is the frame the VAE encodes in. Reports per source the mean over objects of accuracy
(S -> GT mean distance), CD-L1, F@0.1 against the whole GT surface, and the median camera rotation
error of the predicted cameras (degrees).

Usage: python tools/bench_recon.py DATASET [--points-from depth,point_head] [--recon-weights DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np
import torch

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


def bench_object(rc: Path, views: str, sources: list[str], recon_weights: str | None) -> dict[str, dict]:
    files = sorted(p for p in rc.iterdir() if p.suffix.lower() == ".png")
    ids = parse_views(views, len(files))
    cams = load_transforms(rc / "transforms.json")
    by_name = {Path(f).name: i for i, f in enumerate(cams.files)}
    idx = [by_name[files[i].name] for i in ids]
    w2c_can, S = dataset_cameras_to_canonical(cams.w2c[idx].double(), ref_index=0)
    v, f = load_mesh(rc / "mesh.ply")
    gt_world = yup_to_world(torch.from_numpy(np.asarray(v, np.float32))).double()
    gt_rel = (gt_world @ S[:3, :3].T.double() + S[:3, 3].double()).float().numpy()
    gt_pts, _ = sample_surface(gt_rel, np.asarray(f), n=50_000, seed=0)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for src in sources:
            p = RunParams(images=tuple(str(files[i]) for i in ids), view_ids=tuple(ids), points_from=src,
                          **({"recon_weights": recon_weights} if recon_weights else {}))
            art = run_pipeline(p, Path(tmp) / "w", until="reconstruct").artifacts["reconstruct"]
            pts = np.asarray(art["points"], np.float32)
            m = evaluate_points(pts, gt_pts, tau=0.1)
            out[src] = {"accuracy": float(nearest_distances(pts, gt_pts).mean()), "chamfer_l1": m["chamfer_l1"],
                        "fscore": m["fscore"],
                        "rot_err_median_deg": float(np.median(rotation_errors_deg(np.asarray(art["w2c"]), w2c_can.numpy())))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--views", default="9,18,19,20")
    ap.add_argument("--points-from", default="depth,point_head")
    ap.add_argument("--recon-weights", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    sources = a.points_from.split(",")
    rows = {}
    for rc in sorted(a.dataset.glob("*/render_cond")):
        rows[rc.parent.name] = bench_object(rc, a.views, sources, a.recon_weights)
        print(rc.parent.name, {s: {k: round(x, 3) for k, x in r.items()} for s, r in rows[rc.parent.name].items()}, flush=True)
    summary = {s: {k: round(float(np.mean([r[s][k] for r in rows.values()])), 4) for k in next(iter(rows.values()))[s]}
               for s in sources}
    summary["objects"] = len(rows)
    print(json.dumps(summary, indent=1))
    if a.json:
        a.json.write_text(json.dumps({"summary": summary, "objects": rows}, indent=1))


if __name__ == "__main__":
    main()
