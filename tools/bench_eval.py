"""Benchmark of the evaluation protocol: two meshes, 100k samples each, 4-start scaled ICP.

Usage: python tools/bench_eval.py [--samples 100000] [--repeats 3] [--yaw-starts 4]
Target: ≤ 3 s per `evaluate_meshes` call on the 2-core development CPU.
Prints the median wall time of the whole call (and its CPU time, all threads) and of its parts; the
machine is shared, so the load average at the start is printed too.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import trimesh

from rpg_cli.geometry.icp import align_multistart, apply_similarity, normalize_to_cube, yaw_rotations
from rpg_cli.metrics import evaluate_meshes, evaluate_points, sample_surface


def bench_meshes() -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray], np.ndarray]:
    """(GT, PRED, S_true): an asymmetric ~40k-face shape and a noisy, moved copy (PRED = S_true·GT + noise)."""
    parts = [trimesh.creation.box((1.0, 0.6, 0.4)), trimesh.creation.box((0.3, 0.8, 0.3)),
             trimesh.creation.icosphere(4, 0.25), trimesh.creation.cylinder(0.1, 0.9, sections=64)]
    parts[1].apply_translation((0.35, 0.5, 0.0))
    parts[2].apply_translation((-0.4, 0.1, 0.35))
    parts[3].apply_translation((-0.2, 0.0, -0.3))
    m = trimesh.util.concatenate(parts)
    for _ in range(3):
        m = m.subdivide()
    gv, gf = np.asarray(m.vertices), np.asarray(m.faces)
    S = np.eye(4)
    S[:3, :3] = 1.8 * yaw_rotations(360)[130]
    S[:3, 3] = (0.5, -1.0, 2.0)
    noise = np.random.default_rng(0).normal(scale=0.003, size=gv.shape)
    return (gv, gf), (apply_similarity(S, gv + noise), gf), S


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--yaw-starts", type=int, default=4)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    gt, pred, S_true = bench_meshes()
    print(f"GT {len(gt[0])} vertices / {len(gt[1])} faces; PRED the same, moved (yaw 130°, scale 1.8) + noise")

    total, cpu, parts = [], [], {"sample x2": [], "align (ICP)": [], "metrics": []}
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        res = evaluate_meshes(pred, gt, samples=args.samples, yaw_starts=args.yaw_starts)
        total.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        # the same steps, timed one by one
        t0 = time.perf_counter()
        g, _ = sample_surface(*gt, n=args.samples, seed=0)
        p, _ = sample_surface(*pred, n=args.samples, seed=1)
        t1 = time.perf_counter()
        gn = apply_similarity(normalize_to_cube(gt[0])[1], g)
        pn = apply_similarity(normalize_to_cube(pred[0])[1], p)
        S, _ = align_multistart(pn, gn, yaw_starts=args.yaw_starts)
        t2 = time.perf_counter()
        evaluate_points(apply_similarity(S, pn), gn)
        t3 = time.perf_counter()
        parts["sample x2"].append(t1 - t0)
        parts["align (ICP)"].append(t2 - t1)
        parts["metrics"].append(t3 - t2)

    recovered = np.abs(res.similarity @ S_true - res.gt_normalization).max()
    print(f"chamfer_l1 {res.chamfer_l1:.5f}  fscore {res.fscore:.4f}  scale {res.scale:.5f}  "
          f"|similarity·S_true − N_gt|max {recovered:.2e}")
    print(f"evaluate_meshes ({args.samples} samples, {args.yaw_starts} starts): cpu {statistics.median(cpu):.3f} s, "
          f"wall median {statistics.median(total):.3f} s over {args.repeats} (target ≤ 3 s)")
    for k, v in parts.items():
        print(f"  {k:12s} median {statistics.median(v):.3f} s")


if __name__ == "__main__":
    main()
