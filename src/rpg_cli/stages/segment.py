"""1. segment: find the object in each image and prepare the images as each model sees them.

Mask source per image: its alpha channel when it carries a real mask, else a user mask from
`--masks DIR` (same file stem), else the classical offline fallback (`segment_algo.fallback_mask`).
The artifact holds, per view: the reconstruction model's input (white-composited, resized/cropped as
its preprocessing does) with its mask, the conditioner's input (alpha crop with 0.15 border, white
background) and both crop boxes (`[x0, y0, x1, y1]` in original pixels, mapped linearly onto the
output image) so pixels and intrinsics map back, and the same masks cut finer (`silhouette_masks`, at
`SILHOUETTE_SCALE` times the reconstruction input's size) for the silhouette camera search.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn.functional as F

from rpg_cli.cache import Artifact, file_digest
from rpg_cli.errors import InputError
from rpg_cli.stages.common import StageContext, StageOutput
from rpg_cli.stages.model_configs import recon_config, shape_config

MASK_SOURCES = ("alpha", "user", "fallback")
MAX_SIDE = 2048
SILHOUETTE_SCALE = 4
"""`silhouette_masks` are cut with the reconstruction crop boxes at this many times the model's input size
(about a 512² render's own pixels at 112): the silhouette camera search (`silhouette_poses`) scores sub-pixel
misses, which masks at the model's 112 px round away (on 25 test-split renders the true cameras cost less
than the search's answer for 20 objects at 4x against 14 at 1x: `tools/bench_orbit_cost.py runs/t25 --solver
[--masks recon]`, after `tools/make_recon_testset.py --out runs/t25 --count 25`)."""


def inputs(p) -> tuple[str, ...]:
    return ()


def params(p, ctx: StageContext) -> dict[str, Any]:
    files = [Path(f) for f in p.images]
    own: dict[str, Any] = {
        "images": [{"name": f.name, "sha256": _digest(f)} for f in files],
        "recon_size": recon_config(ctx).image_size,
        "recon_mode": recon_config(ctx).preprocess_mode,
        "cond_size": shape_config(ctx).image_size,
        "border_ratio": 0.15,
        "max_side": MAX_SIDE,
        "silhouette_scale": SILHOUETTE_SCALE,
    }
    if p.masks_dir:
        from rpg_cli.stages.segment_algo import find_user_mask

        masks = []
        for f in files:
            m = find_user_mask(p.masks_dir, f)
            masks.append(_digest(m) if m else None)
        own["masks"] = masks
    return own


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {}


def _digest(path: Path) -> str:
    try:
        return file_digest(path)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None


def recon_preprocess(
    composite: np.ndarray, mask: np.ndarray, size: int, mode: str
) -> tuple[torch.Tensor, torch.Tensor, tuple[float, float, float, float]]:
    """White-composited `[H, W, 3]` float + mask `[H, W]` → image `[3, h, w]`, mask `[h, w]`, crop box.

    mode "crop" (VGGT `load_and_preprocess_images` default): width → `size`, height scaled and
    rounded to a multiple of 14, centre-cropped to `size` when taller. mode "object": a square box
    around the mask with a 0.15 border (as the conditioner does), resized to `size`².
    """
    H, W = mask.shape
    if mode == "object":
        from rpg_cli.models.hunyuan.conditioner import foreground_crop_box

        box = foreground_crop_box(torch.from_numpy(mask.astype(np.float32)), 0.15)
        x0, y0, x1, y1 = box
        out_h = out_w = size
    elif mode == "crop":
        out_w = size
        out_h = int(round(H * (size / W) / 14.0)) * 14
        scale = size / W
        x0, x1 = 0.0, float(W)
        if out_h > size:
            # centre crop in output pixels, expressed in original pixels
            off = (out_h - size) // 2
            y0 = off / scale
            out_h = size
        else:
            y0 = 0.0
        y1 = y0 + out_h / scale
        box = (x0, y0, x1, y1)
    else:
        raise InputError(f"reconstruction config: unknown preprocess mode {mode!r} (crop or object)")
    img = torch.from_numpy(np.ascontiguousarray(composite.transpose(2, 0, 1))).float()
    m = torch.from_numpy(mask.astype(np.float32))[None]
    img_out = _crop_resize(img, box, out_h, out_w, fill=1.0)
    m_out = _crop_resize(m, box, out_h, out_w, fill=0.0)[0] > 0.5
    return img_out.clamp(0, 1), m_out, tuple(float(b) for b in box)


def _crop_resize(img: torch.Tensor, box, out_h: int, out_w: int, fill: float) -> torch.Tensor:
    """Crop `img [C, H, W]` to `box` (padding with `fill` outside), resize to `[C, out_h, out_w]`."""
    C, H, W = img.shape
    x0, y0, x1, y1 = box
    ix0, iy0 = int(np.floor(x0)), int(np.floor(y0))
    ix1, iy1 = int(np.ceil(x1)), int(np.ceil(y1))
    pad = (max(0, -ix0), max(0, ix1 - W), max(0, -iy0), max(0, iy1 - H))
    padded = F.pad(img[None], pad, value=fill)[0]
    crop = padded[:, iy0 + pad[2] : iy1 + pad[2], ix0 + pad[0] : ix1 + pad[0]]
    shrinking = crop.shape[-1] > out_w
    return F.interpolate(crop[None], size=(out_h, out_w), mode="bilinear", align_corners=False, antialias=shrinking)[0]


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    from rpg_cli.io.images import load_image
    from rpg_cli.models.hunyuan.conditioner import preprocess_image
    from rpg_cli.stages.segment_algo import check_mask_coverage, composite_on_white, segment_image

    p = ctx.params
    recon_imgs, recon_masks, recon_boxes, cond_imgs, cond_boxes, sizes, sources = [], [], [], [], [], [], []
    sil_masks, sil = [], int(params["silhouette_scale"])
    n = len(p.images)
    for i, f in enumerate(p.images):
        img = load_image(f, max_side=params["max_side"])
        mask, source = segment_image(img, p.masks_dir)
        check_mask_coverage(mask, f)
        soft = img.alpha if source == "alpha" and img.alpha is not None else mask
        comp = composite_on_white(img.rgb, soft)
        r_img, r_mask, r_box = recon_preprocess(comp, mask, params["recon_size"], params["recon_mode"])
        m_full = torch.from_numpy(mask.astype(np.float32))[None]
        sil_masks.append(_crop_resize(m_full, r_box, sil * r_mask.shape[0], sil * r_mask.shape[1], fill=0.0)[0] > 0.5)
        c_img, c_box = preprocess_image(img.rgb, soft, size=params["cond_size"], border_ratio=params["border_ratio"])
        # crop boxes are in the pixels of the loaded (possibly downscaled) image: map to the file's pixels
        s = img.original_size[0] / img.rgb.shape[1]
        recon_boxes.append([b * s for b in r_box])
        cond_boxes.append([b * s for b in c_box])
        recon_imgs.append(r_img)
        recon_masks.append(r_mask)
        cond_imgs.append(c_img)
        sizes.append([img.original_size[1], img.original_size[0]])
        sources.append(MASK_SOURCES.index(source))
        ctx.progress("segment", i + 1, n)
    h = max(t.shape[1] for t in recon_imgs)
    # mixed aspect ratios: pad to a common height with white (as VGGT's preprocessing does)
    for i, t in enumerate(recon_imgs):
        if t.shape[1] != h:
            extra = h - t.shape[1]
            top = extra // 2
            recon_imgs[i] = F.pad(t, (0, 0, top, extra - top), value=1.0)
            recon_masks[i] = F.pad(recon_masks[i], (0, 0, top, extra - top), value=False)
            sil_masks[i] = F.pad(sil_masks[i], (0, 0, sil * top, sil * (extra - top)), value=False)
            x0, y0, x1, y1 = recon_boxes[i]
            per_px = (y1 - y0) / t.shape[1]
            recon_boxes[i] = [x0, y0 - top * per_px, x1, y1 + (extra - top) * per_px]
    return StageOutput(
        arrays={
            "recon_images": torch.stack(recon_imgs).numpy().astype(np.float32),
            "recon_masks": torch.stack(recon_masks).numpy(),
            "silhouette_masks": torch.stack(sil_masks).numpy(),
            "recon_boxes": np.asarray(recon_boxes, np.float64),
            "cond_images": torch.stack(cond_imgs).numpy().astype(np.float32),
            "cond_boxes": np.asarray(cond_boxes, np.float64),
            "original_sizes": np.asarray(sizes, np.int64),
            "mask_source": np.asarray(sources, np.int64),
        },
        meta={"mask_sources": [MASK_SOURCES[s] for s in sources]},
    )
