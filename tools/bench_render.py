"""Benchmark the CPU renderer: 24 bench-protocol views of a ~50k-face mesh at 512², per backend.

Usage: python tools/bench_render.py [--size 512] [--views 24] [--threads 1]   (0: torch default threads)
Prints seconds per backend (wall and process CPU), plus a 128² training-size figure, and the same
24 views with the shape's seeded appearance (`--appearance` rendering): opaque (textures, gloss,
lights) and with its largest material turned to glass (depth peeling, up to 6 layers composited).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import random
import time

import torch

from rpg_cli.corpus import make_shape
from rpg_cli.render import available_backends, bench_cameras, render_views
from rpg_cli.corpus.appearance import draw_glass, shape_appearance
from rpg_cli.render.dataset import _YUP_TO_WORLD, normalise_world, yup_to_world


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--threads", type=int, default=1, help="torch threads while rendering (0 = leave as is)")
    a = ap.parse_args()
    for cat in ("car", "table", "mug"):  # the first test-split object with >= 50k faces at 128³
        shape = make_shape(cat, 200_000)
        v, f = shape.mesh(128)
        if f.shape[0] >= 50_000:
            break
    f = f[:50_000]
    world, _, _ = normalise_world(yup_to_world(v))
    cols = shape.vertex_colors(v)
    print(f"mesh: {v.shape[0]} vertices, {f.shape[0]} faces; torch threads {torch.get_num_threads()}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    for size, views in ((a.size, a.views), (128, a.views)):
        cams = bench_cameras(views, size, seed=0)
        for backend in available_backends():
            render_views(world, f, cams.K[:1], cams.w2c[:1], size, size, vertex_colors=cols, backend=backend)
            t0, c0 = time.perf_counter(), time.process_time()
            out = render_views(world, f, cams.K, cams.w2c, size, size, vertex_colors=cols, backend=backend,
                               threads=a.threads or None)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            px = sum(int(r.mask.sum()) for r in out)
            print(f"{backend:8s} {views} views @ {size}²: {wall:6.2f} s wall, {cpu:6.2f} s CPU "
                  f"({wall / views * 1000:.0f} ms/view, {px} object pixels)")
        app = shape_appearance(shape, v, f)
        app = dataclasses.replace(app, lighting=app.lighting.rotated(_YUP_TO_WORLD))
        big = int(torch.bincount(app.face_material).argmax())
        glass = dataclasses.replace(app, materials=tuple(draw_glass(random.Random(0)) if i == big else m
                                                         for i, m in enumerate(app.materials)))
        for name, ap_ in (("opaque", app), ("glass", glass)):
            render_views(world, f, cams.K[:1], cams.w2c[:1], size, size, appearance=ap_)
            t0, c0 = time.perf_counter(), time.process_time()
            out = render_views(world, f, cams.K, cams.w2c, size, size, appearance=ap_, threads=a.threads or None)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            print(f"appearance {name:6s} {views} views @ {size}²: {wall:6.2f} s wall, {cpu:6.2f} s CPU "
                  f"({wall / views * 1000:.0f} ms/view)")
    t0 = time.perf_counter()
    for seed in range(5):
        make_shape("chair", 200_000 + seed).mesh(128)
    print(f"corpus: make_shape + mesh(128): {(time.perf_counter() - t0) / 5:.2f} s per shape (chair, 5 seeds)")


if __name__ == "__main__":
    main()
