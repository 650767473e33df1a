"""Photo-consistency of cameras: do the views agree on the colour of the visual hull's surface?

Silhouettes leave many objects' cameras free: a blob, a bowl or an ellipsoid is coherent from almost anywhere
(`silhouette_poses.coherence_cost` stays near 0 px for every turn of the views by up to 45°). Their colours are
not: with the right cameras, a surface point seen by two views has one colour in both (under lighting fixed to
the object, as in a photo shoot or the real renders; a camera headlight breaks it only where the shading
changes). `tools/bench_photo_basin.py` measures it: on `../shared/data/real` the true cameras cost 0.035-0.052
(`photo_cost` defaults, 112 px) and every view turned away from them by 10° / 20° / 45° 0.050-0.065 / 0.069-0.081
/ 0.096-0.102, while the silhouette solution, 111-129° off, costs 0.072-0.117: the colours tell the truth apart
where the silhouettes cannot. The basin is narrow for a search, though: among the silhouette solver's refined
candidates (`silhouette_poses.orbit_pose_candidates`) the cheapest wrong ones cost 0.074, what the truth costs 20°
away, and re-ranking those candidates by the colours, or refining them on coherence + photo cost, measured worse
(8 of 28 real and test-split objects right within 20° instead of 10; the candidates start 40-130° from the truth).
So the reconstruct stage does not use it yet: it is the term a test-time refinement of cameras needs once they
start within about 15° of the truth (a network's, say).

For a hypothesis (cameras `[B, V]`) the cost is, over interior pixels p of every view j (a fixed subsample of
the mask) and every other view k:

    X = the point where p's ray enters the visual hull of the other views (first of `samples` depths within
        `margin_px` of every other mask, refined by `bisections` halvings)
    seen = X's projection lies in mask k and no point of the segment from camera k to X, up to
        `occlusion_slack` short of X, is in the hull (a coarse occlusion test of `occlusion_samples` points)

The hull bulges past the surface (a sphere seen from 4 views: median 0.06, 90th percentile 0.2 in the cube's
units), so even the true cameras compare colours a little off the surface and cost more than 0.
    cost = mean over seen (j, p, k) of ρ(|I_j(p) − I_k(π_k(X))|₁)

with the images blurred (σ = `blur_px`, so that the basin is not the texture's finest period), ρ the Cauchy-like
penalty r·log(1 + d/r), and `unseen_cost` for a hypothesis with no seen pair. Differentiable in the cameras
through the colour sampled in view k and the point X (its depth along the ray is held fixed), batched over
hypotheses like the coherence cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from rpg_cli.checks import check_shape
from rpg_cli.geometry.silhouette import outside_distance, sample_outside


@dataclass(frozen=True)
class PhotoProblem:
    """The fixed data of a photo-consistency score: blurred images, outside-distance maps, sampled pixels."""

    images: torch.Tensor  # [V, 3, H, W] float32, blurred
    dist_maps: torch.Tensor  # [V, H, W] float32, outside distance of each mask (pixels)
    pixels: torch.Tensor  # [V, P, 2] float32 (column, row) pixel centres inside each mask
    colours: torch.Tensor  # [V, P, 3] float32, the blurred colour at each pixel
    samples: int
    bisections: int
    occlusion_samples: int
    depth_span: float
    margin_px: float
    occlusion_slack: float
    robust: float
    unseen_cost: float


def _blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    if sigma <= 0:
        return images
    r = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-r, r + 1, dtype=images.dtype)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    C = images.shape[1]
    out = F.conv2d(F.pad(images, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    return F.conv2d(F.pad(out, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)


def interior_pixels(mask: torch.Tensor, count: int, erode_px: float = 2.0) -> torch.Tensor:
    """`[H, W]` bool -> `[count, 2]` (column, row) pixel centres evenly spaced over the raster order of the mask
    pixels at least `erode_px` inside it (all mask pixels where none are; repeated up to `count`)."""
    inner = mask & (outside_distance(~mask[None])[0] > erode_px)
    if int(inner.sum()) == 0:
        inner = mask
    rows, cols = inner.nonzero(as_tuple=True)
    if rows.numel() == 0:
        return torch.zeros(count, 2)
    pick = torch.linspace(0, rows.numel() - 1, count).round().long()
    return torch.stack([cols[pick], rows[pick]], -1).float() + 0.5


def make_photo_problem(images: torch.Tensor, masks: torch.Tensor, pixels: int = 64, blur_px: float = 1.5,
                       samples: int = 32, bisections: int = 3, occlusion_samples: int = 12,
                       depth_span: float = 1.8, margin_px: float = 1.0, occlusion_slack: float = 0.05,
                       robust: float = 0.1,
                       unseen_cost: float = 0.3) -> PhotoProblem:
    """images `[V, 3, H, W]` in [0, 1], masks `[V, H, W]` bool -> the problem (module doc for the knobs)."""
    check_shape(images, "[V, 3, H, W]", "images")
    V, _, H, W = images.shape
    check_shape(masks, f"[{V}, {H}, {W}]", "masks")
    imgs = _blur(images.float(), blur_px)
    pix = torch.stack([interior_pixels(masks[v].bool(), pixels) for v in range(V)])  # [V, P, 2]
    grid = torch.stack([pix[..., 0] / W * 2 - 1, pix[..., 1] / H * 2 - 1], -1)[:, :, None, :]  # [V, P, 1, 2]
    cols = F.grid_sample(imgs, grid, mode="bilinear", align_corners=False)[..., 0].transpose(1, 2)  # [V, P, 3]
    return PhotoProblem(imgs, outside_distance(masks.bool()).float(), pix, cols.contiguous(), samples, bisections,
                        occlusion_samples, depth_span, margin_px, occlusion_slack, robust, unseen_cost)


def _project(X: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor):
    """World points `[B, N, 3]`, one camera per batch (R `[B, 3, 3]`, t `[B, 3]`, K `[B, 3, 3]`) -> (u, v, z)
    each `[B, N]`."""
    xc = X @ R.transpose(1, 2) + t[:, None, :]
    z = xc[..., 2]
    zc = z.clamp(min=1e-3)
    u = K[:, None, 0, 0] * xc[..., 0] / zc + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * xc[..., 1] / zc + K[:, None, 1, 2]
    return u, v, z


def _outside(prob: PhotoProblem, k: int, u: torch.Tensor, v: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Outside distance (pixels, `silhouette.sample_outside`) of projections `[B, N]` into view k; points behind
    the camera count as far outside."""
    d = sample_outside(prob.dist_maps[k][None], torch.stack([u, v], -1).reshape(1, -1, 2)).reshape(u.shape)
    return torch.where(z > 1e-3, d, torch.full_like(d, 1e4))


