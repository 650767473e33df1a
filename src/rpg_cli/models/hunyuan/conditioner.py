"""Matches Tencent-Hunyuan/Hunyuan3D-2.1/hy3dshape/hy3dshape/models/conditioner.py@5e3ec6def57591d22ff44722cfe9bea1266084b0
(`SingleImageEncoder` → `DinoImageEncoder`, keys `conditioner.main_image_encoder.model.*`), plus rpg's
multi-view extension `conditioner.ray_proj.*` (method.md §5).

Image preprocessing follows reference §4.4 + §4.2 (ImageProcessorV2 recentre with a 0.15 border on white,
512, then 518 and ImageNet normalisation), written as one exact crop so the camera intrinsics of the
DINO input are known: `crop_box = [x0, y0, x1, y1]` in original pixels maps linearly onto the output,
u_out = (u − x0)·518/(x1 − x0).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.models.hunyuan.dinov2 import Dinov2Config, Dinov2Model

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

ArrayLike = Union[np.ndarray, torch.Tensor]


def _as_tensor(a: ArrayLike, name: str) -> torch.Tensor:
    if isinstance(a, torch.Tensor):
        return a.detach().cpu()
    if isinstance(a, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(a))
    raise InputError(f"{name}: expected a numpy array or torch tensor, got {type(a).__name__}")


def foreground_crop_box(mask: ArrayLike, border_ratio: float = 0.15) -> tuple[float, float, float, float]:
    """Square crop box `[x0, y0, x1, y1]` (integers, original pixels, may exceed the image) around mask > 0.

    The foreground bbox (pixel edges, x1/y1 exclusive) is centred in a square of side
    ceil(max(w, h) / (1 − border_ratio)), so the object's longer side fills (1 − border_ratio) of it.
    """
    m = _as_tensor(mask, "mask")
    check_shape(m, "[H, W]", "mask")
    if not 0.0 <= border_ratio < 1.0:
        raise InputError(f"border_ratio: must be in [0, 1), got {border_ratio}")
    ys, xs = torch.nonzero(m.float() > 0, as_tuple=True)
    if ys.numel() == 0:
        raise InputError("mask: no foreground pixel (mask is empty)")
    c0, c1 = int(xs.min()), int(xs.max()) + 1
    r0, r1 = int(ys.min()), int(ys.max()) + 1
    w, h = c1 - c0, r1 - r0
    side = int(math.ceil(max(w, h) / (1.0 - border_ratio) - 1e-9))
    x0 = c0 - (side - w) // 2
    y0 = r0 - (side - h) // 2
    return (float(x0), float(y0), float(x0 + side), float(y0 + side))


def preprocess_image(
    rgb: ArrayLike,
    mask: ArrayLike,
    size: int = 518,
    border_ratio: float = 0.15,
    canvas: int = 512,
) -> tuple[torch.Tensor, tuple[float, float, float, float]]:
    """One view → the DINO input of the Hunyuan3D-2.1 conditioner.

    Args:
        rgb: `[H, W, 3]` uint8 (0..255) or float (0..1), RGB.
        mask: `[H, W]` foreground alpha: bool, uint8 (0..255) or float (0..1). Foreground = alpha > 0.
        size: output side (518 = 37 DINO patches of 14).
        border_ratio: empty border around the object (0.15 as upstream).
        canvas: the intermediate square resolution of upstream (`ImageProcessorV2.size` = 512).

    Returns:
        image `[3, size, size]` float32, ImageNet-normalised ((x − mean)/std with x ∈ [0, 1]), and
        crop_box `[x0, y0, x1, y1]` in original pixels (square; outside the image = white padding),
        mapped linearly onto the output: u_out = (u − x0)·size/(x1 − x0). Use `crop_intrinsics`.

    The image is alpha-composited on white at the original resolution, cropped/padded to the box,
    resized to `canvas` (bicubic, antialiased when shrinking), then to `size` (bilinear, antialiased) as
    the upstream encoder does. Upstream resizes RGBA before compositing and rounds to uint8 in between;
    those rounding-level differences are not reproduced.
    """
    img = _as_tensor(rgb, "rgb")
    check_shape(img, "[H, W, 3]", "rgb")
    alpha = _as_tensor(mask, "mask")
    check_shape(alpha, f"[{img.shape[0]}, {img.shape[1]}]", "mask")
    if img.dtype == torch.uint8:
        img = img.float() / 255.0
    elif img.is_floating_point():
        img = img.float()
    else:
        raise InputError(f"rgb: expected uint8 or float, got {img.dtype}")
    if alpha.dtype == torch.bool:
        a = alpha.float()
    elif alpha.dtype == torch.uint8:
        a = alpha.float() / 255.0
    elif alpha.is_floating_point():
        a = alpha.float().clamp(0.0, 1.0)
    else:
        raise InputError(f"mask: expected bool, uint8 or float, got {alpha.dtype}")
    box = foreground_crop_box(a, border_ratio)
    x0, y0, x1, _ = (int(v) for v in box)
    side = x1 - x0
    h, w = a.shape
    comp = img * a[..., None] + (1.0 - a[..., None])  # white background, [H, W, 3] in [0, 1]
    comp = comp.permute(2, 0, 1)  # [3, H, W]
    pad = (max(0, -x0), max(0, x0 + side - w), max(0, -y0), max(0, y0 + side - h))
    comp = F.pad(comp, pad, value=1.0)
    xs, ys = x0 + pad[0], y0 + pad[2]
    crop = comp[:, ys : ys + side, xs : xs + side].unsqueeze(0)
    crop = F.interpolate(crop, size=(canvas, canvas), mode="bicubic", align_corners=False, antialias=side > canvas)
    crop = crop.clamp(0.0, 1.0)
    out = F.interpolate(crop, size=(size, size), mode="bilinear", align_corners=False, antialias=True)[0]
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return ((out - mean) / std).contiguous(), box


def crop_intrinsics(K: torch.Tensor, crop_box: Sequence[float], size: int = 518) -> torch.Tensor:
    """Intrinsics `[.., 3, 3]` of the original image → those of the `size`² crop made by `preprocess_image`.

    f' = f·s, c' = (c − box_origin)·s with s = size/(x1 − x0) (pixel-edge convention, OpenCV).
    """
    check_shape(K, "[..., 3, 3]", "K")
    x0, y0, x1, y1 = (float(v) for v in crop_box)
    sx, sy = size / (x1 - x0), size / (y1 - y0)
    A = torch.tensor([[sx, 0.0, -x0 * sx], [0.0, sy, -y0 * sy], [0.0, 0.0, 1.0]], dtype=K.dtype, device=K.device)
    return A @ K


class DinoImageEncoder(nn.Module):
    """`main_image_encoder`: holds `model` (DINOv2) so keys read `main_image_encoder.model.*`.

    images `[N, 3, H, W]` (already ImageNet-normalised) -> tokens `[N, 1+P, D]` (CLS first), or `[N, P, D]`
    with `use_cls_token=False`.
    """

    def __init__(self, config: Union[Dinov2Config, Mapping[str, Any]], use_cls_token: bool = True) -> None:
        super().__init__()
        self.model = Dinov2Model(config)
        self.use_cls_token = use_cls_token

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        tokens = self.model(images.to(self.model.layernorm.weight.dtype))
        return tokens if self.use_cls_token else tokens[:, 1:]


class MultiViewConditioner(nn.Module):
    """The DiT condition: DINO tokens per view ⊕ Plücker ray embedding, views concatenated along tokens.

    With `multiview=True` (a `ray_proj = Linear(6, D)` exists; key `conditioner.ray_proj.*`):
        context = cat_v [DINO(I_v)_cls ; DINO(I_v)_patches + ray_proj(plücker_v)]  `[B, V·(1+P), D]`
        (the CLS token gets a zero ray embedding, i.e. nothing is added).
    With `multiview=False` (single-view Hunyuan3D-2.1 weights): only view `view_index` (default 0) is
    encoded, rays are ignored, context `[B, 1+P, D]`; `multiview` is False so callers can report it.
    `unconditional(context)` is all zeros of the same shape (CFG, no rays).
    """

    def __init__(
        self,
        dino_config: Union[Dinov2Config, Mapping[str, Any]],
        multiview: bool = False,
        use_cls_token: bool = True,
        view_index: int = 0,
    ) -> None:
        super().__init__()
        self.main_image_encoder = DinoImageEncoder(dino_config, use_cls_token=use_cls_token)
        cfg = self.main_image_encoder.model.config
        self.context_dim = cfg.hidden_size
        self.patch_size = cfg.patch_size
        self.image_size = cfg.image_size
        self.ray_proj: Optional[nn.Linear] = nn.Linear(6, cfg.hidden_size) if multiview else None
        self.view_index = view_index

    @property
    def multiview(self) -> bool:
        """True when the weights carry `ray_proj` (all views condition the DiT); False = single view."""
        return self.ray_proj is not None

    def patch_rays(self, K: torch.Tensor, w2c: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """Plücker rays per DINO patch `[V, P, 6]` for intrinsics `K [V, 3, 3]` of the DINO input image and
        camera-from-world `w2c [V, 4, 4]` (OpenCV, canonical world); uses `geometry.plucker`."""
        from rpg_cli.geometry.plucker import patch_ray_embedding

        return patch_ray_embedding(K, w2c, height, width, self.patch_size)

    def forward(
        self,
        images: torch.Tensor,
        rays: Optional[torch.Tensor] = None,
        view_index: Optional[int] = None,
    ) -> torch.Tensor:
        """Context tokens for the DiT.

        Args:
            images: `[V, 3, H, W]` or `[B, V, 3, H, W]` views from `preprocess_image` (normalised).
            rays: `[V, P, 6]` or `[B, V, P, 6]` Plücker (d, o × d) per patch, P = (H/14)·(W/14);
                required when `multiview`, ignored otherwise.
            view_index: the view used by a single-view conditioner (default `self.view_index`).

        Returns:
            context `[B, V·(1+P), D]` (multi-view) or `[B, 1+P, D]` (single view).
        """
        if images.ndim == 4:
            images = images.unsqueeze(0)
            if rays is not None and rays.ndim == 3:
                rays = rays.unsqueeze(0)
        check_shape(images, "[B, V, 3, H, W]", "images")
        b, v = images.shape[:2]
        if not self.multiview:
            idx = self.view_index if view_index is None else view_index
            if not -v <= idx < v:
                raise InputError(f"view_index: {idx} out of range for {v} views")
            return self.main_image_encoder(images[:, idx])
        tokens = self.main_image_encoder(images.flatten(0, 1))  # [B·V, 1+P, D]
        n_patch = tokens.shape[1] - (1 if self.main_image_encoder.use_cls_token else 0)
        if rays is None:
            raise InputError("rays: a multi-view conditioner needs Plücker rays for every view")
        check_shape(rays, f"[{b}, {v}, {n_patch}, 6]", "rays")
        emb = self.ray_proj(rays.to(tokens.dtype).flatten(0, 1))  # [B·V, P, D]
        if self.main_image_encoder.use_cls_token:
            emb = torch.cat([torch.zeros_like(emb[:, :1]), emb], dim=1)
        return (tokens + emb).reshape(b, -1, tokens.shape[-1])

    @staticmethod
    def unconditional(context: torch.Tensor) -> torch.Tensor:
        """The CFG unconditional context: zeros `[B, L, D]` of the same shape and dtype."""
        return torch.zeros_like(context)
