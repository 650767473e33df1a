"""Compare training runs at equal wall time: the size choice of the v2 trainers, by measurement.

Reads each run folder's `curve.json` (tools/train_common.py: one entry per evaluation with `step`,
`wall_s`, `train` and `val`) and prints, at the wall time every run reached (or `--at SECONDS`), each
run's best validation loss so far, its step count there and its seconds per step. The run with the lowest
validation loss at equal wall time is marked.

Usage: python tools/compare_runs.py checkpoints/vae_v2-s runs/vae_cmp/vae_v2-m [--at 1320] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def at_wall_time(history: list[dict], t: float) -> dict | None:
    """Best val and the step reached over the evaluations made within `t` seconds of training."""
    done = [h for h in history if h.get("wall_s", 0) <= t + 1e-6 and h.get("val") is not None]
    if not done:
        return None
    best = min(done, key=lambda h: h["val"])
    last = done[-1]
    return {"val": best["val"], "best_step": best["step"], "step": last["step"], "wall_s": last["wall_s"],
            "s_per_step": last["wall_s"] / max(last["step"], 1)}


def compare(runs: dict[str, list[dict]], at: float | None = None) -> dict:
    if at is None:  # the longest time every run reached
        at = min(max((h.get("wall_s", 0) for h in hist if h.get("val") is not None), default=0)
                 for hist in runs.values())
    rows = {name: at_wall_time(hist, at) for name, hist in runs.items()}
    scored = {k: v for k, v in rows.items() if v}
    winner = min(scored, key=lambda k: scored[k]["val"]) if scored else None
    return {"at_wall_s": at, "runs": rows, "winner": winner}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="run folders holding curve.json")
    ap.add_argument("--at", type=float, default=None, help="wall time in seconds (default: what all reached)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    runs = {}
    for r in a.runs:
        f = r / "curve.json" if r.is_dir() else r
        if not f.is_file():
            sys.exit(f"{f}: no curve.json (a tools/train_*_v2.py run folder is expected)")
        runs[str(r)] = json.loads(f.read_text())
    res = compare(runs, a.at)
    print(f"at {res['at_wall_s']:.0f} s of training:")
    for name, row in res["runs"].items():
        if row is None:
            print(f"  {name}: no evaluation yet")
            continue
        mark = "  <- lowest" if name == res["winner"] else ""
        print(f"  {name}: val {row['val']:.4f} (best at step {row['best_step']}), {row['step']} steps, "
              f"{row['s_per_step']:.2f} s/step{mark}")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
