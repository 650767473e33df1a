"""The silhouette fit's settings, scored on finished bench rows without rerunning their pipelines.

For each row of `rpg bench` run(s) (their work folders hold every stage's artifact), the chosen sample's latents are
fitted to the silhouettes with the given `FitSettings` (`stages.extract.fit_to_silhouettes`, as the stage does) and
meshed as the stage meshes (`latents_to_mesh`, turned and clipped to the hull), then evaluated as the bench evaluates
(`evaluate_meshes`, scaled ICP) against the same object unfitted: one JSON line per object, a mean at the end.

    python tools/bench_silhouette_fit.py runs/bench/t100_c6_0,runs/bench/t100_c6_1 \\
        --objects pipe_200132,knot_200181 --settings '{"steps": 30, "margin": 0.0}' [--shard 0/2] [--no-before]
    python tools/bench_silhouette_fit.py --report runs/fit_a.jsonl,runs/fit_b.jsonl

`--resolution` (default 128) and `--samples` (30,000) are coarser than the bench's 256 and 100,000: the comparison
is paired, the figures of record are `rpg bench --fit-steps N`'s."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_candidates import _artifact, _gt_mesh, _rows, read_records  # noqa: E402


def fit_object(ctx, bench_dir: Path, row: dict, gt_mesh: Path, settings: dict, resolution: int, samples: int,
               before: bool = True) -> dict:
    import torch

    from rpg_cli.cache import read_artifact
    from rpg_cli.geometry.silhouette_fit import FitSettings
    from rpg_cli.io.mesh import load_mesh
    from rpg_cli.metrics.evaluate import evaluate_meshes
    from rpg_cli.stages.extract import SILHOUETTE_FIT_VERSION, fit_to_silhouettes, latents_to_mesh

    work = bench_dir / "work" / row["object"]
    st = row["stages"]
    ext = read_artifact(_artifact(work, 7, "extract", st["extract"]["key"]))
    z_all = torch.from_numpy(np.asarray(read_artifact(_artifact(work, 6, "denoise", st["denoise"]["key"]))["z_data"],
                                        np.float32))
    seg = read_artifact(_artifact(work, 0, "segment", st["segment"]["key"]))
    rec = read_artifact(_artifact(work, 1, "reconstruct", st["reconstruct"]["key"]))
    params = dict(ext.header["params"])
    if not params.get("hull_clip"):
        raise SystemExit(f"{row['object']}: its solid is not clipped to a hull: the fit does not apply")
    params["octree_resolution"] = int(resolution)
    params["silhouette_fit"] = {**asdict(FitSettings(**settings)), "version": SILHOUETTE_FIT_VERSION}
    views = (np.asarray(seg["recon_masks"]), np.asarray(rec["w2c"]), np.asarray(rec["intrinsics"]))
    meta = ext.header["meta"]
    chosen = int(meta.get("candidate", 0))
    z0 = z_all[chosen] if z_all.ndim == 3 else z_all
    gv, gf = load_mesh(gt_mesh)

    def score(z) -> list[float]:
        v, f, _, clip = latents_to_mesh(ctx, z, params, hull=views)
        r = evaluate_meshes((v.numpy().astype(np.float64), f.numpy()), (gv, gf), samples=samples, threshold=0.1,
                            align=True, seed=0, yaw_starts=4)
        return [round(float(r.fscore), 4), round(float(r.chamfer_l1), 5), clip.get("hull_iou")]

    t0 = time.perf_counter()
    seed = int(row["params"].get("seed", 0)) + chosen
    z, report, _ = fit_to_silhouettes(ctx, z0, params, views, seg["silhouette_masks"], seed)
    fit_s = time.perf_counter() - t0
    return {"object": row["object"], "settings": settings, "before": score(z0) if before else None,
            "after": score(z), "fit_s": round(fit_s, 2), "report": report}


def report(records: list[dict]) -> dict:
    """Mean F / CD before and after, and how many objects gained or lost more than 0.02 in F."""
    both = [r for r in records if r.get("before")]
    out = {"objects": len(records), "after_fscore": float(np.mean([r["after"][0] for r in records])),
           "after_chamfer_l1": float(np.mean([r["after"][1] for r in records])),
           "fit_s": float(np.mean([r["fit_s"] for r in records]))}
    if both:
        d = np.array([r["after"][0] - r["before"][0] for r in both])
        out.update({"before_fscore": float(np.mean([r["before"][0] for r in both])),
                    "before_chamfer_l1": float(np.mean([r["before"][1] for r in both])),
                    "paired_dF": float(d.mean()), "better": int((d > 0.02).sum()), "worse": int((d < -0.02).sum())})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bench", nargs="?", help="bench output folder(s), comma-separated")
    ap.add_argument("--objects", help="object names, comma-separated (default: every row)")
    ap.add_argument("--settings", default="{}", help="FitSettings fields as JSON (default: the shipped ones)")
    ap.add_argument("-o", "--out", type=Path, help="JSONL file the records are appended to")
    ap.add_argument("--data", default="runs/recon_test,examples,../shared/data/real")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--samples", type=int, default=30000)
    ap.add_argument("--shard", default="0/1")
    ap.add_argument("--no-before", action="store_true", help="skip scoring the unfitted sample")
    ap.add_argument("--report", help="JSONL file(s), comma-separated: print the summary and exit")
    a = ap.parse_args(argv)
    if a.report:
        print(json.dumps(report(read_records(a.report)), indent=1))
        return 0
    if not a.bench:
        ap.error("bench folder(s) required unless --report")
    from rpg_cli.stages.common import StageContext

    rows = sorted(_rows([Path(p) for p in a.bench.split(",")], min_candidates=1), key=lambda dr: dr[1]["object"])
    if a.objects:
        want = set(a.objects.split(","))
        rows = [dr for dr in rows if dr[1]["object"] in want]
    i, n = (int(x) for x in a.shard.split("/"))
    rows = rows[i::n]
    ctx = StageContext(params=SimpleNamespace(weights=None, recon_weights=None, dtype="auto", recon_kind=None))
    roots = [Path(p) for p in a.data.split(",")]
    settings = json.loads(a.settings)
    for d, r in rows:
        rec = fit_object(ctx, d, r, _gt_mesh(r, roots), settings, a.resolution, a.samples, before=not a.no_before)
        line = json.dumps(rec)
        print(line, flush=True)
        if a.out:
            with a.out.open("a") as fh:
                fh.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
