"""How well `--candidates` chooses: every candidate of a finished `rpg bench` run meshed and scored against GT.

For each row of the bench run(s) that drew several candidates (`--candidates N`), the denoise artifact holds all N
samples; each is meshed as the extract stage meshes the chosen one (`latents_to_mesh`: turned, clipped to the hull,
hierarchical) and evaluated as the bench evaluates (`evaluate_meshes`, scaled ICP), so the table shows what the
silhouette score (the extract meta's `candidate_iou`) leaves on the table:

- `chosen`: the candidate the stage took (its F is the bench's, up to the grid and the sample count here);
- `oracle`: the best of the N by the GT (the ceiling of any score);
- `mean`: a candidate at random;
- `first k`: choosing by the silhouette score among the first k candidates (seeds S..S+k-1), k = 1..N, the curve
  that says what more candidates would buy;
- the per-object rank correlation between the silhouette score and F (does the score order the samples?).

    python tools/bench_candidates.py runs/bench/t100_c6_0,runs/bench/t100_c6_1 --shard 0/2 -o runs/cands_0.jsonl
    python tools/bench_candidates.py --report runs/cands_0.jsonl,runs/cands_1.jsonl

The rows go to a JSONL file one object at a time (a rerun skips the objects already there)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def _rows(bench_dirs: list[Path], min_candidates: int = 2) -> list[tuple[Path, dict]]:
    """The finished rows (status ok) of bench output folders that drew at least `min_candidates` samples."""
    out = []
    for d in bench_dirs:
        for line in (d / "rows.jsonl").read_text().splitlines():
            r = json.loads(line)
            if r.get("status") == "ok" and int(r["params"].get("candidates") or 1) >= min_candidates:
                out.append((d, r))
    return out


def _artifact(work: Path, index: int, stage: str, key: str) -> Path:
    hits = sorted(work.glob(f"{index:02d}_{stage}.{key}*.npz"))
    if not hits:
        raise FileNotFoundError(f"{work}: no {index:02d}_{stage}.{key}*.npz")
    return hits[0]


def _gt_mesh(row: dict, data_roots: list[Path]) -> Path:
    for root in data_roots:
        for p in (root / row["object"] / "render_cond" / "mesh.ply", root / row["object"] / "mesh.ply"):
            if p.exists():
                return p
    raise FileNotFoundError(f"no mesh.ply for {row['object']} under {', '.join(map(str, data_roots))}")


def score_object(ctx, bench_dir: Path, row: dict, gt_mesh: Path, resolution: int, samples: int) -> dict:
    """One bench row -> its candidates' silhouette scores and GT metrics."""
    import torch

    from rpg_cli.cache import read_artifact
    from rpg_cli.io.mesh import load_mesh
    from rpg_cli.mesh.marching import EmptySurfaceError
    from rpg_cli.metrics.evaluate import evaluate_meshes
    from rpg_cli.stages.extract import latents_to_mesh

    work = bench_dir / "work" / row["object"]
    st = row["stages"]
    ext = read_artifact(_artifact(work, 7, "extract", st["extract"]["key"]))
    den = read_artifact(_artifact(work, 6, "denoise", st["denoise"]["key"]))
    params = dict(ext.header["params"])
    params["octree_resolution"] = int(resolution)
    hull = None
    if params.get("hull_clip"):
        seg = read_artifact(_artifact(work, 0, "segment", st["segment"]["key"]))
        rec = read_artifact(_artifact(work, 1, "reconstruct", st["reconstruct"]["key"]))
        hull = (np.asarray(seg["recon_masks"]), np.asarray(rec["w2c"]), np.asarray(rec["intrinsics"]))
    z = torch.from_numpy(np.asarray(den["z_data"], np.float32))
    gv, gf = load_mesh(gt_mesh)
    fs, cds = [], []
    for zi in z:
        try:
            v, f, _, _ = latents_to_mesh(ctx, zi, params, hull=hull)
            res = evaluate_meshes((v.numpy().astype(np.float64), f.numpy()), (gv, gf), samples=samples,
                                  threshold=float(row["params"]["threshold"]), align=True, seed=0, yaw_starts=4)
            fs.append(float(res.fscore))
            cds.append(float(res.chamfer_l1))
        except (EmptySurfaceError, ValueError):
            fs.append(0.0)
            cds.append(float("nan"))
    meta = ext.header["meta"]
    return {"object": row["object"], "bench": str(bench_dir), "bench_fscore": row["fscore"],
            "chosen": int(meta["candidate"]), "iou": [float(x) for x in meta["candidate_iou"]],
            "fscore": fs, "chamfer_l1": cds, "resolution": int(resolution), "samples": int(samples)}


