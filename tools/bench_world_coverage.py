"""How well does the shape world cover real shapes, and does it generalise across families?

Two figures (issue 13), both under the `rpg eval` protocol (bounding-box normalisation to [-1, 1],
scaled ICP from 4 yaw starts, Chamfer-L1 / F@0.1):

* coverage   for each object of a dataset folder (default ../shared/data/real: `render_cond/mesh.ply`),
             the smallest CD-L1 between it and a bank of `--bank` world shapes;
* generalise for `--test-seeds` test-split seeds of every family, the smallest CD-L1 to the bank
             *excluding that family*; median and 90th percentile over all queries.

Search, per query: (1) pre-filter at 2,000 points with no ICP (the bank shapes and the query are both
normalised to the cube; the CD is the minimum over the 4 yaw rotations about +Y, a rotation only —
no fitting); (2) the best `--icp-top` candidates are meshed at 64 and scored by `evaluate_meshes` at 5,000
samples (scaled ICP, 4 yaw starts); (3) the best of those, meshed at 128, is re-scored at 100,000 samples. The bank is drawn from
the train split as an explicit plan: shape i is family FAMILIES[i % F] with seed i // F (FAMILIES =
`rpg_cli.corpus.CATEGORIES` at the time the bank is built, recorded in the cache file). The bank's
point sets are cached under `--cache` (regenerable, never committed).

Usage: python tools/bench_world_coverage.py [--bank 2000] [--test-seeds 5] [--workers 2] [--json out.json]
       python tools/bench_world_coverage.py --skip-generalise          (coverage of the real objects only)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PREFILTER_POINTS = 2000
DT_RES = 40  # nodes per axis of the pre-filter's distance grids on [-DT_BOUND, DT_BOUND]^3
DT_BOUND = 1.1
ICP_SAMPLES = 5_000
FINAL_SAMPLES = 100_000


def _yaw(k: int) -> np.ndarray:
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k % 4]
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def _normalise(points: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
    """Centre the bounding box of `ref` (default: the points) and scale its longest side to 2."""
    ref = points if ref is None else ref
    lo, hi = ref.min(0), ref.max(0)
    return (points - (lo + hi) / 2) * (2.0 / float((hi - lo).max()))


def distance_grid(points: np.ndarray) -> np.ndarray:
    """Exact distance from each node of a DT_RES^3 grid on [-DT_BOUND, DT_BOUND]^3 to the nearest point: [R, R, R]
    (indexed z, y, x, as `grid_sample` reads a volume)."""
    from scipy.spatial import cKDTree

    ax = np.linspace(-DT_BOUND, DT_BOUND, DT_RES)
    z, y, x = np.meshgrid(ax, ax, ax, indexing="ij")
    nodes = np.stack([x, y, z], -1).reshape(-1, 3)
    return cKDTree(points).query(nodes, workers=1)[0].reshape(DT_RES, DT_RES, DT_RES).astype(np.float32)


def _lookup(grids, points):
    """Trilinear distance lookup: grids [B, R, R, R] (torch), points [B, N, 3] -> [B, N]."""
    import torch

    g = (points / DT_BOUND)[:, None, None]  # [B, 1, 1, N, 3], xyz in [-1, 1]
    out = torch.nn.functional.grid_sample(grids[:, None], g, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, 0, 0, 0]


def _world_mesh(family: str, seed: int, resolution: int):
    import torch

    from rpg_cli.corpus import make_shape

    torch.set_num_threads(1)
    v, f = make_shape(family, seed).mesh(resolution)
    return v.numpy().astype(np.float64), f.numpy()


def _bank_item(args: tuple[str, int]) -> np.ndarray:
    from rpg_cli.metrics.sampling import sample_surface

    family, seed = args
    v, f = _world_mesh(family, seed, 64)
    pts, _ = sample_surface(v, f, PREFILTER_POINTS, seed=0)
    pts = _normalise(pts, v).astype(np.float32)
    return pts, distance_grid(pts)


def build_bank(n: int, workers: int, cache: Path, families: list[str]) -> tuple[list[tuple[str, int]], np.ndarray, np.ndarray]:
    from rpg_cli.corpus import split_seeds

    first = split_seeds("train").start
    plan = [(families[i % len(families)], first + i // len(families)) for i in range(n)]
    tag = hashlib.sha256(json.dumps(plan).encode()).hexdigest()[:12]
    path = cache / f"bank_{n}_{tag}.npz"
    if path.exists():
        z = np.load(path)
        return plan, z["points"], z["grids"].astype(np.float32)
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(workers) as pool:
        items = pool.map(_bank_item, plan, chunksize=8)
    pts = np.stack([it[0] for it in items])
    grids = np.stack([it[1] for it in items])
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, points=pts, grids=grids.astype(np.float16), families=np.array([p[0] for p in plan]),
             seeds=np.array([p[1] for p in plan]))
    tmp.replace(path)
    print(f"bank: {n} shapes in {time.perf_counter() - t0:.0f} s -> {path}", file=sys.stderr)
    return plan, pts, grids


def prefilter(query: np.ndarray, bank_points, bank_grids, chunk: int = 250) -> np.ndarray:
    """CD-L1 at the pre-filter's points, min over 4 yaw rotations (no ICP): [len(bank)].

    Distances are read from each point set's distance grid (trilinear, node spacing 0.056): an
    approximation good enough to rank candidates; the candidates are then scored exactly."""
    import torch

    rots = torch.from_numpy(np.stack([query @ _yaw(k).T for k in range(4)]).astype(np.float32))  # [4, N, 3]
    rgrids = torch.from_numpy(np.stack([distance_grid(r.numpy()) for r in rots]))  # [4, R, R, R]
    n = len(bank_points)
    out = torch.empty(4, n)
    for i in range(0, n, chunk):
        bp, bg = bank_points[i:i + chunk], bank_grids[i:i + chunk]
        b = bp.shape[0]
        q_to_b = _lookup(bg, rots.reshape(1, -1, 3).expand(b, -1, -1)).reshape(b, 4, -1).mean(-1)  # [b, 4]
        b_to_q = torch.stack([_lookup(rgrids[k:k + 1].expand(b, -1, -1, -1), bp).mean(-1) for k in range(4)], 1)
        out[:, i:i + b] = (0.5 * (q_to_b + b_to_q)).T
    return out.min(0).values.numpy()


def _score(args) -> dict:
    """ICP-score the candidates of one query; the best re-scored at 100k samples."""
    from rpg_cli.metrics.evaluate import evaluate_meshes

    name, (qv, qf), candidates = args
    best = None
    for family, seed, pre in candidates:
        r = evaluate_meshes(_world_mesh(family, seed, 64), (qv, qf), samples=ICP_SAMPLES)
        if best is None or r.chamfer_l1 < best[2]:
            best = (family, seed, r.chamfer_l1)
    family, seed, _ = best
    final = evaluate_meshes(_world_mesh(family, seed, 128), (qv, qf), samples=FINAL_SAMPLES)
    return {"query": name, "nearest": f"{family}:{seed}", "cd_l1": final.chamfer_l1, "f_score": final.fscore}


def search(queries, plan, bank_points, bank_grids, top: int, workers: int, exclude_own: bool) -> list[dict]:
    jobs = []
    for name, family, mesh, pts in queries:
        d = prefilter(pts, bank_points, bank_grids)
        if exclude_own:
            d = np.where(np.array([p[0] == family for p in plan]), np.inf, d)
        idx = np.argsort(d)[:top]
        jobs.append((name, mesh, [(plan[i][0], plan[i][1], float(d[i])) for i in idx]))
    with mp.get_context("spawn").Pool(workers) as pool:
        return pool.map(_score, jobs, chunksize=1)


def _real_queries(folder: Path):
    from rpg_cli.io.mesh import load_mesh
    from rpg_cli.metrics.sampling import sample_surface

    out = []
    for obj in sorted(p for p in folder.iterdir() if (p / "render_cond" / "mesh.ply").exists()):
        v, f = load_mesh(obj / "render_cond" / "mesh.ply")
        v, f = np.asarray(v, np.float64), np.asarray(f)
        pts, _ = sample_surface(v, f, PREFILTER_POINTS, seed=0)
        out.append((obj.name, None, (v, f), _normalise(pts, v)))
    return out


def _test_queries(families: list[str], n: int):
    from rpg_cli.corpus import split_seeds
    from rpg_cli.metrics.sampling import sample_surface

    out = []
    for fam in families:
        for seed in list(split_seeds("test"))[:n]:
            v, f = _world_mesh(fam, seed, 96)
            pts, _ = sample_surface(v, f, PREFILTER_POINTS, seed=0)
            out.append((f"{fam}:{seed}", fam, (v, f), _normalise(pts, v)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bank", type=int, default=2000)
    ap.add_argument("--real", type=Path, default=ROOT.parent / "shared" / "data" / "real")
    ap.add_argument("--test-seeds", type=int, default=5)
    ap.add_argument("--families", default="", help="comma list for the generalisation queries (default: all)")
    ap.add_argument("--bank-families", default="", help="comma list, or 'legacy' (default: every family)")
    ap.add_argument("--icp-top", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=ROOT / "runs" / "coverage")
    ap.add_argument("--skip-generalise", action="store_true")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    import torch

    from rpg_cli.corpus import CATEGORIES, LEGACY_CATEGORIES

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    bank_families = (list(LEGACY_CATEGORIES) if a.bank_families == "legacy"
                     else [f for f in a.bank_families.split(",") if f] or list(CATEGORIES))
    plan, bank_pts, bank_grids = build_bank(a.bank, a.workers, a.cache, bank_families)
    bank_pts, bank_grids = torch.from_numpy(bank_pts), torch.from_numpy(bank_grids)
    report: dict = {"bank": a.bank, "families": len(set(p[0] for p in plan)), "protocol": __doc__.split("\n\n")[2]}
    cov = search(_real_queries(a.real), plan, bank_pts, bank_grids, a.icp_top, a.workers, exclude_own=False)
    report["coverage"] = cov
    print("coverage of real objects (smallest CD-L1 to the bank, rpg eval protocol):")
    for r in cov:
        print(f"  {r['query']:10s} CD {r['cd_l1']:.4f}  F@0.1 {r['f_score']:.3f}  nearest {r['nearest']}")
    if not a.skip_generalise:
        fams = [f for f in a.families.split(",") if f] or bank_families
        gen = search(_test_queries(fams, a.test_seeds), plan, bank_pts, bank_grids, a.icp_top, a.workers, exclude_own=True)
        cds = np.array([r["cd_l1"] for r in gen])
        per_family: dict[str, list[float]] = {}
        for r in gen:
            per_family.setdefault(r["query"].split(":")[0], []).append(r["cd_l1"])
        report["generalise"] = {"median": float(np.median(cds)), "p90": float(np.percentile(cds, 90)),
                                "per_family_median": {k: float(np.median(v)) for k, v in per_family.items()},
                                "queries": gen}
        print(f"generalisation across families ({len(gen)} test shapes, bank without the query's family):")
        print(f"  median CD {np.median(cds):.4f}, 90th percentile {np.percentile(cds, 90):.4f}")
        worst = sorted(per_family.items(), key=lambda kv: -np.median(kv[1]))[:8]
        print("  hardest families (median): " + ", ".join(f"{k} {np.median(v):.3f}" for k, v in worst))
    report["seconds"] = time.perf_counter() - t0
    print(f"{report['seconds']:.0f} s")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
