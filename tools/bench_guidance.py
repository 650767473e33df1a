"""Which classifier-free guidance scale suits a shape checkpoint: CD / F@0.1 of `rpg reconstruct`
(in-process) on the shipped examples, for several `--guidance` values and initialisations.

    python tools/bench_guidance.py [--guidance 1,2,5] [--init inv,interp] [--gt-points] [--steps 10] [--weights DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from rpg_cli.io.mesh import load_mesh
from rpg_cli.metrics.evaluate import evaluate_meshes
from rpg_cli.pipeline import RunParams, run_pipeline

ROOT = Path(__file__).resolve().parents[1] / "examples"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--guidance", default="1,2,5")
    ap.add_argument("--init", default="inv,interp")
    ap.add_argument("--objects", default="chair_200001,vase_200002")
    ap.add_argument("--gt-points", action="store_true")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--octree-resolution", type=int, default=96)
    ap.add_argument("--weights", default=None, help="shape model folder (default: the shipped rpg-tiny)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="rpg-guidance-"))
    print(f"{'object':<14} {'init':<7} {'w':>4} {'CD':>7} {'F@0.1':>6}")
    for obj in args.objects.split(","):
        e = ROOT / obj / "render_cond"
        imgs = tuple(str(e / f"{i:03d}.png") for i in (9, 18, 19, 20))
        gt = load_mesh(e / "mesh.ply")
        for init in args.init.split(","):
            for w in (float(x) for x in args.guidance.split(",")):
                p = RunParams(images=imgs, steps=args.steps, octree_resolution=args.octree_resolution, init=init,
                              guidance=w, weights=args.weights, gt_points=str(e / "mesh.ply") if args.gt_points else None)
                a = run_pipeline(p, work / obj).artifacts["extract"]
                m = evaluate_meshes((a["vertices"], a["faces"]), gt, samples=20000).to_dict()
                print(f"{obj:<14} {init:<7} {w:4g} {m['chamfer_l1']:7.4f} {m['fscore']:6.3f}")


if __name__ == "__main__":
    main()
