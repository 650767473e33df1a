"""How well do the vertex colours predict views the run never saw? Held-out-view PSNR.

For every object (a folder holding `render_cond/` with 24 views, transforms.json and mesh.ply): run
the pipeline on the input views (default dora4 = 9, 18, 19, 20) with `--gt-cameras` and with the
predicted cameras; align the mesh to the GT mesh as `rpg eval` does (normalise, scaled ICP from 4 yaw
starts, `evaluate_meshes`); render it UNLIT (vertex colour only, `Light(ambient=1, diffuse=0)`: the
views' colours already hold their shading) from the other 20 views' GT cameras; PSNR (sRGB in [0, 1])
over the pixels where the GT alpha > 0.5, pooled over the 20 views; GT pixels the mesh does not
cover count as white (the composite background). Colourings compared:

- `views`  the default (`--color views`),
- `points` nearest reconstructed points (`--color points`),
- `mean`   one constant colour, the mean of the input views' foreground pixels (the floor).

Beside the figure: the PSNR over only the GT pixels the mesh covers (the colours' own error, geometry
aside) and the pooled silhouette IoU of the held-out renders (how much of the figure the geometry
decides: an uncovered pixel costs the same whatever the colours).

Usage:
    python tools/bench_color.py examples/*/ ../shared/data/real/*/ [--steps 50] [--octree-resolution 256]
        [--views 9,18,19,20] [--cameras gt,pred] [--samples 100000] [--work DIR] [--json OUT] [--gt-geometry]

Prints one table per camera source: objects × colourings (dB), and the means.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from rpg_cli.color import mean_color
from rpg_cli.geometry.cameras import load_transforms
from rpg_cli.io.images import list_images
from rpg_cli.io.mesh import load_mesh
from rpg_cli.metrics.evaluate import evaluate_meshes
from rpg_cli.pipeline import RunParams, run_pipeline
from rpg_cli.render.dataset import yup_to_world
from rpg_cli.render.raster import Light, render_views
from rpg_cli.stages.color import load_views
from rpg_cli.views import parse_views

MODES = ("views", "points", "mean")
UNLIT = Light(ambient=1.0, diffuse=0.0)


def masked_psnr(pred_rgb: np.ndarray, gt_rgb: np.ndarray, valid: np.ndarray) -> tuple[float, int]:
    """(sum of squared errors over the valid pixels' channels, number of values)."""
    d = pred_rgb[valid].astype(np.float64) - gt_rgb[valid].astype(np.float64)
    return float((d * d).sum()), int(d.size)


def psnr(sse: float, n: int) -> float:
    return float("inf") if sse == 0 else -10.0 * math.log10(sse / max(n, 1))


def held_out_psnr(world_v: np.ndarray, f: np.ndarray, colors: np.ndarray, cams, held: list[int]) -> dict[str, float]:
    """Unlit renders of the mesh (dataset world frame) against the GT views `held`: `psnr` (the figure:
    all GT pixels, uncovered ones white), `psnr_covered` (only the GT pixels the mesh covers: the
    colours' own error) and `iou` (silhouettes, pooled: how much the geometry lets colour count)."""
    sse = sse_c = 0.0
    n = n_c = inter = union = 0
    rs = render_views(world_v, f, cams.intrinsics[held], cams.w2c[held], cams.width, cams.height,
                      vertex_colors=colors, light=UNLIT)
    for r, i in zip(rs, held):
        gt = np.asarray(Image.open(cams.files[i]).convert("RGBA"), np.float32) / 255.0
        valid = gt[..., 3] > 0.5
        rgba = r.rgba.numpy().astype(np.float32) / 255.0
        covered = rgba[..., 3] > 0.5
        pred = np.where(covered[..., None], rgba[..., :3], 1.0)
        e, k = masked_psnr(pred, gt[..., :3], valid)
        sse, n = sse + e, n + k
        e, k = masked_psnr(pred, gt[..., :3], valid & covered)
        sse_c, n_c = sse_c + e, n_c + k
        inter, union = inter + int((valid & covered).sum()), union + int((valid | covered).sum())
    return {"psnr": psnr(sse, n), "psnr_covered": psnr(sse_c, n_c), "iou": inter / max(union, 1)}


def gt_geometry_figures(rc: Path, params: RunParams, arts, cams, held: list[int], mean_rgb) -> dict[str, float]:
    """The colours' ceiling: the colouring step run on the GT surface itself (subdivided to edges of at
    most 0.01, placed in the run's canonical frame by the GT cameras' rule), with the run's images and
    cameras; held-out PSNR per mode, the geometry exact."""
    import trimesh

    from rpg_cli.cache import Artifact
    from rpg_cli.geometry.cameras import dataset_cameras_to_canonical
    from rpg_cli.stages import color as color_step
    from rpg_cli.stages.common import StageContext

    gv, gf = load_mesh(rc / "mesh.ply")
    sv, sf = trimesh.remesh.subdivide_to_size(np.asarray(gv, np.float64), np.asarray(gf), max_edge=0.01)
    world = yup_to_world(torch.from_numpy(np.asarray(sv, np.float32)))
    by_name = {Path(p).name: k for k, p in enumerate(cams.files)}
    _, S = dataset_cameras_to_canonical(cams.w2c[[by_name[Path(f).name] for f in params.images]].double(), ref_index=0)
    canon = (world.double() @ S[:3, :3].T.double() + S[:3, 3].double()).float().numpy()
    ext = Artifact(stage="extract", key="gt-surface", arrays={"vertices": canon, "faces": np.asarray(sf, np.int64)},
                   header={}, path=None)
    inputs = {"segment": arts["segment"], "reconstruct": arts["reconstruct"], "extract": ext}
    out = {}
    for mode in ("views", "points"):
        p = replace(params, color=mode)
        c = color_step.run(StageContext(params=p), inputs, color_step.params(p, None)).arrays["colors"]
        if c.shape != (len(canon), 3):
            c = np.full((len(canon), 3), 0.72, np.float32)
        out[mode] = held_out_psnr(world.numpy(), np.asarray(sf), c, cams, held)["psnr"]
    out["mean"] = held_out_psnr(world.numpy(), np.asarray(sf), np.tile(mean_rgb, (len(canon), 1)), cams, held)["psnr"]
    return out


def bench_object(obj: Path, args, cameras: str, work: Path) -> dict[str, float]:
    rc = obj / "render_cond" if (obj / "render_cond").is_dir() else obj
    files = list_images(rc)
    ids = parse_views(args.views, len(files))
    params = RunParams(
        images=tuple(str(files[i]) for i in ids), view_ids=tuple(ids),
        gt_cameras=str(rc / "transforms.json") if cameras == "gt" else None,
        steps=args.steps, octree_resolution=args.octree_resolution, color="views",
    )
    wd = work / f"{obj.name}.{cameras}"
    res = run_pipeline(params, wd)
    arts = res.artifacts
    v = np.asarray(arts["extract"]["vertices"], np.float64)
    f = np.asarray(arts["extract"]["faces"], np.int64)
    gv, gf = load_mesh(rc / "mesh.ply")
    ev = evaluate_meshes((v, f), (gv, gf), samples=args.samples, threshold=0.1, align=True, seed=0)
    # PRED → normalised GT frame → mesh.ply frame (Y-up) → the Z-up world of transforms.json
    S = np.linalg.inv(ev.gt_normalization) @ ev.similarity
    v_mesh = v @ S[:3, :3].T + S[:3, 3]
    world = yup_to_world(torch.from_numpy(v_mesh.astype(np.float32))).numpy()
    cams = load_transforms(rc / "transforms.json")
    by_name = {Path(p).name: k for k, p in enumerate(cams.files)}
    inputs = {files[i].name for i in ids}
    held = [by_name[p.name] for p in files if p.name not in inputs and p.name in by_name]

    out: dict[str, float] = {"fscore": float(ev.fscore)}
    colours = {"views": np.asarray(arts["color"]["colors"], np.float32)}
    pts = run_pipeline(replace(params, color="points"), wd).artifacts["color"]
    colours["points"] = np.asarray(pts["colors"], np.float32)
    images, masks, _, _ = load_views(params, arts["segment"], arts["reconstruct"])
    colours["mean"] = np.tile(mean_color(images, masks).numpy(), (len(v), 1))
    for mode in MODES:
        c = colours[mode]
        if c.shape != (len(v), 3):  # the colouring fell back to no colour: score the floor's grey
            c = np.full((len(v), 3), 0.72, np.float32)
        h = held_out_psnr(world, f, c, cams, held)
        out[mode], out[f"{mode}_covered"], out["iou"] = h["psnr"], h["psnr_covered"], h["iou"]
    if args.gt_geometry:
        for mode, val in gt_geometry_figures(rc, params, arts, cams, held, colours["mean"][0]).items():
            out[f"gtgeo_{mode}"] = val
    out["color_used"] = arts["color"].header["meta"]["used"]
    out["views_used"] = sum(x["used"] for x in arts["color"].header["meta"]["views"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("objects", nargs="+", type=Path, help="object folders (each with render_cond/) or render_cond folders")
    ap.add_argument("--views", default="9,18,19,20")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--octree-resolution", type=int, default=256)
    ap.add_argument("--cameras", default="gt,pred", help="comma list: gt (--gt-cameras), pred (predicted)")
    ap.add_argument("--samples", type=int, default=100_000, help="surface samples of the alignment (rpg eval's default)")
    ap.add_argument("--work", type=Path, default=None, help="work-dir root (default: a temporary folder)")
    ap.add_argument("--json", type=Path, default=None, help="also write the per-object figures here")
    ap.add_argument("--gt-geometry", action="store_true",
                    help="also colour the GT surface itself with the run's views and cameras (the colours' ceiling)")
    args = ap.parse_args(argv)
    sources = [s.strip() for s in args.cameras.split(",") if s.strip()]
    tmp = tempfile.TemporaryDirectory() if args.work is None else None
    work = Path(tmp.name) if tmp else args.work
    results: dict[str, dict[str, dict]] = {}
    t0 = time.perf_counter()
    for cams in sources:
        results[cams] = {}
        for obj in args.objects:
            obj = obj.resolve()
            name = obj.name if obj.name != "render_cond" else obj.parent.name
            results[cams][name] = bench_object(obj if obj.name != "render_cond" else obj.parent, args, cams, work)
            r = results[cams][name]
            print(f"[{cams}] {name}: views {r['views']:.2f}  points {r['points']:.2f}  mean {r['mean']:.2f} dB "
                  f"(used {r['color_used']}, {r['views_used']} views; F@0.1 {r['fscore']:.2f}, IoU {r['iou']:.2f})",
                  file=sys.stderr)
    print(f"\nheld-out views PSNR (dB), views {args.views}, {args.steps} steps, octree {args.octree_resolution}"
          f" ({time.perf_counter() - t0:.0f} s)")
    for cams, rows in results.items():
        print(f"\n{'--gt-cameras' if cams == 'gt' else 'predicted cameras'}")
        cols = [*MODES, *(f"{m}_covered" for m in MODES)]
        print(f"| object | {' | '.join(MODES)} | {' | '.join(m + ' (covered px)' for m in MODES)} | silhouette IoU | F@0.1 |")
        print(f"|---|{'---|' * (len(cols) + 2)}")
        for name, r in rows.items():
            print(f"| {name} | " + " | ".join(f"{r[m]:.2f}" for m in cols) + f" | {r['iou']:.2f} | {r['fscore']:.2f} |")
        means = {m: float(np.mean([r[m] for r in rows.values()])) for m in [*cols, "iou"]}
        print("| **mean** | " + " | ".join(f"**{means[m]:.2f}**" for m in cols) + f" | {means['iou']:.2f} | |")
        if args.gt_geometry:
            print(f"\nthe same views and cameras colouring the GT surface (exact geometry)\n| object | {' | '.join(MODES)} |")
            print(f"|---|{'---|' * len(MODES)}")
            for name, r in rows.items():
                print(f"| {name} | " + " | ".join(f"{r['gtgeo_' + m]:.2f}" for m in MODES) + " |")
            g = {m: float(np.mean([r["gtgeo_" + m] for r in rows.values()])) for m in MODES}
            print("| **mean** | " + " | ".join(f"**{g[m]:.2f}**" for m in MODES) + " |")
    if args.json is not None:
        args.json.write_text(json.dumps({"settings": vars(args) | {"objects": [str(o) for o in args.objects],
                                                                      "work": str(args.work), "json": str(args.json)},
                                         "results": results}, indent=1, default=str))
    if tmp:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
