"""Do the colours know the cameras? The photo-consistency basin of the true cameras, and the silhouette solution.

For every `<object>/render_cond/` of a dataset folder, the pipeline runs up to `reconstruct` on `--views` with
`--mask-refine hull` (the silhouette cameras, `geometry/silhouette_poses.py`); on the reconstruct stage's masks
and images, `geometry/photo_consistency.photo_cost` scores

- the dataset's cameras (transforms.json, mapped to the canonical frame and into the masks' pixels),
- the same cameras with every view turned away by `--turns` degrees (azimuth and elevation, a random direction
  per view, `--draws` seeded draws each, their mean), and
- the solution's cameras,

and reports per object the costs, the solution's median relative rotation error over view pairs and whether
the true cameras cost less than the solution (the colours would tell them apart), with the median over objects
of each turn (the basin's width: how far from the truth a search must start for the colours to lead it there).

Usage: python tools/bench_photo_basin.py DATASET [--views 9,18,19,20] [--turns 0,5,10,20,45,90] [--draws 8]
       [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from rpg_cli.geometry.cameras import camera_centers
from rpg_cli.geometry.photo_consistency import make_photo_problem, photo_cost
from rpg_cli.geometry.silhouette_poses import orbit_from_w2c, orbit_w2c
from rpg_cli.pipeline import RunParams, run_pipeline
from rpg_cli.stages.reconstruct import _gt_cameras  # the dataset's cameras exactly as --gt-cameras maps them
from rpg_cli.views import parse_views

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_recon import dataset_objects, relative_rotation_errors_deg  # noqa: E402  (tools/ is not a package)


def turned(w2c: torch.Tensor, deg: float, draws: int, generator: torch.Generator) -> torch.Tensor:
    """`[V, 4, 4]` cameras looking at the origin -> `[draws, V, 4, 4]`, each view's centre moved on its sphere by
    `deg` degrees (azimuth and elevation together) in a random direction."""
    az, el, dist = orbit_from_w2c(w2c)
    V = az.shape[0]
    ang = torch.rand(draws, V, generator=generator, dtype=torch.float64) * (2 * math.pi)
    r = math.radians(deg)
    return orbit_w2c(az + r * torch.cos(ang), el + r * torch.sin(ang), dist.expand(draws, V))


def score_object(rc: Path, views: str, turns: list[float], draws: int) -> dict:
    files = sorted(p for p in rc.iterdir() if p.suffix.lower() == ".png")
    ids = parse_views(views, len(files))
    params = RunParams(images=tuple(str(files[i]) for i in ids), view_ids=tuple(ids), mask_refine="hull")
    with tempfile.TemporaryDirectory() as tmp:
        res = run_pipeline(params, Path(tmp) / "w", until="reconstruct")
        seg, rec = res.artifacts["segment"], res.artifacts["reconstruct"]
        masks = torch.from_numpy(np.asarray(seg["recon_masks"], bool))
        images = torch.from_numpy(np.asarray(seg["recon_images"], np.float32))
        w2c_gt, K_gt = _gt_cameras(params, seg)
        w2c_sol = torch.from_numpy(np.asarray(rec["w2c"], np.float64))
        K_sol = torch.from_numpy(np.asarray(rec["intrinsics"], np.float64))
    prob = make_photo_problem(images, masks)
    g = torch.Generator().manual_seed(0)
    V = masks.shape[0]
    d_gt = camera_centers(w2c_gt).norm(dim=-1)
    basin = {}
    with torch.no_grad():
        for deg in turns:
            cams = w2c_gt[None] if deg == 0 else turned(w2c_gt, deg, draws, g)
            n = cams.shape[0]
            basin[str(deg)] = float(photo_cost(prob, cams, K_gt.expand(n, V, 3, 3), d_gt.expand(n, V)).mean())
        sol = float(photo_cost(prob, w2c_sol[None], K_sol[None], camera_centers(w2c_sol).norm(dim=-1)[None])[0])
    rel = float(np.median(relative_rotation_errors_deg(w2c_sol.numpy(), w2c_gt.numpy())))
    return {"basin": basin, "solution": sol, "rel_rot_err_median_deg": rel,
            "true_cheaper": basin["0.0"] < sol}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--views", default="9,18,19,20")
    ap.add_argument("--turns", default="0,5,10,20,45,90")
    ap.add_argument("--draws", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    try:
        turns = sorted({0.0, *(float(x) for x in a.turns.split(","))})  # the true cameras (0°) are always scored
    except ValueError:
        ap.error(f"--turns {a.turns}: comma-separated degrees, e.g. 0,5,10,20,45,90")
    objects = dataset_objects(a.dataset)
    rows = {}
    for rc in objects:
        rows[rc.parent.name] = r = score_object(rc, a.views, turns, a.draws)
        curve = "  ".join(f"{k}°:{v:.4f}" for k, v in r["basin"].items())
        print(f"{rc.parent.name:26s} {curve}  | solution {r['solution']:.4f} at {r['rel_rot_err_median_deg']:5.1f}°",
              flush=True)
    med = {k: float(np.median([r["basin"][k] for r in rows.values()])) for k in next(iter(rows.values()))["basin"]}
    wrong = [r for r in rows.values() if r["rel_rot_err_median_deg"] > 20]
    cheaper = sum(bool(r["true_cheaper"]) for r in wrong)
    print(f"{len(rows)} objects; median photo cost by turn of the true cameras: "
          + "  ".join(f"{k}°:{v:.4f}" for k, v in med.items())
          + f"; of {len(wrong)} wrong silhouette solutions (> 20°) the true cameras cost less in {cheaper}")
    if a.json:
        a.json.write_text(json.dumps({"views": a.views, "turns": turns, "draws": a.draws, "median": med,
                                      "objects": rows}, indent=1))


if __name__ == "__main__":
    main()
