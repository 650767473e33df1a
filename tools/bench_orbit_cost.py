"""Why are the silhouette cameras wrong? The search, or the objective?

`--mask-refine hull` takes its cameras from `solve_orbit_poses`: the orbit cameras of least silhouette coherence
cost (plus its elevation prior). Where they are far from the truth, either the search missed a better minimum
(the true cameras cost less than the solution: more or better hypotheses would find them) or the objective is
ambiguous (the true cameras cost as much or more: no search can tell them apart from the masks alone).

For every `<object>/render_cond/` of a dataset folder, the pipeline runs up to `reconstruct` on `--views` with
`--mask-refine hull`; on the same problem as the solver's (the reconstruct stage's masks, boundary pixels and
framing), `camera_coherence_cost` scores the solution's cameras and the dataset's (transforms.json, mapped to the
canonical frame and into the masks' pixels). Per object: the two costs (robust pixels, without the prior), the
solution's median relative rotation error over view pairs (gauge-free) and the verdict:

    ok         relative error ≤ `--ok-deg`
    search     wrong, and the true cameras cost less than the solution (a search failure)
    ambiguous  wrong, and the true cameras cost as much or more (the masks do not decide)

`--solver KEY=VALUE` (repeatable; keyword arguments of `orbit_pose_candidates`, e.g. `keep=8 rank_pixels=None`,
the version-3 search; `--solver` alone: the stage's own arguments, `HULL_SEARCH`, which any given override)
solves the same problem here instead, from the same start as the stage (the network's cameras of a
`--mask-refine none` run): a search variant is scored without changing the package. It also reports the relative error of the nearest of the search's refined candidates: a
wrong object with a candidate within `--ok-deg` is `reachable` (a better ranking among the candidates could fix
it), the others need a search that finds other minima; and the median time of the search (`--threads`).

`--masks recon` scores (and searches) on the reconstruction input's masks instead of the segment stage's finer
`silhouette_masks`, in the same units (pixels of the reconstruction input).

Usage: python tools/bench_orbit_cost.py DATASET [--views 9,18,19,20] [--ok-deg 20] [--solver K=V ...]
           [--masks silhouette|recon] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rpg_cli.geometry.silhouette_poses import (camera_coherence_cost, framing_cameras, make_problem, orbit_from_w2c,
                                               orbit_pose_candidates)
from rpg_cli.geometry.cameras import camera_centers
from rpg_cli.pipeline import RunParams, run_pipeline
# the stage's search arguments, and the dataset's cameras exactly as --gt-cameras maps them
from rpg_cli.stages.reconstruct import HULL_SEARCH, _gt_cameras
from rpg_cli.views import parse_views

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_recon import dataset_objects, relative_rotation_errors_deg  # noqa: E402  (tools/ is not a package)


def score_object(rc: Path, views: str, ok_deg: float, solver: dict | None = None, masks_from: str = "silhouette"
                 ) -> dict:
    files = sorted(p for p in rc.iterdir() if p.suffix.lower() == ".png")
    ids = parse_views(views, len(files))
    params = RunParams(images=tuple(str(files[i]) for i in ids), view_ids=tuple(ids),
                       mask_refine="none" if solver is not None else "hull")
    with tempfile.TemporaryDirectory() as tmp:
        res = run_pipeline(params, Path(tmp) / "w", until="reconstruct")
        seg, rec = res.artifacts["segment"], res.artifacts["reconstruct"]
        W = np.asarray(seg["recon_masks"]).shape[-1]
        masks = torch.from_numpy(np.asarray(seg[f"{masks_from}_masks"], bool))
        unit = masks.shape[-1] / W  # mask pixels per reconstruction-input pixel
        K0, dist = framing_cameras(seg["original_sizes"], seg["recon_boxes"], tuple(masks.shape[-2:]))
        prob = make_problem(masks, K0, dist, unit_px=unit)
        w2c_gt, K_gt = _gt_cameras(params, seg)  # canonical w2c, intrinsics in the input's pixels
        w2c_sol = torch.from_numpy(np.asarray(rec["w2c"], np.float64))
        K_sol = torch.from_numpy(np.asarray(rec["intrinsics"], np.float64))
        K_gt, K_sol = K_gt.clone(), K_sol.clone()
        K_gt[:, :2] *= unit  # into the masks' pixels
        K_sol[:, :2] *= unit
    nearest = None
    if solver is not None:  # the stage's solve, from the network's cameras, with the given arguments
        az, el, _ = orbit_from_w2c(w2c_sol)
        t0 = time.perf_counter()
        cands = orbit_pose_candidates(masks, K0, dist, starts=torch.stack([az, el], -1)[None],
                                      **{"unit_px": unit, **HULL_SEARCH, **solver})
        solve_s = time.perf_counter() - t0
        w2c_sol, K_sol = cands[0].w2c, cands[0].K
        nearest = min(float(np.median(relative_rotation_errors_deg(c.w2c.numpy(), w2c_gt.numpy()))) for c in cands)
    with torch.no_grad():
        cost = camera_coherence_cost(prob, torch.stack([w2c_sol, w2c_gt]), torch.stack([K_sol, K_gt]),
                                     torch.stack([camera_centers(w2c_sol).norm(dim=-1),
                                                  camera_centers(w2c_gt).norm(dim=-1)]))
    rel = float(np.median(relative_rotation_errors_deg(w2c_sol.numpy(), w2c_gt.numpy())))
    c_sol, c_gt = float(cost[0]), float(cost[1])
    verdict = "ok" if rel <= ok_deg else "search" if c_gt < c_sol else "ambiguous"
    row = {"cost_solution_px": c_sol, "cost_gt_px": c_gt, "rel_rot_err_median_deg": rel, "verdict": verdict}
    if nearest is not None:
        row["nearest_candidate_deg"] = nearest
        row["reachable"] = verdict != "ok" and nearest <= ok_deg
        row["solve_s"] = solve_s
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--views", default="9,18,19,20")
    ap.add_argument("--ok-deg", type=float, default=20.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--solver", nargs="*", default=None, metavar="KEY=VALUE",
                    help="orbit_pose_candidates keyword arguments (Python literals), e.g. keep=8 rank_pixels=None")
    ap.add_argument("--masks", choices=("silhouette", "recon"), default="silhouette",
                    help="the masks scored and searched: the segment stage's finer silhouette masks (what the "
                         "stage searches on) or the reconstruction input's")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    solver = None
    if a.solver is not None:
        import ast
        import inspect

        known = set(inspect.signature(orbit_pose_candidates).parameters) - {"masks", "K", "dist", "starts", "unit_px"}
        solver = {}
        for item in a.solver:
            key, sep, value = item.partition("=")
            if not sep or key not in known:
                ap.error(f"--solver {item}: KEY=VALUE with KEY one of {', '.join(sorted(known))}")
            try:
                solver[key] = ast.literal_eval(value)
            except (ValueError, SyntaxError):
                ap.error(f"--solver {item}: the value must be a Python literal")
    objects = dataset_objects(a.dataset)
    rows = {}
    for rc in objects:
        name = rc.parent.name
        rows[name] = r = score_object(rc, a.views, a.ok_deg, solver, a.masks)
        near = f"  nearest candidate {r['nearest_candidate_deg']:6.1f} deg" if "nearest_candidate_deg" in r else ""
        print(f"{name:28s} cost solution {r['cost_solution_px']:6.3f} px  true {r['cost_gt_px']:6.3f} px  "
              f"rel rot {r['rel_rot_err_median_deg']:6.1f} deg  {r['verdict']}{near}", flush=True)
    counts = {v: sum(r["verdict"] == v for r in rows.values()) for v in ("ok", "search", "ambiguous")}
    if solver is not None:
        counts["reachable"] = sum(bool(r["reachable"]) for r in rows.values())
        counts["median_solve_s"] = round(float(np.median([r["solve_s"] for r in rows.values()])), 2)
    print(f"{len(rows)} objects: " + ", ".join(f"{k} {n}" for k, n in counts.items())
          + f"; median cost solution {np.median([r['cost_solution_px'] for r in rows.values()]):.3f} px, "
          f"true {np.median([r['cost_gt_px'] for r in rows.values()]):.3f} px")
    if a.json:
        a.json.write_text(json.dumps({"views": a.views, "ok_deg": a.ok_deg, "masks": a.masks, "solver": solver,
                                      "counts": counts,
                                      "objects": rows}, indent=1))


if __name__ == "__main__":
    main()
