"""The end-to-end test's figures: each shipped example reconstructed at the test's settings and evaluated.

`tests/test_end_to_end.py` asserts thresholds on these numbers; this prints them, so that a change to the
pipeline can be scored (and the thresholds raised) without reading them out of a failing assertion.
Per example: `rpg reconstruct examples/<obj>/render_cond -o <tmp>.glb --steps 10 --octree-resolution 64
[EXTRA ...]`, then `rpg eval <tmp>.glb examples/<obj>/render_cond/mesh.ply --samples 20000`; F@0.1 and CD-L1
per object, their means and the minimum F.

Usage: python tools/bench_e2e.py [-- EXTRA reconstruct options, e.g. --no-hull-clip]
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from typer.testing import CliRunner

from rpg_cli.cli.app import app

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
OBJECTS = ("car_200003", "chair_200001", "lamp_200004", "vase_200002")  # as tests/test_end_to_end.py


def _one_line(text: str) -> str:
    """The CLI's message (a rich box) on one line."""
    return " ".join(w for w in text.replace("Error", " ").split() if w.strip("╭─╮│╰╯"))


def main(extra: list[str]) -> int:
    runner = CliRunner()
    f, cd = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in OBJECTS:
            rc = EXAMPLES / name / "render_cond"
            out = Path(tmp) / f"{name}.glb"
            res = runner.invoke(app, ["reconstruct", str(rc), "-o", str(out), "--steps", "10",
                                      "--octree-resolution", "64", "--json", *extra])
            if res.exit_code != 0:
                print(f"error: {name}: reconstruct exited {res.exit_code}: {_one_line(res.output)}", file=sys.stderr)
                return 2
            ev = runner.invoke(app, ["eval", str(out), str(rc / "mesh.ply"), "--samples", "20000", "--json"])
            if ev.exit_code != 0:
                print(f"error: {name}: eval exited {ev.exit_code}: {_one_line(ev.output)}", file=sys.stderr)
                return 2
            m = json.loads(ev.stdout)
            f[name], cd[name] = m["fscore"], m["chamfer_l1"]
            print(f"{name:14s} F@0.1 {f[name]:.3f}  CD-L1 {cd[name]:.4f}", flush=True)
    print(f"mean F {sum(f.values()) / len(f):.3f}  min F {min(f.values()):.3f}  mean CD {sum(cd.values()) / len(cd):.4f}"
          + (f"  ({' '.join(extra)})" if extra else ""))
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    sys.exit(main(args[1:] if args[:1] == ["--"] else args))
