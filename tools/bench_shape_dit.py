"""Benchmark: ShapeDiT / DINOv2 forward time on CPU at the release token counts, tiny widths.

Usage: python tools/bench_shape_dit.py [--tokens 4096] [--context 1370] [--repeats 3]
Prints one line per case: median seconds per forward and the network evaluations per second.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner
from rpg_cli.models.hunyuan.dit import ShapeDiT
from rpg_cli.models.hunyuan.velocity import make_velocity

GOLDEN = Path(__file__).resolve().parents[2] / "shared" / "reference" / "golden"
if not GOLDEN.is_dir():
    GOLDEN = Path("/work/shared/reference/golden")


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tokens", type=int, default=4096)
    ap.add_argument("--context", type=int, default=1370)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    torch.manual_seed(0)
    dit_cfg = json.loads((GOLDEN / "dit_tiny.json").read_text())
    dit = ShapeDiT(**dit_cfg).eval()
    x = torch.randn(1, a.tokens, dit_cfg["in_channels"])
    ctx = torch.randn(1, a.context, dit_cfg["context_dim"])
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, dit_tiny (hidden 32, depth 7, MoE 4x2)")
    for w in (1.0, 5.0):
        v = make_velocity(dit, ctx, guidance=w)
        s = _time(lambda: v(x, 0.5), a.repeats)
        print(f"dit_tiny velocity  T={a.tokens} L={a.context} guidance={w}: {s * 1e3:.1f} ms/eval "
              f"({1 / s:.1f} evals/s, batch rows {2 if w != 1 else 1})")
    cond = MultiViewConditioner(json.loads((GOLDEN / "dino_tiny.json").read_text()), multiview=True).eval()
    imgs = torch.randn(4, 3, 518, 518)
    rays = torch.randn(4, 37 * 37, 6)
    with torch.no_grad():
        s = _time(lambda: cond(imgs, rays), a.repeats)
        n = cond(imgs, rays).shape[1]
    print(f"dino_tiny conditioner 4 views x 518^2 -> {n} tokens: {s * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
