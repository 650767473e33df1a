"""Bring your own cloud, no images: each object's complete surface inverted and regenerated, scored against its mesh.

Per object of a dataset folder (default `../shared/data/real`: `<obj>/surface.npz` beside `<obj>/render_cond/mesh.ply`):
`rpg invert <obj>/surface.npz --normalize --init inv -o <tmp>/z.npz --mesh <tmp>/mesh.glb [EXTRA ...]`, then
`rpg eval <tmp>/mesh.glb <obj>/render_cond/mesh.ply --json` (its scaled ICP: the normalised cloud's box is the
cube, the dataset mesh the same frame at half size). Prints CD-L1 and F@0.1 per object and their means.

Usage: python tools/bench_invert_cloud.py [DATASET] [-- EXTRA invert options, e.g. --init interp --weights DIR]
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from typer.testing import CliRunner

from bench_e2e import asks_for_help, cli_message
from rpg_cli.cli.app import app

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASET = ROOT.parent / "shared" / "data" / "real"


def dataset_objects(dataset: Path) -> list[Path]:
    """The object folders of `dataset` that hold both a `surface.npz` and a `render_cond/mesh.ply`, sorted."""
    return sorted(p for p in Path(dataset).iterdir()
                  if (p / "surface.npz").is_file() and (p / "render_cond" / "mesh.ply").is_file())


def run(dataset: Path, extra: list[str]) -> dict[str, tuple[float, float]] | None:
    """{object: (CD-L1, F@0.1)}; None (after a one-line message) when a command fails."""
    runner = CliRunner()
    scores = {}
    with tempfile.TemporaryDirectory() as tmp:
        for obj in dataset_objects(dataset):
            z, mesh = Path(tmp) / f"{obj.name}.npz", Path(tmp) / f"{obj.name}.glb"
            res = runner.invoke(app, ["invert", str(obj / "surface.npz"), "--normalize", "--init", "inv",
                                      "-o", str(z), "--mesh", str(mesh), "--json", *extra])
            if res.exit_code != 0:
                print(f"error: {obj.name}: invert exited {res.exit_code}: {cli_message(res.output)}", file=sys.stderr)
                return None
            ev = runner.invoke(app, ["eval", str(mesh), str(obj / "render_cond" / "mesh.ply"), "--json"])
            if ev.exit_code != 0:
                print(f"error: {obj.name}: eval exited {ev.exit_code}: {cli_message(ev.output)}", file=sys.stderr)
                return None
            m = json.loads(ev.stdout)
            scores[obj.name] = (m["chamfer_l1"], m["fscore"])
            print(f"{obj.name:12s} CD-L1 {m['chamfer_l1']:.4f}  F@0.1 {m['fscore']:.3f}", flush=True)
    return scores


def main(argv: list[str]) -> int:
    if asks_for_help(argv):
        print(__doc__)
        return 0
    args, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    if len(args) > 1:
        print(f"error: one dataset folder at most, got {' '.join(args)}", file=sys.stderr)
        return 2
    dataset = Path(args[0]) if args else DEFAULT_DATASET
    if not dataset.is_dir() or not dataset_objects(dataset):
        print(f"error: {dataset}: no <obj>/surface.npz with <obj>/render_cond/mesh.ply", file=sys.stderr)
        return 2
    scores = run(dataset, extra)
    if scores is None:
        return 2
    n = len(scores)
    print(f"mean CD-L1 {sum(c for c, _ in scores.values()) / n:.4f}  mean F@0.1 "
          f"{sum(f for _, f in scores.values()) / n:.3f}  max CD-L1 {max(c for c, _ in scores.values()):.4f}"
          + (f"  ({' '.join(extra)})" if extra else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