def read_records(paths: str) -> list[dict]:
    """The records of comma-separated JSONL files, in order (blank lines skipped)."""
    return [json.loads(x) for p in paths.split(",") for x in Path(p).read_text().splitlines() if x.strip()]


def _spearman(a, b) -> float:
    from scipy.stats import spearmanr

    if len(set(a)) < 2 or len(set(b)) < 2:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def report(records: list[dict]) -> dict:
    """The summary of `score_object` records (see the module docstring)."""
    F = np.array([r["fscore"] for r in records])
    iou = np.array([r["iou"] for r in records])
    n = F.shape[1]
    chosen = F[np.arange(len(F)), [r["chosen"] for r in records]]
    first_k = []
    for k in range(1, n + 1):
        pick = np.argmax(iou[:, :k], axis=1)  # the first of equals, as the stage picks
        first_k.append(float(F[np.arange(len(F)), pick].mean()))
    rho = [_spearman(list(i), list(f)) for i, f in zip(iou, F)]
    rho = [x for x in rho if np.isfinite(x)]
    return {"objects": len(records), "candidates": n,
            "bench_fscore": float(np.mean([r["bench_fscore"] for r in records])),
            "chosen": float(chosen.mean()), "oracle": float(F.max(axis=1).mean()), "mean": float(F.mean()),
            "worst": float(F.min(axis=1).mean()), "first_k": first_k,
            "oracle_first_k": [float(F[:, :k].max(axis=1).mean()) for k in range(1, n + 1)],
            "chosen_is_best": int((chosen >= F.max(axis=1) - 1e-9).sum()),
            "spearman_iou_f_mean": float(np.mean(rho)) if rho else float("nan"),
            "at_0.85": {"chosen": int((chosen >= 0.85).sum()), "oracle": int((F.max(axis=1) >= 0.85).sum())}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bench", nargs="?", help="bench output folder(s), comma-separated")
    ap.add_argument("-o", "--out", type=Path, help="JSONL file of per-object records (appended, resumable)")
    ap.add_argument("--data", default="runs/recon_test,examples,../shared/data/real",
                    help="folders holding <object>/mesh.ply, comma-separated")
    ap.add_argument("--resolution", type=int, default=128, help="grid the candidates are meshed on (bench: 256)")
    ap.add_argument("--samples", type=int, default=30000, help="surface samples of the evaluation (bench: 100000)")
    ap.add_argument("--shard", default="0/1", help="i/n: every n-th object from the i-th")
    ap.add_argument("--report", help="JSONL file(s), comma-separated: print the summary and exit")
    a = ap.parse_args(argv)
    if a.report:
        print(json.dumps(report(read_records(a.report)), indent=1))
        return 0
    if not a.bench or not a.out:
        ap.error("bench folder(s) and -o are required unless --report")
    from rpg_cli.stages.common import StageContext

    i, n = (int(x) for x in a.shard.split("/"))
    rows = _rows([Path(p) for p in a.bench.split(",")])
    rows = sorted(rows, key=lambda dr: dr[1]["object"])[i::n]
    done = set()
    if a.out.exists():
        done = {json.loads(x)["object"] for x in a.out.read_text().splitlines() if x.strip()}
    ctx = StageContext(params=SimpleNamespace(weights=None, recon_weights=None, dtype="auto", recon_kind=None))
    roots = [Path(p) for p in a.data.split(",")]
    for d, r in rows:
        if r["object"] in done:
            continue
        t0 = time.perf_counter()
        rec = score_object(ctx, d, r, _gt_mesh(r, roots), a.resolution, a.samples)
        with a.out.open("a") as fh:
            fh.write(json.dumps(rec) + "\n")
        print(f"{r['object']}: chosen {rec['chosen']} F {rec['fscore'][rec['chosen']]:.3f} "
              f"(bench {r['fscore']:.3f}), best {max(rec['fscore']):.3f}, {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
