"""Training data for rpg-tiny v2 from the shape world: a sharded, resumable generator on both cores.

The PLAN names every shape explicitly: item i of a split is (family FAMILIES[i % F], seed
first_seed + i // F), FAMILIES being the family list given by `--families` (default: every family of
`rpg_cli.corpus.CATEGORIES` when the plan is first written). The plan is written once to
`OUT/<split>/plan.json` and reread on every later run, so adding families to the world later never
changes what an existing data set holds; the data cursor of a trainer is an item index into it.

Shard `geo_<first item:07d>.npz` holds `--shard-size` consecutive items (arrays stacked on axis 0):
    surf     [S, 6]  float16  area-uniform samples of the marching-cubes surface (at `--resolution`):
                              xyz + outward unit normal, canonical cube
    near     [S, 3]  float16  surf[j] + sigma_j N(0, I), sigma 0.01 for the first half, 0.05 after
                              (offsets clipped to +-0.25)
    near_sdf [S]     float16  the world's exact SDF there (positive inside)
    vol      [U, 3]  float16  uniform in [-1.05, 1.05]^3
    vol_sdf  [U]     float16
    item     []      int64    the plan index; seed [] int64; family [] str
With `--views V`, shard `views_<first item:07d>.npz` holds the CA-VGGT renders of the same items exactly as
the pipeline sees them (tools/make_vggt_data.py's procedure, `bench` protocol, cameras seeded per item by
`camera_seed(family, seed)`, recorded as `camera_seed`), with
the shape's appearance when `--appearance` is given (materials, textures, gloss, glass: seeded per shape),
cut to `--recon-size`² (112 default; write other sizes into another `--out`).

Shards are a regenerable cache under runs/ (never committed): written to a temporary file and renamed,
skipped when present, so a killed run resumes where it stopped. `--workers 2` runs two processes
(torch 1 thread each) over interleaved shards.

Usage: python tools/make_world_data.py --split train --count 20000 --out runs/world
       python tools/make_world_data.py --split val --count 500 --out runs/world
       python tools/make_world_data.py --measure 40          (seconds and bytes per shape, no shards)
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SURF_N = 16384
VOL_N = 8192


def shape_geo(family: str, seed: int, resolution: int) -> dict[str, np.ndarray]:
    """One shape's geometry supervision (see the module doc)."""
    import torch

    from rpg_cli.corpus import make_shape, sample_mesh_surface

    shape = make_shape(family, seed)
    v, f = shape.mesh(resolution)
    pts, nrm = sample_mesh_surface(v, f, SURF_N, seed=seed)
    g = torch.Generator().manual_seed(seed * 7919 + 17)
    sigma = torch.full((SURF_N, 1), 0.01)
    sigma[SURF_N // 2:] = 0.05
    near = pts + (torch.randn(SURF_N, 3, generator=g) * sigma).clamp(-0.25, 0.25)
    vol = torch.rand(VOL_N, 3, generator=g) * 2.1 - 1.05
    return dict(surf=torch.cat([pts, nrm], 1).numpy().astype(np.float16), near=near.numpy().astype(np.float16),
                near_sdf=shape.sdf(near).numpy().astype(np.float16), vol=vol.numpy().astype(np.float16),
                vol_sdf=shape.sdf(vol).numpy().astype(np.float16), seed=np.int64(seed), family=np.str_(family))


def make_plan(families: list[str], split: str, count: int) -> list[tuple[str, int]]:
    from rpg_cli.corpus import split_seeds

    seeds = split_seeds(split)
    plan = [(families[i % len(families)], seeds.start + i // len(families)) for i in range(count)]
    if plan and plan[-1][1] not in seeds:
        raise SystemExit(f"--count {count}: more seeds than the {split} split holds per family")
    return plan


def load_or_write_plan(out: Path, families: list[str] | None, split: str, count: int) -> list[tuple[str, int]]:
    """The split's plan: reread from `out/plan.json` (extended to `count` items with its own family list)."""
    path = out / "plan.json"
    if path.exists():
        meta = json.loads(path.read_text())
        if families and families != meta["families"]:
            raise SystemExit(f"{path}: written with other families; use another --out or drop --families")
        families = meta["families"]
    elif not families:
        from rpg_cli.corpus import CATEGORIES

        families = list(CATEGORIES)
    plan = make_plan(families, split, count)
    out.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"split": split, "families": families,
                               "rule": "item i = (families[i % F], split_start + i // F)"}, indent=1))
    os.replace(tmp, path)
    return plan


