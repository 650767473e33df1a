"""Benchmark exact FPS: rpg's pruned exact FPS vs brute force vs fpsample (81,920 -> 2,048 by default).

Usage: python tools/bench_fps.py [--n 81920] [--k 2048] [--repeats 3] [--large 400000] [--torch-loop]
Prints the best-of-repeats wall and process-CPU time of each method and whether its indices equal brute force
started at the same index. fpsample's bucket (QuickFPS) method does not honour start_idx as an index
of the input (it starts elsewhere), so it is compared with brute force started at its own first pick.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from rpg_cli.geometry.fps import farthest_point_sample, farthest_point_sample_bruteforce


def _best(fn, repeats: int) -> tuple[tuple[float, float], np.ndarray]:
    """-> ((best wall s, best process CPU s), indices). CPU time is robust to a loaded machine."""
    wall, cpu, out = float("inf"), float("inf"), None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return (wall, cpu), np.asarray(out, dtype=np.int64)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=81920)
    ap.add_argument("--k", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--torch-loop", action="store_true",
                    help="also time a plain allocating torch loop (slow, very sensitive to CPU load)")
    ap.add_argument("--large", type=int, default=400000, help="also time the pruned path on this many points (0: skip)")
    args = ap.parse_args()
    g = torch.Generator().manual_seed(0)
    clouds = {
        "sphere surface": torch.nn.functional.normalize(torch.randn(args.n, 3, generator=g), dim=1),
        "gaussian volume": torch.randn(args.n, 3, generator=g),
    }
    print(f"FPS {args.n} -> {args.k} points, best of {args.repeats}, torch threads {torch.get_num_threads()}")
    for name, pts in clouds.items():
        pn = pts.numpy()
        t_ref, ref = _best(lambda: farthest_point_sample_bruteforce(pts, args.k, 0).numpy(), args.repeats)
        rows = [("rpg farthest_point_sample (pruned, exact)",
                 *_best(lambda: farthest_point_sample(pts, args.k, 0).numpy(), args.repeats), ref)]
        rows.insert(0, ("rpg brute force (numpy loop)", t_ref, ref, ref))
        pt = pts.t().contiguous()

        def torch_loop() -> np.ndarray:
            d = torch.full((args.n,), float("inf"))
            out, i = [0], 0
            for _ in range(args.k - 1):
                c = pts[i]
                d = torch.minimum(d, ((pt[0] - c[0]) ** 2 + (pt[1] - c[1]) ** 2) + (pt[2] - c[2]) ** 2)
                i = int(torch.argmax(d))
                out.append(i)
            return np.array(out)

        if args.torch_loop:
            rows.insert(1, ("plain torch loop (allocating, 1 run)", *_best(torch_loop, 1), ref))
        try:
            import fpsample

            t, idx = _best(lambda: fpsample.fps_sampling(pn, args.k, start_idx=0), args.repeats)
            rows.append(("fpsample.fps_sampling (vanilla)", t, idx, ref))
            t, idx = _best(lambda: fpsample.bucket_fps_kdtree_sampling(pn, args.k, start_idx=0), args.repeats)
            own = farthest_point_sample(pts, args.k, int(idx[0])).numpy()
            rows.append((f"fpsample.bucket_fps_kdtree (starts at {int(idx[0])})", t, idx, own))
            t, idx = _best(lambda: fpsample.bucket_fps_kdline_sampling(pn, args.k, h=7, start_idx=0), args.repeats)
            own = farthest_point_sample(pts, args.k, int(idx[0])).numpy()
            rows.append((f"fpsample.bucket_fps_kdline h=7 (starts at {int(idx[0])})", t, idx, own))
        except ImportError:
            print("  fpsample not installed")
        print(f"[{name}]")
        for label, t, idx, want in rows:
            same = float((idx == want).mean())
            print(f"  {label:<52s} wall {t[0] * 1000:7.1f} ms  cpu {t[1] * 1000:7.1f} ms  same as exact: {same * 100:6.2f} %")
    if args.large:
        pts = torch.nn.functional.normalize(torch.randn(args.large, 3, generator=g), dim=1)
        print(f"[sphere surface, {args.large} -> {args.k}, one run]")
        t_b, ref = _best(lambda: farthest_point_sample_bruteforce(pts, args.k, 0).numpy(), 1)
        t_f, idx = _best(lambda: farthest_point_sample(pts, args.k, 0).numpy(), 1)
        for label, t, ix in (("rpg brute force", t_b, ref), ("rpg farthest_point_sample", t_f, idx)):
            print(f"  {label:<52s} wall {t[0] * 1000:7.1f} ms  cpu {t[1] * 1000:7.1f} ms  same as exact: {float((ix == ref).mean()) * 100:6.2f} %")


if __name__ == "__main__":
    main()
