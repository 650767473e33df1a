"""Matches facebookresearch/vggt/vggt/utils/load_fn.py@e569633 (behaviour only; no parameters).

Image preprocessing for VGGT on in-memory images (the equivalent of upstream `load_and_preprocess_images`).

Differences from upstream, by design: images come in as arrays/tensors (already white-composited RGB
in [0, 1]; RGBA is composited over white here), resizing uses torch's antialiased bicubic (the same
filter as PIL BICUBIC, without PIL's 8-bit rounding), and each image's crop box is returned.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from rpg_cli.errors import InputError


def _as_image(img, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(img) if not isinstance(img, torch.Tensor) else img)
    if t.dim() != 3 or t.shape[-1] not in (3, 4):
        raise InputError(f"{name}: expected an [H, W, 3] or [H, W, 4] image, got shape {list(t.shape)}")
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    t = t.float()
    if t.shape[0] < 1 or t.shape[1] < 1:
        raise InputError(f"{name}: empty image")
    if not torch.isfinite(t).all():
        raise InputError(f"{name}: image holds NaN or inf values")
    if t.shape[-1] == 4:
        alpha = t[..., 3:4].clamp(0, 1)
        t = t[..., :3] * alpha + (1.0 - alpha)
    return t.clamp(0.0, 1.0)


def _resize(img: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """`[H, W, 3] -> [3, h, w]` antialiased bicubic, clamped to [0, 1]."""
    x = img.permute(2, 0, 1)[None]
    if (x.shape[-2], x.shape[-1]) != (h, w):
        x = F.interpolate(x, size=(h, w), mode="bicubic", antialias=True, align_corners=False)
    return x[0].clamp(0.0, 1.0)


def preprocess_images(images: Sequence, mode: str = "crop", target_size: int = 518, patch_size: int = 14,
                      names: Sequence[str] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """S images `[H_i, W_i, 3|4]` (float in [0, 1] or uint8) -> (images `[S, 3, H, W]` in [0, 1], boxes `[S, 4]`).

    mode "crop": width -> target_size, height -> round(h·target/w/patch)·patch, then rows centre-cropped
    to target_size if taller. mode "pad": longer side -> target_size, shorter side rounded to a multiple
    of `patch_size`, then padded with white (1.0) to target_size², extra pixel at the bottom/right.
    If the results differ in shape they are all padded (white, centred) to the largest H and W.

    boxes[i] = [x0, y0, x1, y1] in original pixels of image i (may extend past it = padding), mapped
    linearly onto the output: u_out = (u_orig − x0)·W / (x1 − x0), v_out = (v_orig − y0)·H / (y1 − y0).
    """
    if mode not in ("crop", "pad"):
        raise InputError(f"mode: must be 'crop' or 'pad', got {mode!r}")
    if len(images) == 0:
        raise InputError("images: at least one image is needed")
    if target_size % patch_size:
        raise InputError(f"target_size: {target_size} is not a multiple of the patch size {patch_size}")
    names = list(names) if names is not None else [f"image {i}" for i in range(len(images))]
    outs, boxes = [], []
    for img, name in zip(images, names):
        t = _as_image(img, name)
        h, w = t.shape[:2]
        if mode == "crop":
            new_w = target_size
            new_h = max(patch_size, round(h * (new_w / w) / patch_size) * patch_size)
            x = _resize(t, new_h, new_w)
            top = (new_h - target_size) // 2 if new_h > target_size else 0
            out_h = min(new_h, target_size)
            x = x[:, top:top + out_h]
            sy = h / new_h
            box = [0.0, top * sy, float(w), (top + out_h) * sy]
        else:
            if w >= h:
                new_w = target_size
                new_h = max(patch_size, round(h * (new_w / w) / patch_size) * patch_size)
            else:
                new_h = target_size
                new_w = max(patch_size, round(w * (new_h / h) / patch_size) * patch_size)
            x = _resize(t, new_h, new_w)
            top, left = (target_size - new_h) // 2, (target_size - new_w) // 2
            x = F.pad(x, (left, target_size - new_w - left, top, target_size - new_h - top), value=1.0)
            sx, sy = w / new_w, h / new_h
            box = [-left * sx, -top * sy, (target_size - left) * sx, (target_size - top) * sy]
        outs.append(x)
        boxes.append(box)
    max_h = max(x.shape[1] for x in outs)
    max_w = max(x.shape[2] for x in outs)
    for i, x in enumerate(outs):
        dh, dw = max_h - x.shape[1], max_w - x.shape[2]
        if dh or dw:
            top, left = dh // 2, dw // 2
            outs[i] = F.pad(x, (left, dw - left, top, dh - top), value=1.0)
            x0, y0, x1, y1 = boxes[i]
            sx, sy = (x1 - x0) / x.shape[2], (y1 - y0) / x.shape[1]
            boxes[i] = [x0 - left * sx, y0 - top * sy, x1 + (dw - left) * sx, y1 + (dh - top) * sy]
    return torch.stack(outs), torch.tensor(boxes, dtype=torch.float32)
