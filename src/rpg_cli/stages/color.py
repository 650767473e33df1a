"""The colouring step: vertex colours for the extracted mesh (an output step after the eight stages).

Inputs: `extract` (the mesh, after floater removal and `--max-faces`), `reconstruct` (the cameras
and the coloured cloud S) and `segment` (whose key covers the image files and masks read here).
Modes (`--color`):

- `views`: the input images, read again at up to `max_side` pixels with the masks `segment` uses,
  and the run's cameras mapped into their pixels through the crop boxes → `color.color_from_views`;
  vertices no usable view sees get colours diffused over the mesh (`color.fill_unseen`). No camera
  (a cloud without images or transforms.json) → `points`; no view passes the silhouette test →
  `points`, or the views' mean colour when the cloud has no colours.
- `points`: the colours of the nearest points of S (camera-free). A cloud without colours
  (`--gt-points`, a plain user cloud) → `views` when there are views, else no colour.

The artifact holds `colors [V, 3]` (float32 in [0, 1]; `[0, 3]` when no colour could be made), and
per view the silhouette IoU, weight and the camera used; `meta.used` is the mode that produced the
colours and `meta.notes` the fallbacks taken, one line each.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.color.views import ViewSettings
from rpg_cli.stages.common import StageContext, StageOutput

VERSION = 1
MODES = ("views", "points", "none")
MAX_SIDE = 512
"""Longest side of the images colours are read from (vertex colours need no more at rpg's mesh density)."""
SETTINGS = ViewSettings()
POINTS_K = 8
SMOOTH_ITERS = 10


def inputs(p) -> tuple[str, ...]:
    return ("segment", "reconstruct", "extract")


def params(p, ctx: StageContext) -> dict[str, Any]:
    return {
        "mode": p.color,
        "max_side": MAX_SIDE,
        "views": SETTINGS.as_dict(),
        "points_k": POINTS_K,
        "smooth_iters": SMOOTH_ITERS,
    }


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {}


def point_colors(rec: Artifact) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(points [N, 3], colours [N, 3]) of the reconstructed cloud, or None when it carries no colour."""
    if "colors" not in rec:
        return None
    meta = rec.header.get("meta", {})
    known = meta.get("colors")
    cols = np.asarray(rec["colors"], np.float32)
    if known is None:  # an artifact from before the field: GT points and colourless clouds are 0.7 grey
        known = "none" if meta.get("kind") == "gt-points" or bool(np.all(cols == np.float32(0.7))) else "images"
    if known == "none":
        return None
    return torch.from_numpy(np.asarray(rec["points"], np.float32)), torch.from_numpy(cols)


def load_views(p, seg: Artifact, rec: Artifact, max_side: int = MAX_SIDE):
    """The input views for colouring: (images [H, W, 3] float in [0, 1], masks [H, W] bool, Ks [S, 3, 3]
    in those images' pixels, w2cs [S, 4, 4]), the masks chosen as `segment` chooses them."""
    from rpg_cli.io.images import load_image
    from rpg_cli.stages.reconstruct import original_intrinsics
    from rpg_cli.stages.segment_algo import segment_image

    recon_hw = tuple(seg["recon_images"].shape[-2:])
    K_file = original_intrinsics(rec["intrinsics"], seg["recon_boxes"], recon_hw)
    images, masks, Ks = [], [], []
    for i, f in enumerate(p.images):
        img = load_image(f, max_side=max_side)
        mask, _ = segment_image(img, p.masks_dir)
        s = img.rgb.shape[1] / img.original_size[0]
        A = torch.diag(torch.tensor([s, s, 1.0], dtype=torch.float64))
        images.append(torch.from_numpy(img.rgb.astype(np.float32) / 255.0))
        masks.append(torch.from_numpy(np.asarray(mask, bool)))
        Ks.append(A @ K_file[i])
    w2c = torch.as_tensor(np.asarray(rec["w2c"]), dtype=torch.float64)
    if w2c.shape[-2:] == (3, 4):
        w2c = torch.cat([w2c, torch.tensor([[[0.0, 0.0, 0.0, 1.0]]], dtype=torch.float64).expand(len(w2c), 1, 4)], 1)
    return images, masks, torch.stack(Ks), w2c


def resolve_mode(requested: str, has_views: bool, cloud_colored: bool, has_images: bool) -> tuple[str, list[str]]:
    """The mode the data allows for the `requested` one, and a note for each fallback taken.

    `has_views`: images with cameras; `cloud_colored`: the cloud S carries colours; `has_images`: the
    run has input images at all (without them, `rpg invert CLOUD`, the cloud's colours are the
    documented source and need no note).
    """
    mode, notes = requested, []
    if mode == "points" and not cloud_colored:
        if has_views:
            notes.append("the point cloud carries no colours (GT points or a colourless cloud); colouring from the views")
            mode = "views"
        else:
            mode = "none"
    if mode == "views" and not has_views:
        if cloud_colored:
            if has_images:
                notes.append("no cameras for the input views (no transforms.json beside them); colours from the point cloud")
            mode = "points"
        else:
            mode = "none"
    if mode == "none" and requested != "none":
        notes.append("no input views and the point cloud has no colours; the mesh is written without colour")
    return mode, notes


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    from rpg_cli.color import color_from_views, fill_unseen, mean_color, nearest_point_colors

    p = ctx.params
    ext, rec, seg = inputs["extract"], inputs.get("reconstruct"), inputs.get("segment")
    v = torch.from_numpy(np.asarray(ext["vertices"], np.float32))
    f = torch.from_numpy(np.asarray(ext["faces"], np.int64))
    has_views = seg is not None and rec is not None and "w2c" in rec and "intrinsics" in rec and len(p.images) > 0
    cloud = point_colors(rec) if rec is not None else None
    mode, notes = resolve_mode(params["mode"], has_views, cloud is not None, bool(p.images))
    iou_min = float(params["views"]["iou_min"])

    arrays: dict[str, np.ndarray] = {}
    views_meta: list[dict[str, Any]] = []
    colors = torch.zeros(0, 3)
    seen = torch.zeros(v.shape[0], dtype=torch.bool)
    used = mode
    if mode == "views":
        images, masks, Ks, w2cs = load_views(p, seg, rec, int(params["max_side"]))
        vc = color_from_views(v, f, images, masks, Ks, w2cs, ViewSettings(**params["views"]))
        seen = vc.seen
        arrays.update(
            view_iou_raw=vc.iou_raw.numpy().astype(np.float32),
            view_iou=vc.iou.numpy().astype(np.float32),
            view_weight=vc.quality.numpy().astype(np.float32),
            view_used=vc.used.numpy(),
            view_K=vc.K.numpy().astype(np.float64),
            view_w2c=w2cs.numpy().astype(np.float64),
            view_sizes=np.asarray([list(m.shape) for m in masks], np.int64),
        )
        names = [Path(x).name for x in p.images]
        ids = list(p.view_ids) if len(p.view_ids) == len(names) else list(range(len(names)))
        for i, name in enumerate(names):
            views_meta.append({"view": int(ids[i]), "image": name, "iou": round(float(vc.iou[i]), 4),
                               "iou_raw": round(float(vc.iou_raw[i]), 4),
                               "weight": round(float(vc.quality[i]), 4), "used": bool(vc.used[i])})
        if bool(seen.any()):
            colors = fill_unseen(v, f, vc.colors, seen, int(params["smooth_iters"]))
        elif cloud is not None:
            notes.append(f"no view's camera fits the mesh (silhouette IoU ≤ {iou_min:g} in every view); "
                         "colours from the point cloud")
            used = "points"
        else:
            notes.append(f"no view's camera fits the mesh (silhouette IoU ≤ {iou_min:g} in every view); "
                         "one mean colour")
            colors = mean_color(images, masks)[None].expand(v.shape[0], 3).clone()
            used = "mean"
    if used == "points":
        pts, pcol = cloud
        colors = nearest_point_colors(v, pts, pcol, int(params["points_k"]))
    arrays["colors"] = colors.clamp(0, 1).numpy().astype(np.float32)
    arrays["seen"] = seen.numpy()
    meta = {
        "mode": params["mode"],
        "used": used,
        "notes": notes,
        "seen_fraction": round(float(seen.float().mean()) if used == "views" else 0.0, 4),
        "views": views_meta,
    }
    return StageOutput(arrays=arrays, meta=meta)


def vertex_colors(art: Artifact | None, n_vertices: int) -> np.ndarray | None:
    """The colouring artifact's colours `[V, 3]` float in [0, 1] for a mesh of `n_vertices`, or None."""
    if art is None or "colors" not in art:
        return None
    c = np.asarray(art["colors"], np.float32)
    return c if c.shape == (n_vertices, 3) else None
