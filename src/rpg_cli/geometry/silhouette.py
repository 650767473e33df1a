"""Silhouette consistency at test time: the masks of the input views refine the cameras and carve the cloud.

Every surface point of the object projects inside every view's mask. A reconstruction's points and
cameras rarely satisfy this. Two torch functions use it (the masks' distance maps come from scipy):

- `refine_cameras`: per view, a small correction of the camera-from-world pose (rotation about the
  camera centre, translation) and of the focal length, found by a fixed number of Adam steps on
      own term     robust reprojection error of the view's own points onto the pixels they came from
                   (a camera consistent with its point map: PnP), and
      inside term  robust distance (pixels) from each other view's point to this view's mask,
      fusion term  (attached points) no other view's point in front of this view's depth surface
                   (free space: a saturating penalty, so points hidden behind it do not pull),
  + a small prior toward the starting camera. Points are either fixed (the point head's map: the
  cameras move to fit the cloud) or `attached` (depth × camera: a view's points are its depth along
  the refined rays, so they move with its camera; the own term is then zero and view 0 stays fixed as
  the gauge). Parameters are in pixel units (a step of 1 moves the object's image by about a pixel),
  so one learning rate suits every image size and depth.
- `silhouette_keep`: the points that project inside (dilated by a margin) every other view's mask.

Conventions: OpenCV axes, camera-from-world `w2c [V, 4, 4]`, intrinsics `[V, 3, 3]` in the mask's
pixels, pixel (column u, row v) centred at (u + 0.5, v + 0.5), masks `[V, H, W]` bool. Deterministic:
no randomness (subsampling takes evenly spaced points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError


def outside_distance(masks: torch.Tensor) -> torch.Tensor:
    """masks `[V, H, W]` bool -> `[V, H, W]` float32: Euclidean distance (pixels) from each pixel centre
    to the nearest mask pixel centre (0 inside the mask; H + W where a mask is empty)."""
    from scipy.ndimage import distance_transform_edt

    check_shape(masks, "[V, H, W]", "masks")
    out = []
    for m in masks.cpu().numpy().astype(bool):
        if not m.any():
            out.append(np.full(m.shape, float(sum(m.shape)), np.float32))
        else:
            out.append(distance_transform_edt(~m).astype(np.float32))
    return torch.from_numpy(np.stack(out))


def sample_outside(dist: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of distance maps `[V, H, W]` at pixel coordinates `uv [V, N, 2]` -> `[V, N]`;
    outside the image, the value at the nearest border pixel plus the distance to the image."""
    V, H, W = dist.shape
    u, v = uv[..., 0], uv[..., 1]
    uc, vc = u.clamp(0.5, W - 0.5), v.clamp(0.5, H - 0.5)
    beyond = torch.sqrt((u - uc) ** 2 + (v - vc) ** 2 + 1e-12) - 1e-6
    grid = torch.stack([uc / W * 2 - 1, vc / H * 2 - 1], -1)[:, :, None, :]  # align_corners=False
    val = F.grid_sample(dist[:, None].to(uv.dtype), grid, mode="bilinear", padding_mode="border",
                        align_corners=False)[:, 0, :, 0]
    return val + beyond


def _robust(x: torch.Tensor, scale: float) -> torch.Tensor:
    """Cauchy-like penalty of non-negative residuals (pixels): ~x for small x, grows as log beyond `scale`."""
    return scale * torch.log1p(x / scale)


