"""Write examples/: test-split procedural objects rendered with the bench protocol (24 views, 256²).

Usage: python tools/make_examples.py [--out examples] [--size 256] [--resolution 96] [--appearance]
       python tools/make_examples.py --val 12 --out runs/valset   (the val-split tuning/benchmark set:
       seeds 100001, 100006, ... (step 5), category = LEGACY_CATEGORIES[seed % 14], rpg-tiny v1's rule)
Reproducible: the objects, cameras (seed 0) and renders are deterministic. Each object becomes
examples/<category>_<seed>/render_cond/ (000–023.png, transforms.json, mesh.ply = the GT mesh).
Flat part colours unless --appearance (each object's seeded materials, textures, gloss, glass, lights).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rpg_cli.corpus import LEGACY_CATEGORIES, make_shape, split_of
from rpg_cli.corpus.appearance import shape_appearance
from rpg_cli.render import write_render_cond

OBJECTS = [("chair", 200_001), ("vase", 200_002), ("car", 200_003), ("lamp", 200_004)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "examples")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=96, help="marching-cubes resolution of the GT mesh")
    ap.add_argument("--val", type=int, default=0, help="write this many val-split objects instead of the examples")
    ap.add_argument("--appearance", action="store_true", help="render with each object's seeded appearance")
    a = ap.parse_args()
    total = 0
    objects = OBJECTS
    if a.val:
        seeds = [100_001 + 5 * j for j in range(a.val)]
        objects = [(LEGACY_CATEGORIES[s % len(LEGACY_CATEGORIES)], s) for s in seeds]
    for category, seed in objects:
        assert split_of(seed) == ("val" if a.val else "test"), (category, seed)
        t0 = time.perf_counter()
        shape = make_shape(category, seed)
        v, f = shape.mesh(a.resolution)
        rc = write_render_cond(a.out / f"{category}_{seed}", v, f, views=24, protocol="bench", size=a.size,
                               seed=0, colors=shape.vertex_colors(v),
                               appearance=shape_appearance(shape, v, f) if a.appearance else None)
        size = sum(p.stat().st_size for p in rc.iterdir())
        total += size
        print(f"{rc}: {len(f)} faces, {size / 1e6:.2f} MB, {time.perf_counter() - t0:.1f} s")
    print(f"total {total / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