def _save(path: Path, items: list[dict[str, np.ndarray]]) -> int:
    arrays = {k: np.stack([it[k] for it in items]) for k in items[0]}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    tmp = path.with_name(path.stem + f".{os.getpid()}.tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)
    return len(buf.getvalue())


def camera_seed(family: str, seed: int) -> int:
    """The seed of one item's `bench` cameras. The plan gives every family the same seeds, so the seed
    alone would hand all the families of a seed one camera rig (the first world renders had 28 rigs for
    1,500 shapes); (family, seed) names the item."""
    return int.from_bytes(hashlib.sha256(f"{family}:{seed}".encode()).digest()[:4], "little")


def _views(family: str, seed: int, n_views: int, appearance: bool, recon: int = 112) -> dict[str, np.ndarray]:
    sys.path.insert(0, str(ROOT / "tools"))
    from make_vggt_data import shape_views  # noqa: E402  (tools/ is not a package)

    return shape_views(seed, n_views, 256, 96, family=family, appearance=appearance, recon=recon,
                       camera_seed=camera_seed(family, seed))


def _work(job) -> tuple[str, int, float]:
    import torch

    torch.set_num_threads(1)
    kind, path, items, args = job
    t0 = time.perf_counter()
    out, failed = [], []
    for i, (family, seed) in items:
        try:
            d = shape_geo(family, seed, args["resolution"]) if kind == "geo" else _views(
                family, seed, args["views"], args["appearance"], args.get("recon_size", 112))
        except Exception as e:  # a builder bug must not stop the data set: the item is left out and reported
            failed.append(f"{i} {family}:{seed} {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
            continue
        d["item"] = np.int64(i)
        out.append(d)
    nbytes = _save(Path(path), out) if out else 0
    return path, nbytes, time.perf_counter() - t0, failed


def measure(n: int, resolution: int) -> None:
    """Seconds and bytes per shape over `n` shapes spread over all families (1 thread)."""
    import torch

    from rpg_cli.corpus import CATEGORIES

    torch.set_num_threads(1)
    fams = list(CATEGORIES)
    plan = make_plan(fams, "train", n)
    secs, sizes, per_family = [], [], {}
    for fam, seed in plan:
        t0 = time.perf_counter()
        d = shape_geo(fam, seed, resolution)
        dt = time.perf_counter() - t0
        buf = io.BytesIO()
        np.savez(buf, **d)
        secs.append(dt)
        sizes.append(len(buf.getvalue()))
        per_family.setdefault(fam, []).append(dt)
    s, b = float(np.mean(secs)), float(np.mean(sizes))
    print(f"{n} shapes over {len(fams)} families, geo at resolution {resolution}, 1 thread:")
    print(f"  {s:.2f} s/shape (median {np.median(secs):.2f}, max {max(secs):.2f}), {b / 1e3:.0f} kB/shape")
    print(f"  20,000 shapes: {20000 * s / 3600:.1f} CPU-hours = {20000 * s / 3600 / 2:.1f} h on 2 workers, "
          f"{20000 * b / 1e9:.1f} GB")
    slow = sorted(per_family.items(), key=lambda kv: -np.mean(kv[1]))[:6]
    print("  slowest families: " + ", ".join(f"{k} {np.mean(v):.2f}s" for k, v in slow))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="train", choices=["train", "val", "test"])
    ap.add_argument("--count", type=int, default=20000, help="items of the plan to generate")
    ap.add_argument("--families", default="", help="comma list (default: every family, fixed in plan.json)")
    ap.add_argument("--shard-size", type=int, default=50)
    ap.add_argument("--resolution", type=int, default=96, help="marching-cubes resolution of the GT surface")
    ap.add_argument("--views", type=int, default=0, help="also write CA-VGGT renders, this many per shape")
    ap.add_argument("--appearance", action="store_true", help="renders with the shapes' seeded appearance")
    ap.add_argument("--recon-size", type=int, default=112,
                    help="side of the CA-VGGT input the views are cut to (a multiple of 14; 140 for 10x10 patches)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "world")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--measure", type=int, default=0, help="only measure the cost over this many shapes")
    a = ap.parse_args()
    if a.measure:
        return measure(a.measure, a.resolution)
    out = a.out / a.split
    plan = load_or_write_plan(out, [f for f in a.families.split(",") if f], a.split, a.count)
    kinds = ["geo"] + (["views"] if a.views else [])
    if a.recon_size % 14:
        raise SystemExit(f"--recon-size: must be a multiple of 14 (the patch size), got {a.recon_size}")
    args = {"resolution": a.resolution, "views": a.views, "appearance": a.appearance, "recon_size": a.recon_size}
    jobs = []
    for kind in kinds:
        for s0 in range(0, len(plan), a.shard_size):
            path = out / f"{kind}_{s0:07d}.npz"
            if not path.exists():
                items = list(enumerate(plan))[s0:s0 + a.shard_size]
                jobs.append((kind, str(path), items, args))
    print(f"{len(plan)} items, {len(jobs)} shards to write under {out}", flush=True)
    t0, done, total_bytes = time.perf_counter(), 0, 0
    with mp.get_context("spawn").Pool(a.workers) as pool:
        for path, nbytes, secs, failed in pool.imap_unordered(_work, jobs):
            done += 1
            if failed:
                with open(out / "failed.txt", "a") as fh:
                    fh.write("".join(line + "\n" for line in failed))
                print(f"{Path(path).name}: {len(failed)} items failed to build (see failed.txt)", flush=True)
            total_bytes += nbytes
            el = time.perf_counter() - t0
            print(f"{Path(path).name}: {secs:.0f} s, {nbytes / 1e6:.1f} MB; {done}/{len(jobs)} shards, "
                  f"{el / 60:.1f} min, ETA {(len(jobs) - done) * el / done / 60:.0f} min", flush=True)


if __name__ == "__main__":
    main()