def _skew(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack([z, -w[..., 2], w[..., 1], w[..., 2], z, -w[..., 0], -w[..., 1], w[..., 0], z],
                       -1).reshape(*w.shape[:-1], 3, 3)


def _rodrigues(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle `[..., 3]` -> rotation `[..., 3, 3]` (matrix exponential, exact at 0)."""
    return torch.linalg.matrix_exp(_skew(w))


@dataclass(frozen=True)
class RefineResult:
    w2c: torch.Tensor
    """`[V, 4, 4]` refined camera-from-world."""
    intrinsics: torch.Tensor
    """`[V, 3, 3]` refined intrinsics (focal scaled; principal point kept)."""
    points: torch.Tensor
    """`[N, 3]` the points after refinement (moved with their cameras when `attached`, else the input)."""
    inside_before: float
    """Fraction of (point, other view) pairs projecting inside the mask, before and after."""
    inside_after: float
    own_px_before: float
    """Median reprojection error (pixels) of the views' own points, before and after."""
    own_px_after: float


def _views_geometry(w2c, K, q, zc, r_px):
    """Corrected cameras from the pixel-unit parameters q `[V, 7]` (see refine_cameras): a unit of each moves
    the object's image by about one pixel (rotation, x/y shift at its centre; z shift and focal at its
    outline, `r_px` pixels from the centre)."""
    f = K[:, 0, 0]
    E = _rodrigues(q[:, :3] / f[:, None])
    R = E @ w2c[:, :3, :3]
    t = (E @ w2c[:, :3, 3:])[..., 0]
    t = t + torch.stack([q[:, 3] * zc / f, q[:, 4] * zc / f, q[:, 5] * zc / r_px], -1)
    scale = torch.exp(q[:, 6] / r_px)
    K2 = K.clone()
    K2[:, 0, 0] = K[:, 0, 0] * scale
    K2[:, 1, 1] = K[:, 1, 1] * scale
    return R, t, K2


def _project(P: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor):
    """P `[N, 3]` -> uv `[V, N, 2]`, z `[V, N]`."""
    xc = torch.einsum("vij,nj->vni", R, P) + t[:, None, :]
    z = xc[..., 2]
    zs = z.clamp(min=1e-4)
    u = K[:, None, 0, 0] * xc[..., 0] / zs + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * xc[..., 1] / zs + K[:, None, 1, 2]
    return torch.stack([u, v], -1), z


def _even(idx: torch.Tensor, k: int) -> torch.Tensor:
    if idx.numel() <= k:
        return idx
    return idx[torch.linspace(0, idx.numel() - 1, k).round().long()]


def refine_cameras(points: torch.Tensor, view_index: torch.Tensor, pixels: torch.Tensor, masks: torch.Tensor,
                   w2c: torch.Tensor, intrinsics: torch.Tensor, attached: bool = False, steps: int = 60,
                   lr: float = 1.0, focal: bool = True, prior: float = 0.02, robust_px: float = 3.0,
                   max_points: int = 1500, fusion: float = 0.05) -> RefineResult:
    """Refine every view's camera so that the cloud is consistent with the masks (module doc).

    Args:
        points `[N, 3]` world points; view_index `[N]` int, the view each point came from; pixels `[N, 2]`
        (column, row) int, its pixel there; masks `[V, H, W]` bool; w2c `[V, 4, 4]`; intrinsics `[V, 3, 3]`.
        attached: points are depth × camera (they move with their view's camera; view 0 is held fixed).
        steps, lr: Adam steps and learning rate (pixel units). focal: also refine each focal length.
        prior: weight of the squared parameters (pixels²) keeping the cameras near their start.
        robust_px: scale of the robust penalty. max_points: evenly spaced subsample of each view's points.
        fusion: attached points only: relative depth tolerance of the fusion term (0 = off): a saturating
            penalty g / (1 + g), g = (max(0, D_w − z_w(p)) / (fusion · D_w))², for another view's point p
            landing in front of view w's depth map D_w (its own points' depths) at π_w(p).
    """
    check_shape(points, "[N, 3]", "points")
    n = points.shape[0]
    check_shape(view_index, f"[{n}]", "view_index")
    check_shape(pixels, f"[{n}, 2]", "pixels")
    check_shape(masks, "[V, H, W]", "masks")
    V, H, W = masks.shape
    check_shape(w2c, f"[{V}, 4, 4]", "w2c")
    check_shape(intrinsics, f"[{V}, 3, 3]", "intrinsics")
    if masks.dtype != torch.bool:
        raise InputError(f"masks must be a bool tensor, got {masks.dtype}")
    if steps < 0:
        raise InputError(f"steps: must be ≥ 0, got {steps}")
    if view_index.numel() and (int(view_index.min()) < 0 or int(view_index.max()) >= V):
        raise InputError(f"view_index: must index the {V} views")
    dt = torch.float64
    w2c = w2c.to(dt)
    K = intrinsics.to(dt)
    P0 = points.to(dt)
    vi = view_index.long()
    pix = pixels.to(dt) + 0.5
    dist = outside_distance(masks).to(dt)
    # an evenly spaced subsample of each view's points keeps every step cheap
    sel = torch.cat([_even((vi == v).nonzero()[:, 0], max_points) for v in range(V)])
    P0s, vis, pixs = P0[sel], vi[sel], pix[sel]
    # camera-frame rays of the own pixels and depths (for attached points)
    xc0 = torch.einsum("nij,nj->ni", w2c[vis, :3, :3], P0s) + w2c[vis, :3, 3]
    depth = xc0[:, 2]
    zc = torch.stack([xc0[vis == v, 2].median() if bool((vis == v).any()) else torch.ones((), dtype=dt)
                      for v in range(V)])
    r_px = 0.3 * min(H, W)  # about an object's radius in an object-cut image
    other = vis[None, :] != torch.arange(V)[:, None]  # [V, N]: the (view, point) pairs of the inside term
    params = torch.zeros(V, 7, dtype=dt, requires_grad=True)
    free = torch.ones(V, 7, dtype=dt)
    if attached:
        free[0] = 0.0  # the gauge: the reference view's camera (and with it the frame) stays
    if not focal:
        free[:, 6] = 0.0
    opt = torch.optim.Adam([params], lr=lr)

    # attached: each view's depth map (its own points' depths, NaN elsewhere) for the fusion term
    dmap = torch.full((V, H, W), float("nan"), dtype=dt)
    if attached:
        z_all = torch.einsum("nj,nj->n", w2c[vi, 2, :3], P0) + w2c[vi, 2, 3]
        dmap[vi, pixels[:, 1].long(), pixels[:, 0].long()] = z_all

    def world_points(R, t, K2):
        if not attached:
            return P0s
        ray = torch.stack([(pixs[:, 0] - K2[vis, 0, 2]) / K2[vis, 0, 0],
                           (pixs[:, 1] - K2[vis, 1, 2]) / K2[vis, 1, 1], torch.ones_like(depth)], -1)
        cam = ray * depth[:, None]
        return torch.einsum("nji,nj->ni", R[vis], cam - t[vis])

    def losses(p):
        q = p * free
        R, t, K2 = _views_geometry(w2c, K, q, zc, r_px)
        P = world_points(R, t, K2)
        uv, z = _project(P, R, t, K2)
        d_out = sample_outside(dist, uv) + (z <= 1e-3).to(dt) * (H + W)
        own = (uv[vis, torch.arange(P.shape[0])] - pixs).norm(dim=-1)
        inside = (_robust(d_out, robust_px) * other).sum() / other.sum().clamp(min=1)
        own_l = _robust(own, robust_px).mean() if not attached else own.new_zeros(())
        fuse = own.new_zeros(())
        if attached and fusion > 0:  # depths agree where another view's point lands on this view's surface
            col, row = uv[..., 0].floor().long(), uv[..., 1].floor().long()
            ok = other & (col >= 0) & (col < W) & (row >= 0) & (row < H) & (z > 1e-3)
            d_ref = dmap[torch.arange(V)[:, None].expand_as(col), row.clamp(0, H - 1), col.clamp(0, W - 1)]
            ok = ok & torch.isfinite(d_ref)
            if bool(ok.any()):
                r = ((z - torch.nan_to_num(d_ref, nan=1.0)) / torch.nan_to_num(d_ref, nan=1.0).abs().clamp(min=1e-6))
                g = (r.clamp(max=0) / fusion) ** 2  # only free-space violations: p in front of w's surface
                fuse = robust_px * (g / (1 + g) * ok).sum() / ok.sum()
        return own_l + inside + fuse + prior * (q ** 2).mean(), (R, t, K2, P, d_out, own)

    with torch.no_grad():
        _, (_, _, _, _, d0, own0) = losses(params)
    for _ in range(steps):
        opt.zero_grad()
        loss, _ = losses(params)
        loss.backward()
        opt.step()
    with torch.no_grad():
        q = params * free
        R, t, K2 = _views_geometry(w2c, K, q, zc, r_px)
        _, (_, _, _, _, d1, own1) = losses(params)
        if attached:  # every point (not only the subsample) moves with its camera
            xc_all = torch.einsum("nij,nj->ni", w2c[vi, :3, :3], P0) + w2c[vi, :3, 3]
            ray = torch.stack([(pix[:, 0] - K2[vi, 0, 2]) / K2[vi, 0, 0],
                               (pix[:, 1] - K2[vi, 1, 2]) / K2[vi, 1, 1], torch.ones_like(xc_all[:, 2])], -1)
            P_out = torch.einsum("nji,nj->ni", R[vi], ray * xc_all[:, 2:3] - t[vi])
        else:
            P_out = P0
    w2c_out = torch.eye(4, dtype=dt).repeat(V, 1, 1)
    w2c_out[:, :3, :3], w2c_out[:, :3, 3] = R, t
    frac = lambda d: float(((d < 1.0) & other).sum() / other.sum().clamp(min=1))  # noqa: E731
    return RefineResult(w2c=w2c_out, intrinsics=K2, points=P_out.to(points.dtype), inside_before=frac(d0),
                        inside_after=frac(d1), own_px_before=float(own0.median()) if own0.numel() else 0.0,
                        own_px_after=float(own1.median()) if own1.numel() else 0.0)


def silhouette_keep(points: torch.Tensor, view_index: torch.Tensor, masks: torch.Tensor, w2c: torch.Tensor,
                    intrinsics: torch.Tensor, margin_px: float = 2.0) -> torch.Tensor:
    """`[N]` bool: the points that project within `margin_px` of every other view's mask (and in front of
    its camera). A point's own view is not tested (its pixel is in its mask by construction)."""
    check_shape(points, "[N, 3]", "points")
    n = points.shape[0]
    check_shape(view_index, f"[{n}]", "view_index")
    check_shape(masks, "[V, H, W]", "masks")
    V = masks.shape[0]
    check_shape(w2c, f"[{V}, 4, 4]", "w2c")
    check_shape(intrinsics, f"[{V}, 3, 3]", "intrinsics")
    if margin_px < 0:
        raise InputError(f"margin_px: must be ≥ 0, got {margin_px}")
    dt = torch.float64
    w2c = w2c.to(dt)
    uv, z = _project(points.to(dt), w2c[:, :3, :3], w2c[:, :3, 3], intrinsics.to(dt))
    d = sample_outside(outside_distance(masks).to(dt), uv)
    ok = (d <= margin_px) & (z > 1e-3)
    ok |= view_index.long()[None, :] == torch.arange(V)[:, None]
    return ok.all(0)
