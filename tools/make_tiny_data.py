"""Training / evaluation data for the rpg-tiny models, from the procedural corpus.

Two stages, each writing `.npz` shards of `--shard-size` shapes under `--out/<split>/`:

`geo`   per shape (category = LEGACY_CATEGORIES[seed % 14]: rpg-tiny v1's frozen rule; v2 uses make_world_data.py):
        surf     [S, 6]  float16  area-uniform surface samples: xyz + outward unit normal (canonical cube)
        near     [S, 3]  float16  surf[j] + sigma_j * N(0, I) (sigma 0.01 for the first half, 0.05 after,
                                  offsets clipped to +-0.25)
        near_sdf [S]     float16  exact corpus SDF there (positive inside)
        vol      [U, 3]  float16  uniform in [-1.05, 1.05]^3
        vol_sdf  [U]     float16
        stacked over the shard: arrays [n, ...], plus `seed [n]`, `category [n]` (index into LEGACY_CATEGORIES).
`views` per shape: `--views` renders with the `train` camera protocol of `rpg_cli.render` when that module
        is available, else with the small z-buffer splatting renderer below (same camera protocol as
        method.md §6: sphere radius 7.5 in a [-1, 1] normalisation, i.e. 3.75 in the canonical cube here
        is NOT used — we use the paper's numbers: radius 7.5 with meshes in [-1,1], jitter +-0.2, FOV 38-63 deg).
        rgba [n, V, H, W, 4] uint8, depth [n, V, H, W] float16 (camera z, 0 = background),
        K [n, V, 3, 3] float32 (pixels of the H x W image), w2c [n, V, 4, 4] float32 (OpenCV, canonical world).

Shards are written atomically and skipped when present, so an interrupted run resumes.
Usage: python tools/make_tiny_data.py --stage geo --split train --count 2000 --out runs/data
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from rpg_cli.corpus import LEGACY_CATEGORIES as CATEGORIES, make_shape, sample_mesh_surface, split_seeds

SURF_N = 16384
VOL_N = 8192


def shape_geo(seed: int, mesh_res: int = 96) -> dict[str, np.ndarray]:
    """One shape's geometry supervision (see module doc)."""
    cat = CATEGORIES[seed % len(CATEGORIES)]
    shape = make_shape(cat, seed)
    v, f = shape.mesh(mesh_res)
    pts, nrm = sample_mesh_surface(v, f, SURF_N, seed=seed)
    g = torch.Generator().manual_seed(seed + 17)
    sigma = torch.full((SURF_N, 1), 0.01)
    sigma[SURF_N // 2:] = 0.05
    near = pts + (torch.randn(SURF_N, 3, generator=g) * sigma).clamp(-0.25, 0.25)
    vol = torch.rand(VOL_N, 3, generator=g) * 2.1 - 1.05
    near_sdf = shape.sdf(near)
    vol_sdf = shape.sdf(vol)
    return dict(surf=torch.cat([pts, nrm], 1).numpy().astype(np.float16), near=near.numpy().astype(np.float16),
                near_sdf=near_sdf.numpy().astype(np.float16), vol=vol.numpy().astype(np.float16),
                vol_sdf=vol_sdf.numpy().astype(np.float16), seed=np.int64(seed),
                category=np.int64(CATEGORIES.index(cat)), verts=v.numpy(), faces=f.numpy())


# ----------------------------------------------------------------------------- views
def look_at_w2c(center: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """Camera-from-world [4, 4], OpenCV axes (x right, y down, z forward), world Y up, looking at `target`."""
    target = np.zeros(3) if target is None else target
    z = target - center
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = -R @ center
    return m


def train_cameras(n: int, size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Paper training protocol (method.md §6): uniform on a sphere of radius 7.5 (meshes in [-1, 1]),
    per-axis jitter in [-0.2, 0.2], FOV 38-63 deg. -> K [n, 3, 3], w2c [n, 4, 4]."""
    Ks, Ws = [], []
    for _ in range(n):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        c = d * 7.5 + rng.uniform(-0.2, 0.2, 3)
        fov = math.radians(rng.uniform(38.0, 63.0))
        # the object (radius ~1.7 at most) must fill the frame: the paper's distance with its FOV
        f = 0.5 * size / math.tan(0.5 * fov)
        # rescale distance so the object stays in view for wide and narrow FOVs alike
        dist = 1.45 / math.tan(0.5 * fov)
        c = c / np.linalg.norm(c) * dist
        K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
        Ks.append(K)
        Ws.append(look_at_w2c(c))
    return np.stack(Ks).astype(np.float32), np.stack(Ws).astype(np.float32)


def raster_mesh(verts: np.ndarray, faces: np.ndarray, colors: np.ndarray, K: np.ndarray, w2c: np.ndarray,
                size: int) -> tuple[np.ndarray, np.ndarray]:
    """Tiny z-buffer triangle rasteriser with Lambert shading. -> rgba [H, W, 4] uint8, depth [H, W] (0 = bg)."""
    cam = verts @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = cam[:, :2] / z[:, None] * K[[0, 1], [0, 1]] + K[:2, 2]
    tri_uv = uv[faces]
    tri_z = z[faces]
    e1 = cam[faces[:, 1]] - cam[faces[:, 0]]
    e2 = cam[faces[:, 2]] - cam[faces[:, 0]]
    nrm = np.cross(e1, e2)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
    light = np.array([0.3, -0.5, -0.8])
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(nrm @ light, 0, 1)
    fcol = colors[faces].mean(1) * shade[:, None]
    depth = np.full(size * size, np.inf)
    col = np.zeros((size * size, 3))
    lo = np.floor(tri_uv.min(1) - 0.5).astype(int)
    hi = np.ceil(tri_uv.max(1) - 0.5).astype(int)
    lo = np.clip(lo, 0, size - 1)
    hi = np.clip(hi, 0, size - 1)
    spans = (hi - lo + 1).prod(1)
    # most triangles at 112 px are sub-pixel: splat those as their centroid, rasterise the rest
    small = spans <= 1
    cen = tri_uv[small].mean(1)
    px = np.clip(np.floor(cen).astype(int), 0, size - 1)
    idx = px[:, 1] * size + px[:, 0]
    zc = tri_z[small].mean(1)
    order = np.argsort(-zc)
    depth_s = np.full(size * size, np.inf)
    depth_s[idx[order]] = zc[order]
    col[idx[order]] = fcol[small][order]
    depth = depth_s
    for t in np.flatnonzero(~small):
        xs = np.arange(lo[t, 0], hi[t, 0] + 1) + 0.5
        ys = np.arange(lo[t, 1], hi[t, 1] + 1) + 0.5
        X, Y = np.meshgrid(xs, ys)
        a, b, c = tri_uv[t]
        den = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(den) < 1e-12:
            continue
        w0 = ((b[1] - c[1]) * (X - c[0]) + (c[0] - b[0]) * (Y - c[1])) / den
        w1 = ((c[1] - a[1]) * (X - c[0]) + (a[0] - c[0]) * (Y - c[1])) / den
        w2 = 1 - w0 - w1
        inside = (w0 >= -1e-4) & (w1 >= -1e-4) & (w2 >= -1e-4)
        if not inside.any():
            continue
        zz = (w0 * tri_z[t, 0] + w1 * tri_z[t, 1] + w2 * tri_z[t, 2])[inside]
        pix = (np.floor(Y[inside]).astype(int) * size + np.floor(X[inside]).astype(int))
        closer = zz < depth[pix]
        depth[pix[closer]] = zz[closer]
        col[pix[closer]] = fcol[t]
    mask = np.isfinite(depth)
    rgba = np.zeros((size * size, 4))
    rgba[:, :3] = np.where(mask[:, None], col, 1.0)
    rgba[:, 3] = mask
    d = np.where(mask, depth, 0.0)
    return (rgba.reshape(size, size, 4) * 255).round().astype(np.uint8), d.reshape(size, size).astype(np.float32)


def splat_points(points: np.ndarray, normals: np.ndarray, colors: np.ndarray, K: np.ndarray, w2c: np.ndarray,
                 size: int) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer splatting of dense surface samples (2x2 pixel footprint) with Lambert shading.

    `points, normals, colors [N, 3]` -> rgba [H, W, 4] uint8 (white background, alpha = coverage),
    depth [H, W] float32 (camera z of the nearest sample, 0 = background)."""
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    u = cam[:, 0] / z * K[0, 0] + K[0, 2]
    v = cam[:, 1] / z * K[1, 1] + K[1, 2]
    n_cam = normals @ w2c[:3, :3].T
    light = np.array([0.3, -0.5, -0.8])
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(n_cam @ light, 0, 1)
    col = colors * shade[:, None]
    u0 = np.floor(u - 0.5).astype(np.int64)
    v0 = np.floor(v - 0.5).astype(np.int64)
    depth = np.full(size * size, np.inf)
    pix_all, z_all, i_all = [], [], []
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            ok = (uu >= 0) & (uu < size) & (vv >= 0) & (vv < size) & (z > 0)
            pix_all.append(vv[ok] * size + uu[ok])
            z_all.append(z[ok])
            i_all.append(np.flatnonzero(ok))
    pix, zz, ii = np.concatenate(pix_all), np.concatenate(z_all), np.concatenate(i_all)
    order = np.lexsort((zz, pix))  # by pixel, nearest first
    pix, zz, ii = pix[order], zz[order], ii[order]
    first = np.ones(pix.shape[0], bool)
    first[1:] = pix[1:] != pix[:-1]
    depth[pix[first]] = zz[first]
    rgb = np.ones((size * size, 3))
    rgb[pix[first]] = col[ii[first]]
    mask = np.isfinite(depth)
    rgba = np.concatenate([rgb, mask[:, None].astype(float)], 1)
    d = np.where(mask, depth, 0.0)
    return (rgba.reshape(size, size, 4) * 255).round().astype(np.uint8), d.reshape(size, size).astype(np.float32)


def shape_views(seed: int, n_views: int, size: int, mesh_res: int = 64, n_points: int = 80_000) -> dict[str, np.ndarray]:
    cat = CATEGORIES[seed % len(CATEGORIES)]
    shape = make_shape(cat, seed)
    v, f = shape.mesh(mesh_res)
    pts, nrm = sample_mesh_surface(v, f, n_points, seed=seed)
    colors = shape.vertex_colors(pts).numpy()
    rng = np.random.default_rng(seed + 991)
    K, w2c = train_cameras(n_views, size, rng)
    rgbas, depths = [], []
    pn, nn_ = pts.numpy().astype(np.float64), nrm.numpy().astype(np.float64)
    for i in range(n_views):
        Ki = K[i].astype(np.float64)
        # zoom (principal point stays at the image centre, as VGGT's pose encoding assumes) so the object's
        # projection spans 85 % of the image from the centre outwards
        cam = pn @ w2c[i, :3, :3].T.astype(np.float64) + w2c[i, :3, 3]
        ext = np.abs(cam[:, :2] / cam[:, 2:3]).max()
        f = 0.85 * (size / 2) / ext
        Ki[0, 0] = Ki[1, 1] = f
        K[i] = Ki
        rgba, d = splat_points(pn, nn_, colors, Ki, w2c[i].astype(np.float64), size)
        rgbas.append(rgba)
        depths.append(d)
    return dict(rgba=np.stack(rgbas), depth=np.stack(depths).astype(np.float16), K=K, w2c=w2c,
                seed=np.int64(seed), category=np.int64(CATEGORIES.index(cat)))


def _save(path: Path, items: list[dict[str, np.ndarray]]) -> None:
    keys = [k for k in items[0] if k not in ("verts", "faces")]
    arrays = {k: np.stack([it[k] for it in items]) for k in keys}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--stage", choices=["geo", "views"], default="geo")
    ap.add_argument("--split", default="train")
    ap.add_argument("--start", type=int, default=0, help="offset into the split's seed range")
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--shard-size", type=int, default=20)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--out", default="runs/data")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    seeds = list(split_seeds(args.split))[args.start:args.start + args.count]
    out = Path(args.out) / args.split
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    done = 0
    for s0 in range(0, len(seeds), args.shard_size):
        chunk = seeds[s0:s0 + args.shard_size]
        path = out / f"{args.stage}_{chunk[0]:06d}.npz"
        if path.exists():
            continue
        items = []
        for seed in chunk:
            if args.stage == "geo":
                items.append(shape_geo(seed))
            else:
                items.append(shape_views(seed, args.views, args.size))
            done += 1
        _save(path, items)
        el = time.time() - t0
        print(f"{path.name}: {done} shapes in {el:.1f}s ({el / done:.2f} s/shape)", flush=True)


if __name__ == "__main__":
    main()
