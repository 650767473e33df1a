"""Fewer latent tokens (`RunParams.tokens`, the DiT has no positional embedding): quality and speed on
the four shipped examples at the tests' fast settings, with the shipped rpg-tiny.

    python tools/bench_tokens.py                           # T = 128 (rpg-tiny's num_latents), 96, 64, 32
    python tools/bench_tokens.py --tokens 128,64 --steps 10 --octree-resolution 64

Per object: segment + reconstruct run once (shared work directory); for every T the shape stages
(select → extract, `--init interp`, `--query-tokens` T/2) run in a fresh cache and the mesh is scored
against the object's mesh.ply (`evaluate_meshes`: CD-L1, F@0.1 after scaled ICP, 4 yaw starts).
Seconds are those of the stages that depend on T (encode, invert, denoise, extract). The machine may
be shared: compare medians, not single runs.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = ("chair_200001", "vase_200002", "car_200003", "lamp_200004")
SHAPE_STAGES = ("encode", "invert", "denoise", "extract")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tokens", default="128,96,64,32")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--octree-resolution", type=int, default=64)
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_tokens")
    args = ap.parse_args()

    from rpg_cli.cli.runner import resolve_images
    from rpg_cli.io.mesh import load_mesh
    from rpg_cli.metrics.evaluate import evaluate_meshes
    from rpg_cli.pipeline import RunParams, run_pipeline
    from rpg_cli.stages.common import StageContext

    tokens = [int(t) for t in args.tokens.split(",")]
    rows = []
    for obj in [o.strip() for o in args.objects.split(",") if o.strip()]:
        images = ROOT / "examples" / obj / "render_cond"
        files, ids = resolve_images([images], None)
        base = RunParams(images=tuple(str(f) for f in files), view_ids=tuple(ids), steps=args.steps,
                         octree_resolution=args.octree_resolution, color="none", dtype="fp32")
        shared = args.out / obj / "recon"
        ctx = StageContext(params=base)
        run_pipeline(base, shared, until="reconstruct", ctx=ctx)
        gt = load_mesh(images / "mesh.ply")
        for T in tokens:
            wd = args.out / obj / f"T{T}"
            shutil.rmtree(wd, ignore_errors=True)
            shutil.copytree(shared, wd)  # reuse segment + reconstruct; everything after is computed
            p = replace(base, tokens=T)
            t0 = time.perf_counter()
            res = run_pipeline(p, wd, ctx=ctx)
            wall = time.perf_counter() - t0
            secs = {r.stage: r.seconds for r in res.records}
            v = np.asarray(res.artifacts["extract"]["vertices"], np.float64)
            f = np.asarray(res.artifacts["extract"]["faces"], np.int64)
            ev = evaluate_meshes((v, f), gt, samples=100_000, threshold=0.1, align=True, seed=0, yaw_starts=4)
            row = {"object": obj, "tokens": T, "seconds": sum(secs[s] for s in SHAPE_STAGES), "wall": wall,
                   "denoise": secs["denoise"], "extract": secs["extract"], "cd": float(ev.chamfer_l1),
                   "f": float(ev.fscore)}
            rows.append(row)
            print(f"{obj:14s} T={T:4d}: shape stages {row['seconds']:6.2f} s (denoise {row['denoise']:.2f}, "
                  f"extract {row['extract']:.2f})  CD {row['cd']:.4f}  F {row['f']:.3f}", flush=True)
    print("\n   T   shape-stage s (median)   mean CD-L1   mean F@0.1")
    for T in tokens:
        mine = [r for r in rows if r["tokens"] == T]
        print(f"{T:4d}   {statistics.median(r['seconds'] for r in mine):10.2f}"
              f"               {statistics.mean(r['cd'] for r in mine):.4f}      {statistics.mean(r['f'] for r in mine):.3f}")


if __name__ == "__main__":
    main()
