"""Benchmark: hierarchical vs dense volume decoding (queries, time, Chamfer between the two meshes).

    python tools/bench_volume.py [--resolution 256] [--vae-resolution 128] [--batch-size 8000] [--no-vae]

Analytic SDFs (sphere, box, union of shapes) run at --resolution; a ShapeVAE callable (the golden tiny
VAE weights from shared/reference/golden, random tokens, field shifted by its median so that level 0 cuts
it) runs at --vae-resolution. Chamfer is the symmetric mean nearest-vertex distance (L1-style, /2).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from rpg_cli.mesh.marching import extract_mesh
from rpg_cli.mesh.volume import decode_dense, decode_hierarchical


def sphere(center, radius):
    c = torch.tensor(center)
    return lambda x: radius - (x - c).norm(dim=-1)


def box(center, half):
    c, h = torch.tensor(center), torch.tensor(half)

    def fn(x):
        q = (x - c).abs() - h
        return -(q.clamp(min=0).norm(dim=-1) + q.max(dim=-1).values.clamp(max=0))

    return fn


def union(*fns):
    def fn(x):
        out = fns[0](x)
        for f in fns[1:]:
            out = torch.maximum(out, f(x))
        return out

    return fn


def chamfer(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.numpy().astype(np.float64), b.numpy().astype(np.float64)
    return float(0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()))


def vae_field(seed: int = 0):
    from safetensors.torch import load_file

    from rpg_cli.models.hunyuan.vae import ShapeVAE

    golden = Path(__file__).resolve().parents[2] / "shared" / "reference" / "golden"
    if not golden.exists():
        golden = Path("/work/shared/reference/golden")
    cfg = json.loads((golden / "vae_tiny.json").read_text())
    vae = ShapeVAE(**cfg).eval()
    w = load_file(str(golden / "vae_tiny.safetensors"))
    vae.load_state_dict({k[8:]: v for k, v in w.items() if k.startswith("weights.")}, strict=True)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        tokens = vae.decode(torch.randn(1, cfg["num_latents"], cfg["embed_dim"], generator=gen))
    fn = vae.sdf_fn(tokens)
    probe = decode_dense(fn, 32).grid
    shift = float(probe.median())
    return lambda x: fn(x) - shift, f"ShapeVAE tiny (width {cfg['width']})"


def trained_vae_field(category: str = "chair", seed: int = 200001):
    """The shipped rpg-tiny VAE's field for a test-split corpus shape encoded from 1024 surface points."""
    from rpg_cli.corpus import make_shape
    from rpg_cli.geometry.fps import farthest_point_sample
    from rpg_cli.models.hunyuan.loader import from_pretrained
    from rpg_cli.stages.model_configs import read_shape_config

    model = from_pretrained()
    cfg = read_shape_config(str(model.folder.parent if model.folder.name.startswith("hunyuan3d") else model.folder))
    shape = make_shape(category, seed)
    pts, nrm = shape.sample_surface(cfg.pc_size, 0)
    surf = torch.cat([torch.as_tensor(pts), torch.as_tensor(nrm), torch.zeros(len(pts), 1)], 1).float()[None]
    idx = farthest_point_sample(surf[0, :, :3], cfg.num_latents)
    with torch.no_grad():
        tokens = model.vae.decode(model.vae.encode(surf, queries=surf[:, idx]))
    return model.vae.sdf_fn(tokens), f"rpg-tiny VAE, {category} {seed}", cfg.decode_band


def run(name: str, fn, r: int, batch: int, band):
    t0 = time.perf_counter()
    dense = decode_dense(fn, r, batch_size=batch)
    t1 = time.perf_counter()
    hier = decode_hierarchical(fn, r, batch_size=batch, band=band)
    t2 = time.perf_counter()
    vd, _ = extract_mesh(dense.grid)
    vh, _ = extract_mesh(hier.grid)
    sign = (dense.grid > 0) != (hier.grid > 0)
    return dict(name=name, r=r, dq=dense.num_queries, hq=hier.num_queries, dt=t1 - t0, ht=t2 - t1,
                cd=chamfer(vd, vh), sign=int(sign.sum()))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--vae-resolution", type=int, default=128)
    ap.add_argument("--batch-size", type=int, default=8000)
    ap.add_argument("--no-vae", action="store_true")
    ap.add_argument("--trained", action="store_true", help="also the shipped rpg-tiny VAE on a test-split shape")
    args = ap.parse_args()
    cases = [
        ("sphere r=0.5", sphere((0.0, 0.0, 0.0), 0.5), args.resolution, None),
        ("box 0.8x0.6x1.0", box((0.0, 0.0, 0.0), (0.4, 0.3, 0.5)), args.resolution, None),
        ("union (2 spheres + box)", union(sphere((-0.35, 0.1, 0.0), 0.45), box((0.4, -0.2, 0.1), (0.3, 0.5, 0.25)),
                                          sphere((0.2, 0.6, -0.4), 0.25)), args.resolution, None),
    ]
    if not args.no_vae:
        fn, label = vae_field()
        cases.append((label, fn, args.vae_resolution, 0.95))
    if args.trained:
        fn, label, band = trained_vae_field()
        cases.append((label, fn, args.resolution, band))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, batch {args.batch_size}")
    print(f"{'field':<28} {'R':>4} {'dense q':>10} {'hier q':>9} {'ratio':>6} {'dense s':>8} {'hier s':>7} "
          f"{'chamfer':>9} {'sign diff':>9}")
    for name, fn, r, band in cases:
        m = run(name, fn, r, args.batch_size, band)
        print(f"{m['name']:<28} {m['r']:>4} {m['dq']:>10} {m['hq']:>9} {m['dq'] / m['hq']:>5.1f}x "
              f"{m['dt']:>8.2f} {m['ht']:>7.2f} {m['cd']:>9.2e} {m['sign']:>9}")


if __name__ == "__main__":
    main()
