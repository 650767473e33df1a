"""fp32 against bf16 (or fp16) on the shipped rpg-tiny: the README's main command, timed, each mesh scored.

    python tools/bench_dtype.py                          # chair_200001, fp32,bf16, 3 rounds
    python tools/bench_dtype.py --dtypes fp32/fp32,bf16/fp32,fp32/bf16,bf16/bf16   # per checkpoint
    python tools/bench_dtype.py --objects chair_200001,vase_200002 --rounds 1

Each round runs, for every dtype in turn (fp32, bf16, fp32, bf16, … so a drift of the machine's load
hits both alike), `rpg reconstruct examples/<object>/render_cond -o OUT/<object>.<dtype>.<round>.glb
--dtype <dtype> --json` in a fresh work directory (every stage computed; wall time of the process),
then `rpg eval <mesh> examples/<object>/render_cond/mesh.ply --json`. A dtype `R/S` sets the two
checkpoints apart: copies of the shipped rpg-tiny folders under OUT/weights/ record `rpg.cpu_dtype` R
(CA-VGGT) and S (shape stack) and the run uses them with `--dtype auto`. bf16 needs a CPU with native
bf16 (the run is refused otherwise). Threads: `OMP_NUM_THREADS` as set (the issue notes use 1).

Prints one line per run and, per (object, dtype), the median wall time with its range and the mean
CD-L1 / F@0.1; `--json` writes everything to OUT/bench_dtype.json. The network stages' times are
summed separately (segment/select/modulate do not depend on the dtype).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NETWORK_STAGES = ("reconstruct", "encode", "invert", "denoise", "extract")


def _rpg(*args: str) -> dict:
    cmd = [sys.executable, "-m", "rpg_cli", *args, "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}): {res.stderr.strip()[-500:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def per_checkpoint_weights(spec: str, out: Path) -> list[str]:
    """`R/S` -> the flags of rpg-tiny copies recording rpg.cpu_dtype R (CA-VGGT) and S (shape stack)."""
    from rpg_cli.stages.common import DEFAULT_RECON_WEIGHTS, DEFAULT_SHAPE_WEIGHTS

    recon_dt, shape_dt = spec.split("/")
    root = out / "weights" / spec.replace("/", "-")
    shape, recon = root / "shape", root / "recon"
    if not shape.is_dir():
        shutil.copytree(DEFAULT_SHAPE_WEIGHTS, shape, ignore=shutil.ignore_patterns("ca-vggt"))
        shutil.copytree(DEFAULT_RECON_WEIGHTS, recon)
        cfg = json.loads((recon / "config.json").read_text())
        cfg.setdefault("rpg", {})["cpu_dtype"] = recon_dt
        (recon / "config.json").write_text(json.dumps(cfg, indent=2))
        path = shape / "hunyuan3d-dit-v2-1" / "config.yaml"
        lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("  cpu_dtype:")]
        at = lines.index("rpg:") + 1
        path.write_text("\n".join(lines[:at] + [f"  cpu_dtype: {shape_dt}"] + lines[at:]) + "\n")
    return ["--weights", str(shape), "--recon-weights", str(recon), "--dtype", "auto"]


def run_one(obj: str, dtype: str, rnd: int, out: Path, extra: list[str]) -> dict:
    images = ROOT / "examples" / obj / "render_cond"
    tag = dtype.replace("/", "-")
    mesh = out / f"{obj}.{tag}.{rnd}.glb"
    work = out / f"{obj}.{tag}.{rnd}.rpg"
    shutil.rmtree(work, ignore_errors=True)
    flags = per_checkpoint_weights(dtype, out) if "/" in dtype else ["--dtype", dtype]
    t0 = time.perf_counter()
    summary = _rpg("reconstruct", str(images), "-o", str(mesh), "--work-dir", str(work), *flags, *extra)
    wall = time.perf_counter() - t0
    ev = _rpg("eval", str(mesh), str(images / "mesh.ply"))
    stages = {s["stage"]: s["seconds"] for s in summary["stages"]}
    shutil.rmtree(work, ignore_errors=True)
    return {
        "object": obj, "dtype": dtype, "round": rnd, "wall_s": round(wall, 2),
        "network_s": round(sum(stages.get(s, 0.0) for s in NETWORK_STAGES), 2), "stages": stages,
        "dtypes": summary.get("dtypes"), "chamfer_l1": ev.get("chamfer_l1"), "fscore": ev.get("fscore"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", default="chair_200001")
    ap.add_argument("--dtypes", default="fp32,bf16")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_dtype")
    ap.add_argument("--json", action="store_true", help="also write OUT/bench_dtype.json")
    ap.add_argument("rpg_args", nargs="*", help="extra `rpg reconstruct` flags after --, e.g. -- --steps 10")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    rows = []
    print(f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '(unset)')}; the machine may be shared: "
          f"timings are noisy, compare the medians")
    for obj in [o.strip() for o in args.objects.split(",") if o.strip()]:
        for rnd in range(args.rounds):
            for dt in dtypes:
                r = run_one(obj, dt, rnd, args.out, args.rpg_args)
                rows.append(r)
                print(f"{obj:14s} {dt:9s} round {rnd}: {r['wall_s']:7.1f} s (networks {r['network_s']:6.1f} s)  "
                      f"CD {r['chamfer_l1']:.4f}  F {r['fscore']:.3f}  resolved {r['dtypes']}", flush=True)
    print("\nobject         dtype      median wall s [min–max]   networks s   CD-L1    F@0.1")
    for obj in dict.fromkeys(r["object"] for r in rows):
        for dt in dtypes:
            mine = [r for r in rows if r["object"] == obj and r["dtype"] == dt]
            walls = [r["wall_s"] for r in mine]
            print(f"{obj:14s} {dt:9s}  {statistics.median(walls):7.1f} [{min(walls):.1f}–{max(walls):.1f}]"
                  f"        {statistics.median(r['network_s'] for r in mine):7.1f}"
                  f"     {statistics.mean(r['chamfer_l1'] for r in mine):.4f}   {statistics.mean(r['fscore'] for r in mine):.3f}")
    if args.json:
        (args.out / "bench_dtype.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
