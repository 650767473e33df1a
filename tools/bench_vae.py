"""The shape model's ceiling: a ShapeVAE encoding COMPLETE clouds, decoded and scored against GT.

Groups (issue 14):
  test    `--test N` test-split shapes across all families (item i: family CATEGORIES[i % F], seed
          200000 + i // F);
  solids  cube of half-size 1; slab 2 x 0.24 x 1.4; sphere r = 1; cylinder r = 0.6, h = 2; torus R = 0.7, r = 0.24
          (exact SDFs, meshed by marching cubes at 256);
  real    each object of `--real` (its `render_cond/mesh.ply`, x2 into the canonical cube).
Each shape: `pc_size` area-uniform surface samples with normals, all `num_latents` FPS queries from index 0,
posterior mean, decoded hierarchically at `--resolution` (the band of the model's `rpg.decode_band`),
marching cubes, scored like `rpg eval --no-align` (100k samples: CD-L1, F@0.1). The first `--dense-check`
test shapes are also decoded densely: the query ratio dense / hierarchical (median over all test shapes:
the hierarchical count needs no dense run, (R+1)^3 is the dense count) and |CD(hier) - CD(dense)|.

Usage: python tools/bench_vae.py [--weights DIR | --export runs/vae_v2-m/best.pt] [--test 100]
                                 [--resolution 256] [--dense-check 5] [--workers 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
SOLIDS = ("cube", "slab", "sphere", "cylinder", "torus")
_MODEL: dict = {}


def load_vae(weights: str | None, export: str | None):
    """-> (ShapeVAE in eval mode, decode band)."""
    if export:
        from rpg_cli.models.hunyuan.vae import ShapeVAE

        x = torch.load(export, weights_only=False, map_location="cpu")
        vae = ShapeVAE(**x["params"])
        vae.load_state_dict(x["state_dict"])
        return vae.eval(), float(x.get("meta", {}).get("decode_band", 0.95))
    from rpg_cli.models.hunyuan.loader import from_pretrained
    from rpg_cli.stages.model_configs import read_shape_config

    folder = weights or str(ROOT / "src" / "rpg_cli" / "weights" / "rpg-tiny")
    model = from_pretrained(folder)
    return model.vae.eval(), read_shape_config(folder).decode_band


def band_arg(text: str) -> float | str:
    """`--band`: a number in the field's units, or 'none'."""
    return "none" if text.lower() == "none" else float(text)


def solid_mesh(name: str):
    from rpg_cli.corpus import sdf as S
    from rpg_cli.corpus.shapes import marching_cubes, sample_grid

    fn = {"cube": S.box([1.0, 1.0, 1.0]), "slab": S.box([1.0, 0.12, 0.7]), "sphere": S.sphere(1.0),
          "cylinder": S.cylinder(0.6, 1.0), "torus": S.torus(0.7, 0.24)}[name]
    lo, hi = torch.full((3,), -1.02), torch.full((3,), 1.02)
    v, f = marching_cubes(sample_grid(fn, lo, hi, 256), lo, hi)
    return v.astype(np.float64), f


def query_mesh(group: str, name: str):
    if group == "solids":
        return solid_mesh(name)
    if group == "real":
        from rpg_cli.io.mesh import load_mesh

        v, f = load_mesh(Path(name) / "render_cond" / "mesh.ply")
        return np.asarray(v, np.float64) * 2.0, np.asarray(f)
    from rpg_cli.corpus import make_shape

    family, seed = name.split(":")
    v, f = make_shape(family, int(seed)).mesh(128)
    return v.numpy().astype(np.float64), f.numpy()


