"""Sweep the shape world: every family × N seeds built, meshed and checked; a table, JSON, exit 1 on failure.

    python tools/sweep_corpus.py [--families fish,chair] [--seeds 20] [--split test] [--resolution 96]
                                 [--workers 2] [--json runs/sweep.json]

Per shape (family, seed), seeds taken from the start of the split's range:
- watertight: the marching-cubes mesh at --resolution is closed (trimesh) with positive volume;
- surface: every mesh vertex lies on the SDF's zero level set within one grid spacing;
- bounds: the mesh's longest side spans ±0.9999 and its box is centred, within one grid spacing plus
  one cell of the 64³ grid `build_shape` normalises with (marching cubes cuts sharp tips by up to a cell);
- sign: at 2,000 area-uniform surface samples the SDF gradient points inwards (against the outward
  mesh normal) for > 95 %, and 0.006 inwards is inside / outwards is outside for > 80 % (as
  tests/test_corpus.py); a far point is outside;
- not degenerate: volume ≥ --min-volume, and thickness: marching inwards along −normal from each
  sample (steps of 0.0025), the depth at which the ray leaves the solid again; at most --thin-frac of
  the samples may be thinner than --min-thickness (sharp edges and tips make a few thin samples);
- seconds: make_shape (the normalisation meshes at 64) and mesh at --resolution, each timed.

The 14 legacy families are frozen (byte-identical shapes), and some of their seeds have sub-0.03
sheets that alias at some resolutions; their failures are listed as KNOWN and do not set the exit
status unless --strict-legacy. Two worker processes by default, one torch thread each (2 cores).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import torch

GRID_BOUND = 1.02
NORM_CELL = 2 * GRID_BOUND * 1.04 / 64  # a cell of build_shape's 64³ grid (raw box padded by 2 % a side), canonical
THICK_STEP = 0.0025
THICK_MAX = 0.1


def _thickness(s, p: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Depth along −n at which each ray from the surface sample p leaves the solid ([N]; THICK_MAX if not
    within THICK_MAX). The ray first has to enter (the sample may sit a little outside the true surface)."""
    ts = torch.arange(1, int(THICK_MAX / THICK_STEP) + 1, dtype=torch.float32) * THICK_STEP
    q = p[:, None, :] - ts[None, :, None] * n[:, None, :]  # [N, T, 3]
    inside = (s.sdf(q.reshape(-1, 3)) > 0).reshape(p.shape[0], -1)
    entered = torch.cumsum(inside.int(), dim=1) > 0
    left = entered & ~inside
    first = torch.where(left.any(1), left.int().argmax(1), torch.full((p.shape[0],), len(ts) - 1))
    depth = ts[first]
    return torch.where(left.any(1), depth, torch.full_like(depth, THICK_MAX))


def check_one(family: str, seed: int, res: int, min_thickness: float, thin_frac: float,
              min_volume: float) -> dict:
    """Build, mesh and check one shape; returns a JSON-able record (`fail`: list of reasons)."""
    import trimesh

    from rpg_cli.corpus import HALF_EXTENT, make_shape, sample_mesh_surface

    rec: dict = {"family": family, "seed": seed, "fail": []}
    try:
        t0 = time.perf_counter()
        s = make_shape(family, seed)
        t1 = time.perf_counter()
        v, f = s.mesh(res)
        t2 = time.perf_counter()
    except Exception as e:  # a builder that crashes is a failure to report, not a crash of the sweep
        rec["fail"].append(f"error: {type(e).__name__}: {e}")
        return rec
    h = 2 * GRID_BOUND / res
    rec.update(build_s=round(t1 - t0, 4), mesh_s=round(t2 - t1, 4), parts=len(s.parts), scale=round(float(s.scale), 4),
               faces=int(f.shape[0]), glass=list(s.glass_parts))
    m = trimesh.Trimesh(v.numpy(), f.numpy(), process=False)
    vol = float(m.volume) if m.is_watertight else float("nan")
    rec.update(watertight=bool(m.is_watertight), volume=round(vol, 5))
    if not m.is_watertight:
        rec["fail"].append("not watertight")
    elif not vol >= min_volume:
        rec["fail"].append(f"volume {vol:.4g} < {min_volume}")
    surf = float(s.sdf(v).abs().max())
    rec["surface_err"] = round(surf, 5)
    if surf >= h:
        rec["fail"].append(f"|sdf| at vertices {surf:.4f} >= {h:.4f}")
    lo, hi = v.min(0).values, v.max(0).values
    side, off = float((hi - lo).max()), float(((lo + hi) / 2).abs().max())
    rec.update(side=round(side, 4), center_off=round(off, 4))
    if abs(side - 2 * HALF_EXTENT) >= h + NORM_CELL or off >= h + NORM_CELL:
        rec["fail"].append(f"bounds: longest side {side:.4f}, centre offset {off:.4f}")
    p, n = sample_mesh_surface(v, f, 2000, seed=1)
    e = torch.eye(3) * 1e-3
    g = torch.stack([(s.sdf(p + e[k]) - s.sdf(p - e[k])) / 2e-3 for k in range(3)], -1)
    grad_ok = float(((g * n).sum(-1) < 0).float().mean())
    ins = float((s.sdf(p - 0.006 * n) > 0).float().mean())
    out = float((s.sdf(p + 0.006 * n) < 0).float().mean())
    far = float(s.sdf(torch.tensor([[1.5, 1.5, 1.5]]))[0])
    rec.update(grad_ok=round(grad_ok, 4), inside_ok=round(ins, 4), outside_ok=round(out, 4))
    if grad_ok <= 0.95 or ins <= 0.8 or out <= 0.8 or far >= 0:
        rec["fail"].append(f"sign: gradient {grad_ok:.3f}, inside {ins:.3f}, outside {out:.3f}, far {far:.3f}")
    th = _thickness(s, p, n)
    thin = float((th < min_thickness).float().mean())
    rec.update(thick_p1=round(float(th.quantile(0.01)), 4), thin_frac=round(thin, 4))
    if thin > thin_frac:
        rec["fail"].append(f"thin: {100 * thin:.1f}% of samples thinner than {min_thickness}")
    return rec


