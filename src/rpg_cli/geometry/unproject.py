"""Depth-map unprojection and confidence/mask-based point selection (pure torch).

Conventions: OpenCV camera axes (x right, y down, z forward); extrinsics camera-from-world `w2c`
`[S, 3, 4]` or `[S, 4, 4]`; intrinsics `[S, 3, 3]` in pixels of the depth map's image. Pixel (u, v) =
(column, row) is sampled at (u + pixel_offset, v + pixel_offset): 0.5 is the project convention
(pixel centres, as `geometry.cameras` and `geometry.plucker`), 0.0 reproduces upstream VGGT's
`unproject_depth_map_to_point_map` exactly.
"""

from __future__ import annotations

import torch

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError


def _w2c_4x4(w2c: torch.Tensor, name: str = "w2c") -> torch.Tensor:
    if w2c.dim() != 3 or tuple(w2c.shape[-2:]) not in ((3, 4), (4, 4)):
        raise InputError(f"{name} must have shape [S, 3, 4] or [S, 4, 4], got {list(w2c.shape)}")
    if w2c.shape[-2] == 4:
        return w2c
    bottom = torch.zeros(w2c.shape[0], 1, 4, dtype=w2c.dtype, device=w2c.device)
    bottom[:, 0, 3] = 1.0
    return torch.cat([w2c, bottom], dim=1)


def depth_to_world_points(depth: torch.Tensor, w2c: torch.Tensor, intrinsics: torch.Tensor,
                          pixel_offset: float = 0.5) -> torch.Tensor:
    """depth `[S, H, W]` (or `[S, H, W, 1]`) z-depth, w2c `[S, 3|4, 4]`, K `[S, 3, 3]` -> world points `[S, H, W, 3]`.

    X_cam = d · K⁻¹ [u + off, v + off, 1]ᵀ, X_world = Rᵀ (X_cam − t). Non-finite depth gives non-finite points.
    """
    if depth.dim() == 4 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    check_shape(depth, "[S, H, W]", "depth")
    s, h, w = depth.shape
    m4 = _w2c_4x4(w2c)
    check_shape(m4, f"[{s}, 4, 4]", "w2c")
    check_shape(intrinsics, f"[{s}, 3, 3]", "intrinsics")
    dtype = depth.dtype if depth.is_floating_point() else torch.float32
    k_inv = torch.linalg.inv(intrinsics.to(torch.float64))
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64, device=depth.device) + pixel_offset,
                          torch.arange(w, dtype=torch.float64, device=depth.device) + pixel_offset, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # [H, W, 3]
    rays = torch.einsum("sij,hwj->shwi", k_inv, pix)  # z component is 1 for K with last row (0, 0, 1)
    cam = rays * depth.to(torch.float64)[..., None]
    r, t = m4[:, :3, :3].to(torch.float64), m4[:, :3, 3].to(torch.float64)
    world = torch.einsum("sji,shwj->shwi", r, cam - t[:, None, None, :])
    return world.to(dtype)


def _percentile(values: torch.Tensor, q: float) -> torch.Tensor:
    """Linear-interpolated percentile (numpy's default) of a 1-D tensor, float64 (selection, no full sort)."""
    v = values.reshape(-1).to(torch.float64)
    pos = (v.numel() - 1) * q / 100.0
    lo = int(pos)
    a = torch.kthvalue(v, lo + 1).values
    if lo + 1 >= v.numel() or pos == lo:
        return a
    b = torch.kthvalue(v, lo + 2).values
    return a + (b - a) * (pos - lo)


def select_points(world_points: torch.Tensor, conf: torch.Tensor, masks: torch.Tensor | None = None,
                  drop_percentile: float = 20.0, conf_threshold: float | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keep the reliable foreground pixels of S point maps.

    Args:
        world_points `[S, H, W, 3]`, conf `[S, H, W]` (higher = more reliable), masks `[S, H, W]` bool
        (foreground; None = all pixels). With `conf_threshold` None, the lowest `drop_percentile` % of
        the confidences of the (finite, in-mask) pixels over all views is dropped (kept: conf ≥ the
        percentile, as upstream's demos); otherwise pixels with conf ≥ `conf_threshold` are kept.

    Returns (points `[N, 3]`, conf `[N]`, view_index `[N]` int64, pixel `[N, 2]` int64 (column, row)),
    ordered by view, then row, then column. N may be 0.
    """
    check_shape(world_points, "[S, H, W, 3]", "world_points")
    s, h, w, _ = world_points.shape
    check_shape(conf, f"[{s}, {h}, {w}]", "conf")
    if masks is None:
        masks = torch.ones(s, h, w, dtype=torch.bool, device=world_points.device)
    check_shape(masks, f"[{s}, {h}, {w}]", "masks")
    if masks.dtype != torch.bool:
        raise InputError(f"masks must be a bool tensor, got {masks.dtype}")
    if not 0.0 <= float(drop_percentile) < 100.0:
        raise InputError(f"drop_percentile: must be in [0, 100), got {drop_percentile}")
    valid = masks & torch.isfinite(world_points).all(dim=-1) & torch.isfinite(conf)
    if conf_threshold is not None:
        keep = valid & (conf >= conf_threshold)
    elif bool(valid.any()) and drop_percentile > 0:
        thr = _percentile(conf[valid], float(drop_percentile))
        keep = valid & (conf.to(torch.float64) >= thr)
    else:
        keep = valid
    idx = keep.nonzero(as_tuple=False)  # [N, 3] (view, row, col), row-major order
    points = world_points[keep]
    return points, conf[keep], idx[:, 0], idx[:, [2, 1]]
