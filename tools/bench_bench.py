"""Cost of `rpg bench`'s four ablation rows (random, inv, pad, interp) with the shared stage cache.

Small random-weight models (tests/conftest.py `build_random_models`), objects of ../shared/data/real,
tiny settings (2 views, 1 step, octree 32, 2000 samples). Prints per-row pipeline / eval seconds and
stage computations, the stages a cache-less run would compute, and the time of a rerun (nothing to do).

    python tools/bench_bench.py [--objects 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=2)
    args = ap.parse_args()

    from conftest import REAL, build_random_models

    from rpg_cli import bench as B
    from rpg_cli.pipeline import RunParams

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shape, recon = build_random_models(tmp / "models")
        ds = tmp / "ds"
        for name in sorted(p.name for p in REAL.iterdir() if (p / "render_cond").is_dir())[: args.objects]:
            (ds / name).mkdir(parents=True)
            (ds / name / "render_cond").symlink_to(REAL / name / "render_cond", target_is_directory=True)
        spec = B.BenchSpec(
            dataset=ds, out=tmp / "out", configs=tuple(B.configurations("random,inv,pad,interp")),
            base=RunParams(steps=1, octree_resolution=32, weights=str(shape), recon_weights=str(recon)),
            views="9,18", samples=2000,
        )
        t0 = time.perf_counter()
        res = B.run_bench(spec)
        first = time.perf_counter() - t0
        print(f"{'row':<32} {'pipeline s':>10} {'eval s':>7} {'computed':>8} {'cached':>6}  computed stages")
        for r in res.rows:
            comp = [s for s, v in r["stages"].items() if not v["cached"]]
            print(f"{r['key']:<32} {r['seconds_pipeline']:>10.2f} {r['seconds_eval']:>7.2f} "
                  f"{r['computed_stages']:>8} {r['cache_hits']:>6}  {','.join(comp)}")
        n_comp = sum(r["computed_stages"] for r in res.rows)
        n_all = sum(len(r["stages"]) for r in res.rows)
        per_obj = {s: sum(not r["stages"][s]["cached"] for r in res.rows if s in r["stages"]) / len(res.objects)
                   for s in ("reconstruct", "invert")}
        print(f"objects {len(res.objects)}, rows {len(res.rows)}, first run {first:.1f} s")
        print(f"stage computations {n_comp} of {n_all} (without the shared cache: {n_all}); per object: "
              f"reconstruct {per_obj['reconstruct']:g}, invert {per_obj['invert']:g}")
        t0 = time.perf_counter()
        again = B.run_bench(spec)
        print(f"rerun: {again.computed} rows computed, {again.skipped} skipped, {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
