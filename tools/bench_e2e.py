"""The end-to-end test's figures per object: every shipped example through `rpg reconstruct` at the test's
settings (10 steps, octree 64, default views and init), scored by `rpg eval` (20k samples): CD-L1 and F@0.1.

This is what `tests/test_end_to_end.py` asserts thresholds on; run it to see the margins (and extra
`rpg reconstruct` flags after `--`, e.g. `-- --mask-refine none`, to compare a mode).

Usage: python tools/bench_e2e.py [--json OUT] [-- EXTRA_RECONSTRUCT_FLAGS...]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = ("car_200003", "chair_200001", "lamp_200004", "vase_200002")


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(own)
    from typer.testing import CliRunner

    from rpg_cli.cli.app import app

    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in OBJECTS:
            rc = ROOT / "examples" / name / "render_cond"
            out = Path(tmp) / f"{name}.glb"
            r = CliRunner().invoke(app, ["reconstruct", str(rc), "-o", str(out), "--steps", "10",
                                         "--octree-resolution", "64", "--json", *extra])
            if r.exit_code != 0:
                raise SystemExit(f"{name}: rpg reconstruct failed: {r.output.strip().splitlines()[-1]}")
            e = CliRunner().invoke(app, ["eval", str(out), str(rc / "mesh.ply"), "--samples", "20000", "--json"])
            m = json.loads(e.stdout)
            rows[name] = {"chamfer_l1": round(m["chamfer_l1"], 5), "fscore": round(m["fscore"], 5),
                          "mask_refine": json.loads(r.stdout)["params"]["mask_refine"]}
            print(f"{name:<14} CD-L1 {rows[name]['chamfer_l1']:.4f}  F@0.1 {rows[name]['fscore']:.4f}", flush=True)
    f = [r["fscore"] for r in rows.values()]
    cd = [r["chamfer_l1"] for r in rows.values()]
    summary = {"objects": rows, "mean_f": round(sum(f) / len(f), 4), "min_f": min(f),
               "mean_cd": round(sum(cd) / len(cd), 4), "extra_flags": extra}
    print(f"mean F {summary['mean_f']:.3f}, min F {summary['min_f']:.3f}, mean CD {summary['mean_cd']:.4f}")
    if a.json:
        a.json.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