def _init_worker() -> None:
    torch.set_num_threads(1)


def _run(args: tuple) -> dict:
    return check_one(*args)


def summarise(records: list[dict]) -> list[dict]:
    """One row per family, in the order first seen."""
    rows: dict[str, dict] = {}
    for r in records:
        row = rows.setdefault(r["family"], {"family": r["family"], "n": 0, "fail": 0, "build": [], "mesh": [],
                                            "thick_p1": [], "parts": set(), "scale": []})
        row["n"] += 1
        row["fail"] += bool(r["fail"])
        if "build_s" in r:
            row["build"].append(r["build_s"])
            row["mesh"].append(r["mesh_s"])
            row["parts"].add(r["parts"])
            row["scale"].append(r["scale"])
        if "thick_p1" in r:
            row["thick_p1"].append(r["thick_p1"])
    out = []
    for row in rows.values():
        b, m = row.pop("build"), row.pop("mesh")
        t, sc, pc = row.pop("thick_p1"), row.pop("scale"), row.pop("parts")
        row.update(build_mean=_mean(b), build_max=max(b, default=math.nan), mesh_mean=_mean(m),
                   mesh_max=max(m, default=math.nan), thick_p1_min=min(t, default=math.nan),
                   scale_min=min(sc, default=math.nan), parts_min=min(pc, default=0), parts_max=max(pc, default=0))
        out.append(row)
    return out


def _mean(x: list[float]) -> float:
    return sum(x) / len(x) if x else math.nan


def main(argv: list[str] | None = None) -> int:
    from rpg_cli.corpus import CATEGORIES, LEGACY_CATEGORIES, split_seeds

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--families", default="", help="comma-separated families (default: every family)")
    ap.add_argument("--seeds", type=int, default=20, help="seeds per family, from the start of --split")
    ap.add_argument("--split", default="test", help="train, val or test")
    ap.add_argument("--resolution", type=int, default=96, help="marching-cubes cells per axis")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--min-thickness", type=float, default=0.02)
    ap.add_argument("--thin-frac", type=float, default=0.03, help="allowed fraction of samples below --min-thickness")
    ap.add_argument("--min-volume", type=float, default=1e-3)
    ap.add_argument("--strict-legacy", action="store_true", help="count failures of the 14 frozen legacy families")
    ap.add_argument("--json", type=Path, default=None, help="write every record and the summary here")
    a = ap.parse_args(argv)
    fams = [x for x in a.families.split(",") if x] or list(CATEGORIES)
    unknown = [x for x in fams if x not in CATEGORIES]
    if unknown:
        print(f"--families: unknown {', '.join(unknown)}", file=sys.stderr)
        return 2
    seeds = list(split_seeds(a.split))[: a.seeds]
    tasks = [(fam, s, a.resolution, a.min_thickness, a.thin_frac, a.min_volume) for fam in fams for s in seeds]
    t0 = time.perf_counter()
    if a.workers > 1:
        with mp.get_context("spawn").Pool(a.workers, initializer=_init_worker) as pool:
            records = list(pool.imap(_run, tasks, chunksize=1))
    else:
        _init_worker()
        records = [_run(t) for t in tasks]
    wall = time.perf_counter() - t0
    rows = summarise(records)
    print(f"{'family':<16}{'n':>4}{'fail':>5}{'parts':>7}{'build s':>9}{'max':>7}{'mesh s':>8}{'max':>7}"
          f"{'thick p1':>10}{'scale':>7}")
    for r in rows:
        print(f"{r['family']:<16}{r['n']:>4}{r['fail']:>5}{r['parts_min']:>4}-{r['parts_max']:<2}"
              f"{r['build_mean']:>9.3f}{r['build_max']:>7.3f}{r['mesh_mean']:>8.3f}{r['mesh_max']:>7.3f}"
              f"{r['thick_p1_min']:>10.4f}{r['scale_min']:>7.3f}")
    bad = [r for r in records if r["fail"]]
    known = [] if a.strict_legacy else [r for r in bad if r["family"] in LEGACY_CATEGORIES]
    for r in bad:
        tag = "KNOWN" if r in known else "FAIL"
        print(f"{tag} {r['family']}:{r['seed']}: {'; '.join(r['fail'])}")
    print(f"{len(records)} shapes, {len(bad) - len(known)} failed, {len(known)} known legacy failures, "
          f"{wall:.1f} s wall with {a.workers} workers (mesh at {a.resolution})")
    if a.json is not None:
        from rpg_cli.cache import atomic_write_bytes

        a.json.parent.mkdir(parents=True, exist_ok=True)
        doc = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
               "summary": rows, "records": records, "wall_s": round(wall, 2)}
        atomic_write_bytes(a.json, json.dumps(_finite(doc), indent=1).encode())
    return 1 if len(bad) > len(known) else 0


def _finite(x):
    """The document with NaN floats as null (strict JSON)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and math.isnan(x):
        return None
    return x


if __name__ == "__main__":
    sys.exit(main())
