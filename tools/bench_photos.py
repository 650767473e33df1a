"""Benchmark: single real photos through `rpg reconstruct`, scored by silhouette IoU from the predicted camera.

For each photo (default `../shared/data/photos/*.png`, RGBA) the whole pipeline runs as `rpg reconstruct
PHOTO -o OUT/<name>.glb` does (defaults, one view), then the mesh is rendered from the camera CA-VGGT
predicted for that view and its silhouette compared with the input mask (the colouring step's `iou_raw`,
before any silhouette correction of the camera). Target (CA-VGGT v2 issue): IoU ≥ 0.8 for each photo.
Writes `OUT/<name>.glb`, `OUT/<name>_preview.png` (input | result from its camera | novel views) and
`OUT/photos.json`; prints one line per photo.

Usage: python tools/bench_photos.py [PHOTO ...] [-o runs/bench_photos] [--weights DIR] [--recon-weights DIR]
       [--mask-refine hull] [--init interp]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PHOTOS = ROOT.parent / "shared" / "data" / "photos"


def bench_photo(photo: Path, out: Path, weights: str | None, recon_weights: str | None, seed: int,
                mask_refine: str | None = None, init: str = "interp") -> dict:
    from rpg_cli.io.mesh import save_mesh
    from rpg_cli.pipeline import RunParams, run_pipeline
    from rpg_cli.render.preview import write_preview
    from rpg_cli.stages.color import vertex_colors

    params = RunParams(images=(str(photo),), view_ids=(0,), weights=weights, recon_weights=recon_weights, seed=seed,
                       mask_refine=mask_refine, init=init)
    t0 = time.perf_counter()
    res = run_pipeline(params, out / f".work_{photo.stem}")
    secs = time.perf_counter() - t0
    ext = res.artifacts["extract"]
    v, f = ext["vertices"], ext["faces"]
    save_mesh(out / f"{photo.stem}.glb", v, f, vertex_colors=vertex_colors(res.artifacts.get("color"), len(v)))
    write_preview(out / f"{photo.stem}_preview.png", res.artifacts, res.params)
    views = res.artifacts["color"].header.get("meta", {}).get("views", []) if "color" in res.artifacts else []
    iou = float(views[0]["iou_raw"]) if views else float("nan")
    return {"photo": photo.name, "iou": round(iou, 4), "iou_corrected": round(float(views[0]["iou"]), 4) if views else None,
            "vertices": int(len(v)), "faces": int(len(f)), "seconds": round(secs, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("photos", nargs="*", type=Path)
    ap.add_argument("-o", "--out", type=Path, default=ROOT / "runs" / "bench_photos")
    ap.add_argument("--weights", default=None, help="shape model folder (default: shipped rpg-tiny)")
    ap.add_argument("--recon-weights", default=None, help="CA-VGGT folder (default: shipped rpg-tiny)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init", default="interp", help="the generation's initialisation (random | inv | pad | interp)")
    ap.add_argument("--mask-refine", default=None, help="reconstruct's --mask-refine (default: the checkpoint's)")
    a = ap.parse_args()
    photos = a.photos or sorted(PHOTOS.glob("*.png"))
    if not photos:
        raise SystemExit(f"no photos given and none in {PHOTOS}")
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for p in photos:
        r = bench_photo(p, a.out, a.weights, a.recon_weights, a.seed, a.mask_refine, a.init)
        rows.append(r)
        print(f"{r['photo']:<20} IoU {r['iou']:.3f} (after the colouring's camera correction {r['iou_corrected']:.3f})"
              f"  {r['faces']} faces  {r['seconds']:.1f} s", flush=True)
    ious = [r["iou"] for r in rows]
    summary = {"photos": rows, "mean_iou": round(sum(ious) / len(ious), 4), "min_iou": min(ious),
               "target": 0.8, "met": all(x >= 0.8 for x in ious), "weights": a.weights, "recon_weights": a.recon_weights,
               "mask_refine": a.mask_refine, "init": a.init}
    (a.out / "photos.json").write_text(json.dumps(summary, indent=1))
    print(f"mean IoU {summary['mean_iou']:.3f}, min {summary['min_iou']:.3f} (target ≥ 0.8 each: "
          f"{'met' if summary['met'] else 'not met'}); {a.out / 'photos.json'}")


if __name__ == "__main__":
    main()