def _one(job) -> dict:
    from rpg_cli.geometry.fps import farthest_point_sample
    from rpg_cli.mesh.marching import extract_mesh
    from rpg_cli.mesh.volume import decode_dense, decode_hierarchical
    from rpg_cli.metrics.evaluate import evaluate_meshes
    from rpg_cli.corpus import sample_mesh_surface

    group, name, a, dense = job
    torch.set_num_threads(1)
    if "vae" not in _MODEL:
        _MODEL["vae"], _MODEL["band"] = load_vae(a["weights"], a["export"])
    vae, band = _MODEL["vae"], (_MODEL["band"] if a["band"] is None else None if a["band"] == "none" else a["band"])
    v, f = query_mesh(group, name)
    pts, nrm = sample_mesh_surface(torch.as_tensor(v, dtype=torch.float32), torch.as_tensor(f, dtype=torch.long),
                                   vae.config.pc_size, seed=0)
    rows = torch.cat([pts, nrm, torch.zeros(pts.shape[0], 1)], 1)[None]
    q = rows[:, farthest_point_sample(pts, vae.config.num_latents, start=0)]
    t0 = time.perf_counter()
    with torch.no_grad():
        tokens = vae.decode(vae.encode(rows, q))
        fn = vae.sdf_fn(tokens)
        vol = decode_hierarchical(fn, a["resolution"], bounds=1.01, band=band)
    secs = time.perf_counter() - t0
    out = {"group": group, "name": Path(name).name if group == "real" else name, "queries": vol.num_queries,
           "ratio": (a["resolution"] + 1) ** 3 / vol.num_queries, "decode_s": round(secs, 2)}
    try:
        mv, mf = extract_mesh(vol.grid, bounds=1.01)
        r = evaluate_meshes((mv.numpy(), mf.numpy()), (v, f), samples=100_000, align=False)
        out.update(cd=r.chamfer_l1, f=r.fscore)
    except Exception as e:  # an empty field is a result, not a crash of the benchmark
        out.update(cd=float("nan"), f=0.0, error=str(e).splitlines()[0])
    if dense:
        with torch.no_grad():
            dvol = decode_dense(fn, a["resolution"], bounds=1.01)
        dv, df = extract_mesh(dvol.grid, bounds=1.01)
        out["cd_dense"] = evaluate_meshes((dv.numpy(), df.numpy()), (v, f), samples=100_000, align=False).chamfer_l1
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=None, help="a Hunyuan3D-2.1-layout folder (default: shipped rpg-tiny)")
    ap.add_argument("--export", default=None, help="a tools/train_vae_v2.py export (.pt) instead")
    ap.add_argument("--test", type=int, default=100)
    ap.add_argument("--families", default="", help="comma list for the test group (default: all)")
    ap.add_argument("--real", type=Path, default=ROOT.parent / "shared" / "data" / "real")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--band", type=band_arg, default=None,
                    help="override the decode band ('none': the sign-change test alone)")
    ap.add_argument("--dense-check", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--groups", default="test,solids,real", help="comma list of the groups to run")
    a = ap.parse_args()
    from rpg_cli.corpus import CATEGORIES, split_seeds

    fams = [f for f in a.families.split(",") if f] or list(CATEGORIES)
    t0 = split_seeds("test").start
    args = {"weights": a.weights, "export": a.export, "resolution": a.resolution, "band": a.band}
    jobs = [("test", f"{fams[i % len(fams)]}:{t0 + i // len(fams)}", args, i < a.dense_check) for i in range(a.test)]
    jobs += [("solids", s, args, False) for s in SOLIDS]
    jobs += [("real", str(p), args, False) for p in sorted(a.real.iterdir()) if (p / "render_cond").is_dir()] \
        if "real" in a.groups else []
    jobs = [j for j in jobs if j[0] in a.groups.split(",")]
    start = time.perf_counter()
    with mp.get_context("spawn").Pool(a.workers) as pool:
        rows = pool.map(_one, jobs, chunksize=1)
    report: dict = {"model": a.export or a.weights or "rpg-tiny (shipped)", "resolution": a.resolution,
                    "band": a.band, "rows": rows}
    for g in ("test", "solids", "real"):
        rs = [r for r in rows if r["group"] == g]
        if not rs:
            continue
        cds = np.array([r["cd"] for r in rs])
        report[g] = {"mean_cd": float(np.nanmean(cds)), "max_cd": float(np.nanmax(cds)),
                     "mean_f": float(np.mean([r["f"] for r in rs])), "n": len(rs)}
        print(f"{g:6s} n={len(rs):3d}  mean CD-L1 {np.nanmean(cds):.4f}  max {np.nanmax(cds):.4f}  "
              f"mean F@0.1 {report[g]['mean_f']:.3f}")
        if g != "test":
            for r in rs:
                print(f"    {r['name']:10s} CD {r['cd']:.4f}  F {r['f']:.3f}")
    test = [r for r in rows if r["group"] == "test"]
    if test:
        fam_cd: dict[str, list[float]] = {}
        for r in test:
            fam_cd.setdefault(r["name"].split(":")[0], []).append(r["cd"])
        worst = sorted(fam_cd.items(), key=lambda kv: -np.nanmean(kv[1]))[:8]
        print("  worst families: " + ", ".join(f"{k} {np.nanmean(v):.3f}" for k, v in worst))
        ratios = [r["ratio"] for r in test]
        report["hierarchical"] = {"median_ratio": float(np.median(ratios))}
        dense = [r for r in test if "cd_dense" in r]
        if dense:
            diffs = [abs(r["cd"] - r["cd_dense"]) for r in dense]
            report["hierarchical"]["max_abs_dcd"] = float(max(diffs))
        print(f"hierarchical decoding at R={a.resolution}: median {np.median(ratios):.1f}x fewer queries than dense"
              + (f"; |CD(hier) - CD(dense)| max {max(diffs):.2e} over {len(dense)} shapes" if dense else ""))
    report["seconds"] = round(time.perf_counter() - start, 1)
    print(f"{report['seconds']:.0f} s")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    sys.exit(main())
