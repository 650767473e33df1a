"""Benchmark the offline fallback segmentation: IoU and time per case.

Each object with a ground-truth alpha (../shared/data/photos/*.png and some ../shared/data/real
renders) is composited over procedural backgrounds (uniform colours, linear gradients, gradient +
Gaussian noise); GT = alpha > 127. Prints one line per case and a summary.

    python tools/bench_segment.py [--side 512] [--frames 0,7,15]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from rpg_cli.io.images import load_image
from rpg_cli.stages.segment_algo import fallback_mask


def shared_dir() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.is_dir() else Path("/work/shared")


BACKGROUNDS: dict[str, dict] = {
    "uniform-blue": {"kind": "uniform", "c0": (60, 110, 170)},
    "uniform-green": {"kind": "uniform", "c0": (40, 160, 70)},
    "uniform-grey": {"kind": "uniform", "c0": (128, 128, 128)},
    "uniform-lightgrey": {"kind": "uniform", "c0": (215, 215, 220)},
    "gradient-teal-purple": {"kind": "gradient", "c0": (30, 140, 140), "c1": (120, 60, 150)},
    "gradient-grey": {"kind": "gradient", "c0": (200, 200, 200), "c1": (90, 90, 100)},
    "noise-blue": {"kind": "noise", "c0": (60, 110, 170), "c1": (100, 140, 200), "sigma": 8.0},
    "noise-green": {"kind": "noise", "c0": (40, 160, 70), "c1": (90, 130, 60), "sigma": 8.0},
}


def make_background(h: int, w: int, spec: dict, seed: int = 0) -> np.ndarray:
    """float32 [h, w, 3] in 0..255: uniform, a diagonal linear gradient, or gradient + noise."""
    c0 = np.array(spec["c0"], np.float32)
    if spec["kind"] == "uniform":
        return np.broadcast_to(c0, (h, w, 3)).astype(np.float32)
    c1 = np.array(spec["c1"], np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = (0.7 * xx / (w - 1) + 0.3 * yy / (h - 1))[..., None]
    bg = c0 * (1 - t) + c1 * t
    if spec["kind"] == "noise":
        bg = bg + np.random.default_rng(seed).normal(0, spec["sigma"], bg.shape).astype(np.float32)
    return bg


def composite(rgb: np.ndarray, alpha: np.ndarray, bg: np.ndarray) -> np.ndarray:
    a = alpha.astype(np.float32)[..., None] / 255.0
    return np.clip(rgb.astype(np.float32) * a + bg * (1 - a), 0, 255).round().astype(np.uint8)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def objects(side: int, frames: list[int]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    root = shared_dir() / "data"
    out = []
    for p in sorted((root / "photos").glob("*.png")):
        img = load_image(p, max_side=side)
        out.append((p.stem, img.rgb, img.alpha))
    for d in sorted((root / "real").iterdir()):
        for f in frames:
            img = load_image(d / "render_cond" / f"{f:03d}.png", max_side=side)
            out.append((f"{d.name}/{f:03d}", img.rgb, img.alpha))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--side", type=int, default=512, help="downscale inputs to this long side")
    ap.add_argument("--frames", default="0,7,15", help="real render frames to use")
    args = ap.parse_args()
    cv2.setRNGSeed(0)
    frames = [int(f) for f in args.frames.split(",")]
    rows = []
    for name, rgb, alpha in objects(args.side, frames):
        gt = alpha > 127
        for bname, spec in BACKGROUNDS.items():
            img = composite(rgb, alpha, make_background(*gt.shape, spec, seed=1))
            t0 = time.perf_counter()
            m = fallback_mask(img)
            dt = time.perf_counter() - t0
            rows.append((name, bname, iou(m, gt), dt))
            print(f"{name:16s} {bname:22s} IoU {rows[-1][2]:.3f}  {1000 * dt:6.0f} ms", flush=True)
    ious = np.array([r[2] for r in rows])
    times = np.array([r[3] for r in rows])
    for kind in ("uniform", "gradient", "noise"):
        sel = np.array([r[1].startswith(kind) for r in rows])
        n = int(sel.sum())
        print(f"{kind:9s} mean IoU {ious[sel].mean():.3f}  min {ious[sel].min():.3f}  (n={n})")
    print(f"all       mean IoU {ious.mean():.3f}  min {ious.min():.3f}  "
          f"median time {1000 * np.median(times):.0f} ms at side {args.side} (n={len(rows)})")


if __name__ == "__main__":
    main()
