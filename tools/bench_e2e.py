"""The end-to-end test's figures: each shipped example reconstructed at the test's settings and evaluated.

`tests/test_end_to_end.py` asserts thresholds on these numbers; this prints them, so that a change to the
pipeline can be scored (and the thresholds raised) without reading them out of a failing assertion.
Per example: `rpg reconstruct examples/<obj>/render_cond -o <tmp>.glb --steps 10 --octree-resolution 64
[EXTRA ...]`, then `rpg eval <tmp>.glb examples/<obj>/render_cond/mesh.ply --samples 20000`; F@0.1 and CD-L1
per object, their means and the minimum F.

With `--seeds 0,3,6` each seed is a separate run (`--seed S` added to EXTRA) and a last line gives the means over
the seeds. A seed's candidates are the seeds S ... S + candidates - 1, so seeds closer than the candidate count
share samples (0, 1, 2 at 3 candidates mostly pick the same one); space them by at least that.

Usage: python tools/bench_e2e.py [--seeds 0,3,6] [-- EXTRA reconstruct options, e.g. --no-hull-clip]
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


def cli_message(text: str) -> str:
    """The CLI's message (a rich box) on one line."""
    return " ".join(w for w in text.replace("Error", " ").split() if w.strip("╭─╮│╰╯"))


def asks_for_help(argv: list[str]) -> bool:
    """Whether `-h` / `--help` comes before `--` (after it, it is an EXTRA option and goes to the command)."""
    head = argv[:argv.index("--")] if "--" in argv else argv
    return bool({"-h", "--help"} & set(head))


def split_args(argv: list[str]) -> tuple[list[int] | None, list[str]]:
    """`[--seeds 0,3,6] [-- EXTRA ...]` -> (seeds or None, EXTRA); ValueError on anything else before `--`."""
    seeds, rest = None, list(argv)
    if rest[:1] == ["--seeds"]:
        if len(rest) < 2:
            raise ValueError("--seeds needs a comma-separated list, e.g. --seeds 0,3,6")
        try:
            seeds = [int(x) for x in rest[1].split(",") if x.strip()]
        except ValueError:
            raise ValueError(f"--seeds: not a list of integers: {rest[1]!r}") from None
        if not seeds:
            raise ValueError("--seeds: the list is empty")
        rest = rest[2:]
    if rest[:1] == ["--"]:
        return seeds, rest[1:]
    if rest and seeds is not None:
        raise ValueError(f"unexpected {rest[0]!r}: reconstruct options go after `--`")
    return seeds, rest


def seeds_summary(per_seed: dict[int, tuple[float, float, float]]) -> str:
    """{seed: (mean F, min F, mean CD)} -> the line of their means over the seeds."""
    n = len(per_seed)
    mf, mn, cd = (sum(v[i] for v in per_seed.values()) / n for i in range(3))
    return (f"over seeds {','.join(map(str, per_seed))}: mean F {mf:.3f}  min F {mn:.3f} (mean of the minima; lowest "
            f"{min(v[1] for v in per_seed.values()):.3f})  mean CD {cd:.4f}")


def main(extra: list[str], seeds: list[int] | None = None) -> int:
    if seeds:
        per_seed = {}
        for seed in seeds:
            print(f"seed {seed}", flush=True)
            out = run_once([*extra, "--seed", str(seed)])
            if out is None:
                return 2
            per_seed[seed] = out
        print(seeds_summary(per_seed))
        return 0
    return 0 if run_once(extra) is not None else 2


def run_once(extra: list[str]) -> tuple[float, float, float] | None:
    """One pass over the examples; prints their rows and summary -> (mean F, min F, mean CD), None on an error."""
    runner = CliRunner()
    f, cd = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in OBJECTS:
            rc = EXAMPLES / name / "render_cond"
            out = Path(tmp) / f"{name}.glb"
            res = runner.invoke(app, ["reconstruct", str(rc), "-o", str(out), "--steps", "10",
                                      "--octree-resolution", "64", "--json", *extra])
            if res.exit_code != 0:
                print(f"error: {name}: reconstruct exited {res.exit_code}: {cli_message(res.output)}", file=sys.stderr)
                return None
            ev = runner.invoke(app, ["eval", str(out), str(rc / "mesh.ply"), "--samples", "20000", "--json"])
            if ev.exit_code != 0:
                print(f"error: {name}: eval exited {ev.exit_code}: {cli_message(ev.output)}", file=sys.stderr)
                return None
            m = json.loads(ev.stdout)
            f[name], cd[name] = m["fscore"], m["chamfer_l1"]
            print(f"{name:14s} F@0.1 {f[name]:.3f}  CD-L1 {cd[name]:.4f}", flush=True)
    summary = (sum(f.values()) / len(f), min(f.values()), sum(cd.values()) / len(cd))
    print(f"mean F {summary[0]:.3f}  min F {summary[1]:.3f}  mean CD {summary[2]:.4f}"
          + (f"  ({' '.join(extra)})" if extra else ""))
    return summary


if __name__ == "__main__":
    if asks_for_help(sys.argv[1:]):
        print(__doc__)
        sys.exit(0)
    try:
        seeds, extra = split_args(sys.argv[1:])
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    sys.exit(main(extra, seeds))