def _max_outside(prob, R, t, K, X: torch.Tensor, views: list[int]) -> torch.Tensor:
    """Points `[B, N, 3]` -> `[B, N]` the largest outside distance over `views`."""
    out = X.new_zeros(X.shape[:2])
    for k in views:
        u, v, z = _project(X, R[:, k], t[:, k], K[:, k])
        out = torch.maximum(out, _outside(prob, k, u, v, z))
    return out


def photo_cost(prob: PhotoProblem, w2c: torch.Tensor, K: torch.Tensor, dist: torch.Tensor,
               return_seen: bool = False):
    """Cameras w2c `[B, V, 4, 4]`, K `[B, V, 3, 3]` (mask pixels), `dist [B, V]` (the depth about which rays are
    searched) -> cost `[B]` (module doc); with `return_seen`, also the fraction of (j, p, k) pairs seen `[B]`."""
    dt = prob.images.dtype
    w2c, K, dist = w2c.to(dt), K.to(dt), dist.to(dt)
    B, V = w2c.shape[:2]
    R, t = w2c[..., :3, :3], w2c[..., :3, 3]
    cen = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # [B, V, 3]
    pix = prob.pixels
    P = pix.shape[1]
    T = prob.samples
    H, W = prob.images.shape[-2:]
    total = torch.zeros(B, dtype=dt)
    count = torch.zeros(B, dtype=dt)
    for j in range(V):
        others = [k for k in range(V) if k != j]
        dcam = torch.stack([(pix[None, j, :, 0] - K[:, j, None, 0, 2]) / K[:, j, None, 0, 0],
                            (pix[None, j, :, 1] - K[:, j, None, 1, 2]) / K[:, j, None, 1, 1],
                            torch.ones(B, P, dtype=dt)], -1)  # [B, P, 3]
        dwld = dcam @ R[:, j]  # Rᵀ·d: [B, P, 3]
        with torch.no_grad():  # where each ray enters the hull of the other masks (its depth held fixed)
            ts = dist[:, j, None] + torch.linspace(-prob.depth_span, prob.depth_span, T, dtype=dt)  # [B, T]
            step = 2 * prob.depth_span / (T - 1)
            X = cen[:, j, None, None, :] + dwld[:, :, None, :] * ts[:, None, :, None]  # [B, P, T, 3]
            inside = _max_outside(prob, R, t, K, X.reshape(B, P * T, 3), others).reshape(B, P, T) <= prob.margin_px
            hit = inside.any(-1)
            first = inside.float().argmax(-1)  # [B, P]
            hi = torch.gather(ts, 1, first)  # inside
            lo = hi - step  # outside (or the span's start)
            for _ in range(prob.bisections):
                mid = 0.5 * (lo + hi)
                Xm = cen[:, j, None, :] + dwld * mid[..., None]
                ins = _max_outside(prob, R, t, K, Xm, others) <= prob.margin_px
                hi, lo = torch.where(ins, mid, hi), torch.where(ins, lo, mid)
            depth = hi
        Xs = cen[:, j, None, :] + dwld * depth[..., None]  # [B, P, 3], differentiable in the cameras
        for k in others:
            u, v, z = _project(Xs, R[:, k], t[:, k], K[:, k])
            with torch.no_grad():
                seen = hit & (_outside(prob, k, u, v, z) <= 0.5)
                # occlusion: a point of the hull between camera k and X (before X) hides it
                rest = [m for m in range(V) if m != k]
                frac = torch.linspace(0.0, 1.0, prob.occlusion_samples + 2, dtype=dt)[1:-1]  # [S]
                gap = Xs.detach() - cen[:, k, None, :]  # [B, P, 3]
                glen = gap.norm(dim=-1).clamp(min=1e-6)
                near = (glen - prob.depth_span * 2).clamp(min=0)[..., None]  # start no nearer than the span
                stop = glen[..., None] - prob.occlusion_slack  # the hull bulges past the surface
                s = (near + (stop - near).clamp(min=0) * frac) / glen[..., None]  # [B, P, S]
                Y = cen[:, k, None, None, :] + gap[:, :, None, :] * s[..., None]
                occl = (_max_outside(prob, R, t, K, Y.reshape(B, -1, 3), rest).reshape(B, P, -1)
                        <= prob.margin_px).any(-1)
                seen = seen & ~occl
            grid = torch.stack([u / W * 2 - 1, v / H * 2 - 1], -1)[:, :, None, :]  # [B, P, 1, 2]
            ck = F.grid_sample(prob.images[k][None].expand(B, -1, -1, -1), grid, mode="bilinear",
                               padding_mode="border", align_corners=False)[..., 0].transpose(1, 2)  # [B, P, 3]
            diff = (ck - prob.colours[None, j]).abs().sum(-1)
            r = prob.robust
            rho = r * torch.log1p(diff / r)
            total = total + (rho * seen).sum(-1)
            count = count + seen.sum(-1)
    cost = torch.where(count > 0, total / count.clamp(min=1), torch.full_like(total, prob.unseen_cost))
    if return_seen:
        return cost, count / (V * (V - 1) * P)
    return cost
