"""CA-VGGT-tiny training views exactly as the pipeline feeds them: package renderer, `bench` protocol,
the segment stage's "object" preprocessing.

Per train-split shape (family given, or rpg-tiny v1's rule `v1_category(seed)` = LEGACY_CATEGORIES[seed % 14]): the GT mesh (marching cubes at
`--resolution`) is normalised into the dataset frame as `rpg render` does, rendered from `--views`
`bench` cameras (seeded by the shape's seed) at `--size`², composited on white from the alpha and cut
by `rpg_cli.stages.segment.recon_preprocess(..., mode="object")` to the 112² image CA-VGGT sees. The
depth target is a second render of the mesh at 112² with the crop's intrinsics (exact per pixel, not
resampled). Cameras are moved to the canonical world (`DATASET_TO_CANONICAL`: Y-up, [-1, 1], so depths
double); the trainer applies the per-sample relative-canonical yaw (method.md §4).

Shards `views_<first>.npz` under `--out/train/` in the layout of tools/make_tiny_data.py (rgba with
alpha 255 = the composited image, depth 0 = background, K in 112² pixels, w2c canonical world).
Written atomically and skipped when present, so a killed run resumes.
Usage: python tools/make_vggt_data.py --out runs/data_vggt --count 400 --first 1000
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from rpg_cli.corpus import LEGACY_CATEGORIES, make_shape, split_of
from rpg_cli.geometry.cameras import DATASET_TO_CANONICAL, transform_cameras
from rpg_cli.render.dataset import normalise_world, yup_to_world
from rpg_cli.render.protocols import bench_cameras
from rpg_cli.render.raster import render_views
from rpg_cli.stages.reconstruct import box_affine
from rpg_cli.stages.segment import recon_preprocess
from rpg_cli.stages.segment_algo import composite_on_white

RECON = 112


def v1_category(seed: int) -> str:
    """The family rpg-tiny v1's data used for a seed (frozen: the 14 legacy categories in turn)."""
    return LEGACY_CATEGORIES[seed % len(LEGACY_CATEGORIES)]


def shape_views(seed: int, views: int, size: int, resolution: int, family: str | None = None,
                appearance: bool = False, recon: int = RECON, camera_seed: int | None = None) -> dict[str, np.ndarray]:
    """One shape's views cut to `recon`² (CA-VGGT's input size) as the segment stage cuts them.

    The `bench` cameras are drawn with `camera_seed` (default `seed`: v1's seeds name one shape each; a data
    set that reuses a seed across families must give every item its own camera seed)."""
    family = family or v1_category(seed)
    shape = make_shape(family, seed)
    v, f = shape.mesh(resolution)
    colors = shape.vertex_colors(v)
    world, _, _ = normalise_world(yup_to_world(torch.as_tensor(v, dtype=torch.float32)))
    f = torch.as_tensor(f, dtype=torch.long)
    cams = bench_cameras(views=views, size=size, seed=seed if camera_seed is None else camera_seed)
    if appearance:  # the shape's seeded materials and lights, moved to the dataset world as `rpg render` does
        from dataclasses import replace

        from rpg_cli.corpus.appearance import shape_appearance
        from rpg_cli.render.dataset import _YUP_TO_WORLD

        app = shape_appearance(shape, v, f)
        app = replace(app, lighting=app.lighting.rotated(_YUP_TO_WORLD))
        full = render_views(world, f, cams.K, cams.w2c, size, size, appearance=app)
    else:
        full = render_views(world, f, cams.K, cams.w2c, size, size, vertex_colors=colors)
    rgba, Ks = [], []
    for i, r in enumerate(full):
        a = r.rgba.numpy()
        comp = composite_on_white(a[..., :3], a[..., 3])
        img, _, box = recon_preprocess(comp, a[..., 3] > 127, recon, "object")
        rgba.append(np.concatenate([(img.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8),
                                    np.full((recon, recon, 1), 255, np.uint8)], -1))
        Ks.append((box_affine(box, recon, recon) @ cams.K[i].double()).float())
    K = torch.stack(Ks)
    small = render_views(world, f, K, cams.w2c, recon, recon)
    depth = torch.stack([torch.where(torch.isfinite(r.depth), r.depth, torch.zeros(())) for r in small])
    w2c = transform_cameras(cams.w2c, DATASET_TO_CANONICAL)
    return dict(rgba=np.stack(rgba), depth=(depth * 2.0).numpy().astype(np.float16),  # canonical units
                K=K.numpy().astype(np.float32), w2c=w2c.numpy().astype(np.float32),
                seed=np.int64(seed), camera_seed=np.int64(seed if camera_seed is None else camera_seed),
                family=np.str_(family))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "runs" / "data_vggt")
    ap.add_argument("--count", type=int, default=400)
    ap.add_argument("--first", type=int, default=1000, help="first train-split seed")
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=96)
    ap.add_argument("--shard-size", type=int, default=20)
    a = ap.parse_args()
    torch.set_num_threads(1)
    d = a.out / "train"
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    for s0 in range(a.first, a.first + a.count, a.shard_size):
        path = d / f"views_{s0:06d}.npz"
        if path.exists():
            continue
        items = []
        for seed in range(s0, min(s0 + a.shard_size, a.first + a.count)):
            assert split_of(seed) == "train", seed
            items.append(shape_views(seed, a.views, a.size, a.resolution))
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, **{k: np.stack([it[k] for it in items]) for k in items[0]})
        os.replace(tmp, path)
        print(f"{path.name}: {s0 + len(items) - a.first} shapes in {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
