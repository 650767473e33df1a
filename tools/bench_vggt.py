"""Benchmark the VGGT re-implementation and the reconstruct-stage geometry on CPU (float32).

Usage: python tools/bench_vggt.py [--views 4] [--repeats 2]
Prints best-of-repeats wall times for: the tiny golden VGGT forward, one full-size (VGGT-1B width)
frame+global block pair at 392x518 (x24 estimates the aggregator trunk, without the DINO ViT and
heads), and unprojection / selection / normals / canonicalisation on `views` maps of 392x518.
Weights are random (no network); timings only.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from rpg_cli.geometry.canonicalize import canonicalize_vggt
from rpg_cli.geometry.normals import point_map_normals
from rpg_cli.geometry.unproject import depth_to_world_points, select_points
from rpg_cli.models.vggt import VGGT
from rpg_cli.models.vggt.layers import Block, RotaryPositionEmbedding2D, PositionGetter


def best(fn, repeats: int) -> float:
    t_best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t_best = min(t_best, time.perf_counter() - t0)
    return t_best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")

    golden = Path(__file__).resolve().parents[2] / "shared" / "reference" / "golden" / "vggt_tiny.json"
    if not golden.is_file():
        golden = Path("/work/shared/reference/golden/vggt_tiny.json")
    tiny = VGGT.from_config(json.loads(golden.read_text())).eval()
    x = torch.rand(1, args.views, 3, 56, 70)
    with torch.no_grad():
        t = best(lambda: tiny(x), args.repeats)
    print(f"tiny VGGT forward, S={args.views}, 56x70: {t * 1e3:.1f} ms")

    h, w, s = 392, 518, 2
    rope = RotaryPositionEmbedding2D(100)
    blk_f = Block(1024, 16, qk_norm=True, init_values=0.01, rope=rope).eval()
    blk_g = Block(1024, 16, qk_norm=True, init_values=0.01, rope=rope).eval()
    p = 5 + (h // 14) * (w // 14)
    tok = torch.randn(s, p, 1024)
    pos = torch.cat([torch.zeros(s, 5, 2, dtype=torch.long), PositionGetter()(s, h // 14, w // 14, tok.device) + 1], 1)

    def pair():
        y = blk_f(tok, pos)
        return blk_g(y.reshape(1, s * p, 1024), pos.reshape(1, s * p, 2))

    with torch.no_grad():
        t = best(pair, args.repeats)
    print(f"full-size frame+global block pair, S={s}, {h}x{w} (P={p}): {t:.3f} s  (x24 = {24 * t:.1f} s trunk)")

    v = args.views
    g = torch.Generator().manual_seed(0)
    depth = 1.0 + torch.rand(v, h, w, generator=g)
    w2c = torch.eye(4).repeat(v, 1, 1)
    w2c[:, 2, 3] = torch.linspace(0.0, 1.0, v)
    k = torch.tensor([[400.0, 0, w / 2], [0, 400.0, h / 2], [0, 0, 1]]).repeat(v, 1, 1)
    conf = 1.0 + torch.rand(v, h, w, generator=g)
    masks = torch.rand(v, h, w, generator=g) > 0.3
    t = best(lambda: depth_to_world_points(depth, w2c, k), args.repeats)
    pts = depth_to_world_points(depth, w2c, k)
    print(f"depth_to_world_points {v}x{h}x{w}: {t * 1e3:.1f} ms")
    t = best(lambda: select_points(pts, conf, masks), args.repeats)
    sel = select_points(pts, conf, masks)[0]
    print(f"select_points (drop 20%): {t * 1e3:.1f} ms -> {sel.shape[0]} points")
    t = best(lambda: point_map_normals(pts, w2c), args.repeats)
    print(f"point_map_normals: {t * 1e3:.1f} ms")
    t = best(lambda: canonicalize_vggt(sel, w2c), args.repeats)
    print(f"canonicalize_vggt ({sel.shape[0]} points): {t * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
