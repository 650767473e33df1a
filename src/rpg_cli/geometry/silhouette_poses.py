"""Cameras from silhouettes alone: a global search for orbit poses that make the masks coherent.

`refine_cameras` (silhouette.py) corrects a camera by a few pixels; it cannot repair a pose that is tens of
degrees off, which is where CA-VGGT-tiny's cameras are. This module finds the poses from the masks.

Camera model (the one every rpg view set is rendered or shot with, method.md §6): each camera looks at the
origin of the canonical frame (Y-up), upright (zero roll: its x axis is horizontal), from azimuth `az` about +Y
(measured from +Z towards +X, as method.md §4's φ) and elevation `el` above the XZ plane, at a distance `dist`;
intrinsics `K` are given per view (in the masks' pixels) and each view may scale its focal by
exp(`log_scale`). View 0's azimuth is the gauge (0: the canonical frame's reference camera faces +Z, the centre
of §4's [−45°, 45°]); the scale's gauge is view 0's focal.

Silhouette coherence (Hernández, Schmitt & Cipolla, "Silhouette coherence for camera calibration under
circular motion", PAMI 2007): with the right cameras, every pixel of every mask sees the visual hull of the
other views: the ray through it passes through a point that projects inside every other mask. The cost of a
pose hypothesis is, over boundary pixels of every mask, the robust distance (pixels) by which the best point of
the pixel's ray misses the other masks:

    cost = mean_{view j, pixel p ∈ ∂mask_j} ρ( min_{t} Σ_{k≠j} D_k(π_k(c_j + t·ray_j(p))) )

with D_k the outside-distance map of mask k and ρ the Cauchy-like penalty of silhouette.py. It is zero for the
true poses (up to discretisation), piecewise smooth in the poses, and batched over hypotheses.

`solve_orbit_poses` scores a seeded set of random hypotheses (plus any given starts, e.g. the network's), keeps
the best, refines them by Adam on the cost and returns the best: deterministic for the same inputs.
Silhouettes cannot fix the azimuth of the whole set (the gauge) nor see through symmetric shapes (a sphere
is coherent from anywhere); the result reports the cost, so a caller can keep its own cameras when the
silhouettes say nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.geometry.silhouette import outside_distance

SOLVER_VERSION = 5
"""Bumped when `solve_orbit_poses` or the hull changes what they return (the reconstruct stage's cache key)."""


def orbit_w2c(az: torch.Tensor, el: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Orbit poses -> OpenCV camera-from-world `[..., 4, 4]` in the Y-up canonical frame.

    az, el (radians) and dist broadcast together. Centre c = dist·(cos el·sin az, sin el, cos el·cos az); the
    camera looks at the origin, x axis = forward × (+Y) (horizontal), y axis down."""
    az, el, dist = torch.broadcast_tensors(az, el, dist)
    ca, sa, ce, se = torch.cos(az), torch.sin(az), torch.cos(el), torch.sin(el)
    fwd = -torch.stack([ce * sa, se, ce * ca], -1)  # unit, towards the origin
    right = torch.stack([ca, torch.zeros_like(ca), -sa], -1)  # fwd × up / |·|, exact at every elevation
    down = torch.linalg.cross(fwd, right)
    R = torch.stack([right, down, fwd], -2)
    c = -fwd * dist[..., None]
    w2c = torch.zeros(*az.shape, 4, 4, dtype=az.dtype)
    w2c[..., :3, :3] = R
    w2c[..., :3, 3] = -(R @ c[..., None])[..., 0]
    w2c[..., 3, 3] = 1.0
    return w2c


def orbit_from_w2c(w2c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Camera-from-world `[..., 4, 4]` (Y-up) -> (az, el, dist) of its centre (the inverse of `orbit_w2c` for
    cameras that look at the origin)."""
    R, t = w2c[..., :3, :3], w2c[..., :3, 3:]
    c = (-R.transpose(-1, -2) @ t)[..., 0]
    d = c.norm(dim=-1).clamp(min=1e-9)
    return torch.atan2(c[..., 0], c[..., 2]), torch.asin((c[..., 1] / d).clamp(-1, 1)), d


def boundary_pixels(mask: torch.Tensor, count: int) -> torch.Tensor:
    """`[H, W]` bool -> `[≤count, 2]` (column, row) float pixel centres of the mask's inner boundary (mask
    pixels with a 4-neighbour outside it), evenly spaced over their raster order."""
    m = mask.bool()
    pad = F.pad(m[None, None].float(), (1, 1, 1, 1))[0, 0]
    inner = (pad[:-2, 1:-1] > 0) & (pad[2:, 1:-1] > 0) & (pad[1:-1, :-2] > 0) & (pad[1:-1, 2:] > 0)
    rows, cols = (m & ~inner).nonzero(as_tuple=True)
    if rows.numel() > count:
        pick = torch.linspace(0, rows.numel() - 1, count).round().long()
        rows, cols = rows[pick], cols[pick]
    return torch.stack([cols, rows], -1).to(torch.float64) + 0.5


@dataclass(frozen=True)
class OrbitProblem:
    """The fixed data of a solve: outside-distance maps, intrinsics, distances, boundary pixels."""

    dist_maps: torch.Tensor  # [V, H, W] float32
    K: torch.Tensor  # [V, 3, 3] float32
    dist: torch.Tensor  # [V] float32
    pixels: torch.Tensor  # [V, P, 2] float32 (padded by repeating)
    depth_span: float  # rays are sampled over dist ± depth_span
    samples: int  # points per ray
    robust_px: float
    unit_px: float  # mask pixels per pixel of the cost (masks cut finer than the reference size: its factor)


def make_problem(masks: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, pixels: int = 96,
                 samples: int = 24, depth_span: float = 1.8, robust_px: float = 3.0, unit_px: float = 1.0
                 ) -> OrbitProblem:
    """The fixed data of a solve from masks `[V, H, W]`, K `[V, 3, 3]` (mask pixels) and distances `[V]`.
    `unit_px`: mask pixels per pixel of the cost, so that masks cut `s` times finer than the reference size
    (with K in their pixels) score misses, the robust scale and the priors' balance in reference pixels."""
    check_shape(masks, "[V, H, W]", "masks")
    V = masks.shape[0]
    check_shape(K, f"[{V}, 3, 3]", "K")
    check_shape(dist, f"[{V}]", "dist")
    if masks.dtype != torch.bool:
        raise InputError(f"masks must be a bool tensor, got {masks.dtype}")
    if V < 2:
        raise InputError("silhouette poses need at least 2 views")
    pix = []
    for v in range(V):
        b = boundary_pixels(masks[v], pixels)
        if b.shape[0] == 0:
            raise InputError(f"view {v}: empty mask")
        reps = -(-pixels // b.shape[0])
        pix.append(b.repeat(reps, 1)[:pixels])
    return OrbitProblem(outside_distance(masks).to(torch.float32), K.to(torch.float32),
                        dist.to(torch.float32).clamp(min=depth_span + 0.05), torch.stack(pix).float(), depth_span,
                        samples, robust_px, float(unit_px))


HALF_FOV_RANGE = (math.radians(5.0), math.radians(35.0))  # the `bench` protocol's FOV range, halved


def reframe(dist: torch.Tensor, fov_shift: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A view framed as the `bench` protocol frames it (the bounding sphere of radius √3 fills the image) at
    distance `dist [V]`, seen with its half field of view changed by `fov_shift [B, V]` (radians; the result
    kept in 5°–35°) and still framed so -> (focal multiplier `[B, V]`, distance `[B, V]`): the camera moves
    along its axis and its focal changes so that the sphere keeps its image (tan h₀ / tan h, √3 / sin h)."""
    h0 = torch.asin((math.sqrt(3.0) / dist.clamp(min=math.sqrt(3.0) * 1.0001)).clamp(max=1.0))
    h = (h0 + fov_shift).clamp(*HALF_FOV_RANGE)
    return torch.tan(h0) / torch.tan(h), math.sqrt(3.0) / torch.sin(h)


def _ray_points_miss(prob: OrbitProblem, R, t, fx, fy, cx, cy, X: torch.Tensor) -> torch.Tensor:
    """World points X `[B, V, P, T, 3]` (from view j = dim 1) -> `[B, V, P, T]` the sum over the other views k
    of the outside distance (pixels) of X's projection into k."""
    B, V, P, T, _ = X.shape
    H, W = prob.dist_maps.shape[-2:]
    total = X.new_zeros(B, V, P, T)
    for k in range(V):
        others = [j for j in range(V) if j != k]
        Xk = X[:, others].reshape(B, -1, 3)
        xc = Xk @ R[:, k].transpose(1, 2) + t[:, k, None, :]
        z = xc[..., 2].clamp(min=1e-3)
        u = fx[:, k, None] * xc[..., 0] / z + cx[:, k, None]
        v = fy[:, k, None] * xc[..., 1] / z + cy[:, k, None]
        uc, vc = u.clamp(0.5, W - 0.5), v.clamp(0.5, H - 0.5)
        beyond = torch.sqrt((u - uc) ** 2 + (v - vc) ** 2 + 1e-12)
        grid = torch.stack([uc / W * 2 - 1, vc / H * 2 - 1], -1).reshape(1, -1, 1, 2)
        d = F.grid_sample(prob.dist_maps[k][None, None], grid, mode="bilinear", padding_mode="border",
                          align_corners=False).reshape(B, -1) + beyond
        total[:, others] = total[:, others] + d.reshape(B, V - 1, P, T)
    return total


def coherence_cost(prob: OrbitProblem, az: torch.Tensor, el: torch.Tensor, log_scale: torch.Tensor,
                   pixels: int | None = None, fov_shift: torch.Tensor | None = None) -> torch.Tensor:
    """Hypotheses az, el, log_scale `[B, V]` -> cost `[B]` (module doc). `pixels` uses only the first that many
    boundary pixels of each view (a cheaper score). `fov_shift [B, V]`: each view's half field of view
    changed at equal framing (`reframe`). The orbit cameras are scored by `camera_coherence_cost`."""
    B, V = az.shape
    dt = prob.dist_maps.dtype
    az, el, log_scale = az.to(dt), el.to(dt), log_scale.to(dt)
    fmul, dist = reframe(prob.dist, torch.zeros(B, V, dtype=dt) if fov_shift is None else fov_shift.to(dt))
    w2c = orbit_w2c(az, el, dist)  # [B, V, 4, 4]
    s = torch.exp(log_scale) * fmul
    focal = torch.tensor([[True, False, False], [False, True, False], [False, False, False]])
    K = prob.K * torch.where(focal, s[..., None, None], torch.ones((), dtype=dt))  # [B, V, 3, 3]: fx, fy scaled
    return camera_coherence_cost(prob, w2c, K, dist, pixels=pixels)


def camera_coherence_cost(prob: OrbitProblem, w2c: torch.Tensor, K: torch.Tensor, dist: torch.Tensor,
                          pixels: int | None = None) -> torch.Tensor:
    """The silhouette coherence of any cameras (module doc): w2c `[B, V, 4, 4]`, K `[B, V, 3, 3]` (mask pixels),
    `dist [B, V]` the depth about which each ray is searched -> cost `[B]`.

    Each ray is sampled at `prob.samples` depths over dist ± depth_span, then 8 more around its best sample (a
    finer minimum where a thin part passes). `prob.K` and `prob.dist` are not used here: a caller can score
    cameras that are not orbit cameras (the dataset's, say) on the same masks and boundary pixels."""
    dt = prob.dist_maps.dtype
    w2c, K, dist = w2c.to(dt), K.to(dt), dist.to(dt)
    B, V = w2c.shape[:2]
    R, t = w2c[..., :3, :3], w2c[..., :3, 3]
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]  # [B, V]
    pix = prob.pixels if pixels is None else prob.pixels[:, :pixels]
    P = pix.shape[1]
    dcam = torch.stack([(pix[None, :, :, 0] - cx[..., None]) / fx[..., None],
                        (pix[None, :, :, 1] - cy[..., None]) / fy[..., None],
                        torch.ones(B, V, P, dtype=dt)], -1)  # [B, V, P, 3]
    dwld = (dcam @ R).contiguous()  # Rᵀ·d per ray: [B, V, P, 3]
    cen = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # [B, V, 3]
    T = prob.samples
    step = 2 * prob.depth_span / (T - 1)
    ts = dist[..., None] + torch.linspace(-prob.depth_span, prob.depth_span, T, dtype=dt)  # [B, V, T]
    X = cen[:, :, None, None, :] + dwld[:, :, :, None, :] * ts[:, :, None, :, None]
    with torch.no_grad():
        best = _ray_points_miss(prob, R, t, fx, fy, cx, cy, X).argmin(dim=-1)  # [B, V, P]
    fine = torch.linspace(-step, step, 8, dtype=dt)
    tf = torch.gather(ts, 2, best)[..., None] + fine  # [B, V, P, 8]
    Xf = cen[:, :, None, None, :] + dwld[:, :, :, None, :] * tf[..., None]
    miss = _ray_points_miss(prob, R, t, fx, fy, cx, cy, Xf).min(dim=-1).values  # [B, V, P]
    r = prob.robust_px
    return (r * torch.log1p(miss / (prob.unit_px * r))).mean(dim=(1, 2))


def hull_points(mask: torch.Tensor, K: torch.Tensor, count: int = 64) -> torch.Tensor:
    """`[H, W]` mask, `[3, 3]` intrinsics -> `[count, 3]` float32 camera-frame ray directions (z = 1) of the
    vertices of the convex hull of the mask's pixel squares (repeated to `count`; a hull with more vertices
    keeps evenly spaced ones). The silhouette cone's tangent planes through any line outside it touch it
    along these rays."""
    from scipy.spatial import ConvexHull

    m = mask.bool()
    if not bool(m.any()):
        raise InputError("empty mask")
    # the hull's vertices are corners of boundary pixels (an inner pixel's corners lie between its
    # neighbours'): only those are handed to Qhull, sorted and without repeats (fine masks have many pixels)
    pad = F.pad(m[None, None].float(), (1, 1, 1, 1))[0, 0]
    inner = (pad[:-2, 1:-1] > 0) & (pad[2:, 1:-1] > 0) & (pad[1:-1, :-2] > 0) & (pad[1:-1, 2:] > 0)
    rows, cols = (m & ~inner).nonzero(as_tuple=True)
    c = torch.cat([torch.stack([cols + dx, rows + dy], -1) for dx in (0, 1) for dy in (0, 1)]).numpy()
    corners = torch.from_numpy(np.unique(c, axis=0)).double()
    try:
        verts = corners[torch.from_numpy(ConvexHull(corners.numpy()).vertices)]
    except Exception:  # degenerate (a line of pixels): every corner
        verts = corners
    if verts.shape[0] > count:
        verts = verts[torch.linspace(0, verts.shape[0] - 1, count).round().long()]
    verts = verts.repeat(-(-count // verts.shape[0]), 1)[:count]
    K = K.double()
    ray = torch.stack([(verts[:, 0] - K[0, 2]) / K[0, 0], (verts[:, 1] - K[1, 2]) / K[1, 1],
                       torch.ones(count, dtype=torch.float64)], -1)
    return ray.float()


def tangency_cost(rays: torch.Tensor, dist: torch.Tensor, az: torch.Tensor, el: torch.Tensor,
                  excluded: float = 0.1, fov_shift: torch.Tensor | None = None) -> torch.Tensor:
    """Epipolar tangency residual of hypotheses az, el `[B, V]` -> `[B]` (radians, mean over view pairs).

    For cameras j, k the planes through their baseline that touch silhouette cone j must be the ones that
    touch cone k. Each plane is an angle ψ about the baseline, measured from the plane through the baseline
    and the origin (which both cameras look at, so the angle is common); the residual is |ψmin_j − ψmin_k| +
    |ψmax_j − ψmax_k| over the hull rays `rays [V, Q, 3]` (`hull_points`). Exact for perspective cameras, and
    cheap enough to rank a few hundred thousand hypotheses before `coherence_cost` refines the best. A pair
    whose epipole falls inside a silhouette (angles spanning more than ±80°) cannot be scored and counts
    `excluded` (about a random pair's residual), so that the search does not seek such pairs out; so does a
    pair of cameras at one place (no baseline: every plane would measure 0, a perfect score for a degenerate
    set of views, which an exhaustive grid of hypotheses finds at once).
    `fov_shift [B, V]`: each view's half field of view changed at equal framing (`reframe`)."""
    B, V = az.shape
    fmul, d = reframe(dist.to(az.dtype), torch.zeros_like(az) if fov_shift is None else fov_shift)
    w2c = orbit_w2c(az, el, d)
    R = w2c[..., :3, :3]
    cen = -(R.transpose(-1, -2) @ w2c[..., :3, 3:])[..., 0]  # [B, V, 3]
    rays = rays.to(az.dtype)
    cost = az.new_zeros(B)
    pairs = 0
    lim = math.tan(math.radians(80.0))
    for j in range(V):
        for k in range(j + 1, V):
            gap = cen[:, k] - cen[:, j]
            base = F.normalize(gap, dim=-1)
            to0 = -cen[:, j]
            u1 = F.normalize(to0 - (to0 * base).sum(-1, keepdim=True) * base, dim=-1)
            u2 = torch.linalg.cross(base, u1)
            lo, hi, ok = [], [], gap.norm(dim=-1) > 1e-6 * cen[:, j].norm(dim=-1)
            for v in (j, k):
                # (Rᵀ ray)·u = ray·(R u): one small matrix product per view instead of rotating every ray
                # a focal × m divides the rays' x, y by m
                a1, a2 = (R[:, v] @ u1[..., None])[..., 0], (R[:, v] @ u2[..., None])[..., 0]
                m = fmul[:, v, None]
                x = (a1[:, :2] / m) @ rays[v, :, :2].T + a1[:, 2:]  # [B, Q]
                y = (a2[:, :2] / m) @ rays[v, :, :2].T + a2[:, 2:]
                ratio = y / x.clamp(min=1e-6)  # tan ψ, monotonic in ψ on the front half
                ok &= (x.amin(-1) > 0) & (ratio.abs().amax(-1) < lim)
                lo.append(torch.atan(ratio.amin(-1)))
                hi.append(torch.atan(ratio.amax(-1)))
            r = (lo[0] - lo[1]).abs() + (hi[0] - hi[1]).abs()
            cost = cost + torch.where(ok, r, torch.full_like(r, excluded))
            pairs += 1
    return cost / pairs


def elevation_prior_nll(el: torch.Tensor) -> torch.Tensor:
    """−log p(el) (up to a constant) of the elevation prior: camera centres area-uniform on the sphere with
    three quarters of them above the horizon (the `bench` protocol's remap, which is also how objects are
    photographed): p ∝ cos(el)·(½ below, 3/2 above), the step smoothed over ±3°."""
    above = torch.sigmoid(el / math.radians(3.0))
    return -torch.log(torch.cos(el).clamp(min=1e-3)) - torch.log(0.5 + above)


def sample_elevations(n: int, v: int, generator: torch.Generator) -> torch.Tensor:
    """`[n, v]` elevations (radians) drawn from the prior of `elevation_prior_nll` (exactly its unsmoothed
    form: u ~ U[0, 1), remapped as the `bench` protocol, el = arccos(1 − 2u) − π/2)."""
    u = torch.rand(n, v, generator=generator, dtype=torch.float64)
    u = torch.where(u < 0.25, 2 * u, 2 / 3 * u + 1 / 3)
    return torch.arccos(1 - 2 * u) - math.pi / 2


@dataclass(frozen=True)
class OrbitSolution:
    az: torch.Tensor  # [V] radians (az[0] = the gauge)
    el: torch.Tensor  # [V]
    log_scale: torch.Tensor  # [V] (0 for view 0)
    w2c: torch.Tensor  # [V, 4, 4] float64
    K: torch.Tensor  # [V, 3, 3] float64, focal scaled
    cost: float  # coherence cost (robust pixels) of the solution, with the prior's term
    start_cost: float | None  # the same for the first given start (e.g. the network's cameras), if any


def _adam(params: list[torch.Tensor], objective, steps: int, lr: float, betas=(0.9, 0.999), eps: float = 1e-8
          ) -> list[torch.Tensor]:
    """`steps` Adam steps (Kingma & Ba) minimising `objective(*params).sum()` -> the final parameters.

    Written out (a few tensor ops) rather than torch.optim.Adam, whose construction imports torch._dynamo:
    seconds of a cold run's time for a handful of parameters."""
    ps = [x.detach().clone().requires_grad_(True) for x in params]
    m = [torch.zeros_like(x) for x in ps]
    v = [torch.zeros_like(x) for x in ps]
    b1, b2 = betas
    for i in range(1, steps + 1):
        grads = torch.autograd.grad(objective(*ps).sum(), ps, allow_unused=True)
        with torch.no_grad():
            for x, g, mi, vi in zip(ps, grads, m, v):
                if g is None:
                    continue
                mi.mul_(b1).add_(g, alpha=1 - b1)
                vi.mul_(b2).addcmul_(g, g, value=1 - b2)
                step = lr * mi / (1 - b1**i) / ((vi / (1 - b2**i)).sqrt() + eps)
                x.sub_(step)
    return [x.detach() for x in ps]


def solve_orbit_poses(masks: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, starts: torch.Tensor | None = None,
                      **search) -> OrbitSolution:
    """The least-cost orbit poses of V views from their masks: the first of `orbit_pose_candidates` (same
    arguments)."""
    return orbit_pose_candidates(masks, K, dist, starts, **search)[0]


def orbit_pose_candidates(masks: torch.Tensor, K: torch.Tensor, dist: torch.Tensor,
                          starts: torch.Tensor | None = None, az0: float = 0.0, hypotheses: int = 32768,
                          tangent_keep: int = 128, tangent_steps: int = 60, keep: int = 16, steps: int = 30,
                          prior: float = 0.05, scale_prior: float = 1.0, fov: bool = True, seed: int = 0,
                          lr_deg: float = 2.0, rank_pixels: int | None = 32, flip_keep: int = 0,
                          flip_steps: int = 20, flip_rounds: int = 1, unit_px: float = 1.0
                          ) -> list[OrbitSolution]:
    """Search the orbit poses of V views from their masks (module doc) -> every refined survivor, least cost
    first (ties in their search order).

    Stages: `hypotheses` random (az, el) sets are ranked by `tangency_cost` (+ the prior); the best
    `tangent_keep` (and every given start) are refined by `tangent_steps` Adam steps on it; the best `keep` of
    those, ranked by `coherence_cost` on `rank_pixels` boundary pixels per view, are refined by `steps` Adam
    steps on the full coherence cost (with each view's field of view free, `fov`, and its focal scale, view 0's
    fixed) and the best is returned. Ranking the survivors by the cost the last stage minimises, rather than by
    tangency, and keeping 16 rather than 8 were measured on 25 test-split renders (`tools/bench_orbit_cost.py`:
    16 of 20 wrong solutions were search failures, the true cameras costing less): 9 right (≤ 20° relative
    rotation error) instead of 5 at ~15 % more time. 60 coherence steps rather than 30 (on masks cut 4× finer)
    were measured and not taken: 10 right instead of 9 and none lost, the solutions' median cost 0.034 -> 0.018 px
    (below the true cameras' 0.020), but the wrong ones move to other wrong minima and the clouds got worse
    (`tools/bench_recon.py` F@0.1 0.595 -> 0.572 on those 25, completeness 0.168 -> 0.211 on the real objects:
    a car's mirror-image solution, 176° off but with the right hull, became a 104° one), at 1.8 -> 3.0 s.

    Args:
        masks `[V, H, W]` bool; K `[V, 3, 3]` intrinsics in mask pixels; dist `[V]` camera distances.
        starts `[S, V, 2]` optional (az, el) hypotheses (e.g. the network's cameras), shifted so that view 0's
            az is the gauge; they go through every stage.
        az0: view 0's azimuth (the gauge). prior: weight of the elevation prior (`elevation_prior_nll`, mean
            over views; the random elevations are drawn from it too): where the silhouettes are coherent
            from several configurations it prefers cameras above the horizon. scale_prior: weight of the
            squared log focal scales (pixels per unit²). fov: also refine each view's field of view at equal
            framing (`reframe`: the camera distance and focal change together, from the `dist` given).
            seed: the random hypotheses' generator seed.
        lr_deg: Adam's step in degrees (and in log scale × 1/57).
        rank_pixels: rank the tangency stage's survivors for the coherence stage by the coherence cost on this
            many boundary pixels per view (None: by their tangency cost).
        flip_keep, flip_steps, flip_rounds: after the coherence stage, the best `flip_keep` solutions each
            with every set of up to three views (not view 0) turned by 180° about +Y (`azimuth_flips`) are
            refined by `flip_steps` more steps and join the candidates; each further round flips the best of
            the last round's (0: no flip stage).
        unit_px: mask pixels per pixel of the cost (`make_problem`): masks cut `unit_px` times finer than the
            reference size, with K and the priors' balance as at that size.
    """
    prob = make_problem(masks, K, dist, unit_px=unit_px)
    V = masks.shape[0]
    dt = torch.float32
    g = torch.Generator().manual_seed(int(seed))
    az = torch.rand(hypotheses, V, generator=g, dtype=torch.float64).to(dt) * (2 * math.pi)
    el = sample_elevations(hypotheses, V, g).to(dt)
    n_starts = 0
    if starts is not None:
        check_shape(starts, f"[S, {V}, 2]", "starts")
        st = starts.to(dt)
        n_starts = st.shape[0]
        az = torch.cat([st[..., 0] - st[:, :1, 0], az])
        el = torch.cat([st[..., 1], el])
    az[:, 0] = 0.0  # view 0 is the gauge (az0 is added at the end)
    free = torch.ones(V, dtype=dt)
    free[0] = 0.0
    rays = torch.stack([hull_points(masks[v], prob.K[v]) for v in range(V)])
    px = float(prob.K[:, 0, 0].mean()) / prob.unit_px  # radians of tangency -> (cost) pixels, about

    def tangent(a, e, g):  # g fixed per hypothesis: a free field of view lets the search drift to extremes
        return (tangency_cost(rays, prob.dist, a * free, e, fov_shift=g) * px
                + prior * elevation_prior_nll(e).mean(-1))

    def coherent(a, e, g, lsc, pixels=None):
        return (coherence_cost(prob, a * free, e, lsc * free, pixels=pixels, fov_shift=g if fov else None)
                + prior * elevation_prior_nll(e).mean(-1) + scale_prior * (lsc * free).pow(2).mean(-1) * px)

    def best_of(score, k):
        order = torch.argsort(score, stable=True)
        if n_starts:
            order = torch.cat([torch.arange(n_starts), order[order >= n_starts]])
        return order[:k + n_starts]

    def adam(params, objective, n):
        return _adam(params, objective, n, lr=math.radians(lr_deg))

    # the search keeps the given framing (drawing random fields of view too, or freeing them here, was
    # measured worse: the hypotheses thin out, or drift to extreme views); the coherence stage frees them
    gs = torch.zeros_like(az)
    with torch.no_grad():
        score = torch.cat([tangent(az[i:i + 8192], el[i:i + 8192], gs[i:i + 8192])
                           for i in range(0, az.shape[0], 8192)])
        start_cost = float(coherent(az[:1], el[:1], gs[:1], torch.zeros_like(az[:1]))) if n_starts else None
    pick = best_of(score, tangent_keep)
    gs = gs[pick]
    az, el = adam([az[pick], el[pick]], lambda a, e: tangent(a, e, gs), tangent_steps)
    ls = torch.zeros_like(az)
    with torch.no_grad():
        score = (tangent(az, el, gs) if rank_pixels is None else
                 torch.cat([coherent(az[i:i + 64], el[i:i + 64], gs[i:i + 64], ls[i:i + 64], pixels=rank_pixels)
                            for i in range(0, az.shape[0], 64)]))
    n_starts = min(n_starts, 1)  # the first start (kept at index 0) goes on
    pick = best_of(score, keep)
    az, el, gs, ls = adam([az[pick], el[pick], gs[pick], ls[pick]], coherent, steps)
    flips = azimuth_flips(V).to(dt) * math.pi  # [Fl, V]
    n_f = flips.shape[0]
    seen = 0  # hypotheses before this index have been flipped already
    for _ in range(flip_rounds if flip_keep > 0 else 0):
        # the best few not yet flipped, each with views turned half-way round the orbit, refined again
        with torch.no_grad():
            order = torch.argsort(coherent(az, el, gs, ls), stable=True)
        top = order[order >= seen][:flip_keep]
        seen = az.shape[0]
        fa = (az[top, None, :] + flips[None]).reshape(-1, V)
        rep = lambda x: x[top].repeat_interleave(n_f, 0)  # noqa: E731
        fa, fe, fg, fl = adam([fa, rep(el), rep(gs), rep(ls)], coherent, flip_steps)
        az, el, gs, ls = (torch.cat([a, b]) for a, b in ((az, fa), (el, fe), (gs, fg), (ls, fl)))
    out = []
    with torch.no_grad():
        final = coherent(az, el, gs, ls)
        for i in torch.argsort(final, stable=True).tolist():
            a_i = torch.remainder(az[i] * free + az0 + math.pi, 2 * math.pi) - math.pi
            e_i, l_i = el[i], ls[i] * free
            fmul, d_i = reframe(prob.dist.double(), (gs[i] if fov else torch.zeros_like(gs[i])).double()[None])
            w2c = orbit_w2c(a_i.double(), e_i.double(), d_i[0])
            K2 = prob.K.double().clone()
            m = fmul[0] * torch.exp(l_i.double())
            K2[:, 0, 0] *= m
            K2[:, 1, 1] *= m
            out.append(OrbitSolution(a_i.double(), e_i.double(), l_i.double(), w2c, K2, float(final[i]), start_cost))
    return out


def azimuth_flips(v: int, max_views: int = 3) -> torch.Tensor:
    """`[F, v]` 0/1 rows: every non-empty set of at most `max_views` views other than view 0 (the gauge), the
    views a hypothesis turns by 180° about +Y. Two views half an orbit apart see mirror silhouettes of a
    shape with a mirror plane (a car, a wedge, a table), so a search that lands one view on the wrong side
    stays there: the coherence cost rises between the two."""
    from itertools import combinations

    rows = [[1 if j in c else 0 for j in range(v)]
            for n in range(1, min(max_views, v - 1) + 1) for c in combinations(range(1, v), n)]
    return torch.tensor(rows, dtype=torch.int64).reshape(-1, v)


def hull_depth_interval(masks: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor, samples: int = 64,
                        bisections: int = 6, depth_span: float = 1.8, margin_px: float = 1.0,
                        carve_masks: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each mask pixel's ray passes through the visual hull of the other views' masks.

    masks `[V, H, W]` bool, w2c `[V, 4, 4]`, K `[V, 3, 3]` (mask pixels) -> (z_in, z_out) `[V, H, W]` float32:
    the camera depths (z, OpenCV) where the ray enters and leaves the set of points that project within
    `margin_px` of every other mask: the first and last of `samples` points over the camera distance ±
    `depth_span` that do, each then refined by `bisections` halvings of the step before (after) it; NaN
    outside the mask or where the ray misses the hull. Every surface point the view sees lies in
    [z_in, z_out]. `carve_masks` `[V, sH, sW]`: the same masks cut `s` times finer (the segment stage's
    silhouette masks) carve the hull instead, `margin_px` then counting their pixels; the rays stay those of
    `masks`' pixels."""
    check_shape(masks, "[V, H, W]", "masks")
    V, H, W = masks.shape
    check_shape(w2c, f"[{V}, 4, 4]", "w2c")
    check_shape(K, f"[{V}, 3, 3]", "K")
    w2c = w2c.double()
    K = K.double()
    Kc, Hc, Wc = K, H, W  # the masks that carve, and their pixels
    if carve_masks is not None:
        check_shape(carve_masks, f"[{V}, H, W]", "carve_masks")
        Hc, Wc = carve_masks.shape[-2:]
        Kc = K.clone()
        Kc[:, :2] *= Wc / W
    dmap = outside_distance(masks if carve_masks is None else carve_masks)
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    cen = -(R.transpose(1, 2) @ t[..., None])[..., 0]
    dist = cen.norm(dim=-1)
    z_in = torch.full((V, H, W), float("nan"))
    z_out = torch.full((V, H, W), float("nan"))
    for j in range(V):
        rows, cols = masks[j].nonzero(as_tuple=True)
        if rows.numel() == 0:
            continue
        dcam = torch.stack([(cols + 0.5 - K[j, 0, 2]) / K[j, 0, 0], (rows + 0.5 - K[j, 1, 2]) / K[j, 1, 1],
                            torch.ones(rows.numel(), dtype=torch.float64)], -1)
        dwld = dcam @ R[j]

        def inside(z: torch.Tensor) -> torch.Tensor:  # z [N, T] -> [N, T] bool
            X = cen[j] + dwld[:, None, :] * z[..., None]
            ok = torch.ones(z.shape, dtype=torch.bool)
            for k in range(V):
                if k == j:
                    continue
                xc = X @ R[k].T + t[k]
                zk = xc[..., 2]
                u = Kc[k, 0, 0] * xc[..., 0] / zk.clamp(min=1e-6) + Kc[k, 0, 2]
                v = Kc[k, 1, 1] * xc[..., 1] / zk.clamp(min=1e-6) + Kc[k, 1, 2]
                ci, ri = u.floor().long(), v.floor().long()
                seen = (zk > 1e-3) & (ci >= 0) & (ci < Wc) & (ri >= 0) & (ri < Hc)
                ok &= seen & (dmap[k][ri.clamp(0, Hc - 1), ci.clamp(0, Wc - 1)] <= margin_px)
            return ok

        zs = (dist[j] + torch.linspace(-depth_span, depth_span, samples, dtype=torch.float64)).clamp(min=1e-3)
        step = float(zs[1] - zs[0])
        ins = inside(zs.expand(rows.numel(), samples))
        hit = ins.any(-1)
        first = ins.float().argmax(-1)
        last = samples - 1 - ins.flip(-1).float().argmax(-1)
        # bisect [outside, inside] before the first and [inside, outside] after the last inside sample
        lo_in, hi_in = zs[first] - step, zs[first]
        lo_out, hi_out = zs[last], zs[last] + step
        for _ in range(bisections):
            mid_in, mid_out = (lo_in + hi_in) / 2, (lo_out + hi_out) / 2
            res = inside(torch.stack([mid_in, mid_out], -1))
            lo_in, hi_in = torch.where(res[:, 0], lo_in, mid_in), torch.where(res[:, 0], mid_in, hi_in)
            lo_out, hi_out = torch.where(res[:, 1], mid_out, lo_out), torch.where(res[:, 1], hi_out, mid_out)
        nan = torch.full_like(hi_in, float("nan"))
        z_in[j, rows, cols] = torch.where(hit, hi_in, nan).float()
        z_out[j, rows, cols] = torch.where(hit, lo_out, nan).float()
    return z_in, z_out


ASSUMED_FOV_DEG = 48.0
"""The field of view assumed for every view when nothing says otherwise: the median of the `bench` protocol's
(FOV in [10°, 70°] with 1/r² uniform), with which real objects are rendered."""


def framing_cameras(original_sizes, boxes, size: tuple[int, int], fov_deg: float = ASSUMED_FOV_DEG
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics in the cut images and camera distances of views framed as the `bench` protocol frames
    them: the bounding sphere of the canonical cube (radius √3) exactly fills the original image's width.

    original_sizes `[V, 2]` (height, width) of the files; boxes `[V, 4]` the crop boxes (file pixels) that
    cut each into the `size` = (H, W) input -> (K `[V, 3, 3]`, dist `[V]`) float64: focal (W₀/2)/tan(fov/2)
    with the principal point at the file's centre, mapped through the box; dist = √3 / sin(fov/2)."""
    from rpg_cli.geometry.crop import box_affine

    H, W = (int(x) for x in size)
    half = math.radians(fov_deg) / 2
    Ks = []
    for (h0, w0), box in zip(np.asarray(original_sizes, np.float64), np.asarray(boxes, np.float64)):
        f0 = (w0 / 2) / math.tan(half)
        K0 = torch.tensor([[f0, 0.0, w0 / 2], [0.0, f0, h0 / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
        Ks.append(box_affine(box, W, H) @ K0)
    dist = torch.full((len(Ks),), math.sqrt(3.0) / math.sin(half), dtype=torch.float64)
    return torch.stack(Ks), dist


def _weighted_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Row-wise weighted median: x, w `[A, N]` -> `[A]` (the smallest x with half the weight at or below it)."""
    xs, order = x.sort(1)
    cw = w.expand_as(x).gather(1, order).cumsum(1)
    k = (cw < 0.5 * cw[:, -1:]).sum(1, keepdim=True).clamp(max=x.shape[1] - 1)
    return xs.gather(1, k)[:, 0]


def fit_depth_to_intervals(depth: torch.Tensor, z_in: torch.Tensor, z_out: torch.Tensor, rim_weight: float = 2.0,
                           thickness_scale: float = 0.1, coarse: int = 48, fine: int = 24
                           ) -> tuple[float, float, float, float]:
    """The affine map z = a·depth + b (a > 0) of one view's depths `[N]` onto the visual hull: close to the
    hull's entry depth z_in where the hull is thin (there the entry is the surface), and inside the
    intervals [z_in, z_out] `[N]` everywhere -> (a, b, rim residual, fraction inside). Where the hull is
    loose everywhere, the intervals leave the scale a free and the rim term leans it toward the entry depths
    (a flatter map): the fused points then sit between the hull's entry and the network's depth.

    cost(a, b) = Σ dist(a·d + b, [z_in, z_out]) + `rim_weight` · Σ w·|a·d + b − z_in|, w = 1 / (1 + thickness /
    `thickness_scale`). Both terms are sums of |b − ·| (dist to an interval = ½|b − lo| + ½|b − hi| − const),
    so for a fixed a the best b is a weighted median of the bounds; a is searched on a log grid (×/÷ 4 about
    the ratio of the medians), then refined. The rim residual is the w-weighted mean |a·d + b − z_in|."""
    d, lo_z, hi_z = depth.double(), z_in.double(), z_out.double()
    if d.numel() == 0:
        return 1.0, 0.0, 0.0, 1.0
    w = 1.0 / (1.0 + (hi_z - lo_z).clamp(min=0) / thickness_scale)
    weights = torch.cat([0.5 + rim_weight * w, torch.full_like(w, 0.5)])[None]

    def best_b(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # a [A] -> b [A], cost [A]
        lo, hi = lo_z[None] - a[:, None] * d[None], hi_z[None] - a[:, None] * d[None]
        b = _weighted_median(torch.cat([lo, hi], 1), weights)
        x = b[:, None]
        cost = ((lo - x).clamp(min=0) + (x - hi).clamp(min=0) + rim_weight * w * (x - lo).abs()).mean(1)
        return b, cost

    a0 = float((0.5 * (lo_z + hi_z)).median() / d.median().clamp(min=1e-6))
    a = a0 * torch.logspace(-math.log10(4.0), math.log10(4.0), coarse, dtype=torch.float64)
    b, cost = best_b(a)
    i = int(cost.argmin())
    step = math.log(4.0 * 4.0) / (coarse - 1)
    a = float(a[i]) * torch.exp(torch.linspace(-step, step, fine, dtype=torch.float64))
    b, cost = best_b(a)
    i = int(cost.argmin())
    z = float(a[i]) * d + float(b[i])
    rim = float((w * (z - lo_z).abs()).sum() / w.sum())
    inside = float(((z >= lo_z) & (z <= hi_z)).double().mean())
    return float(a[i]), float(b[i]), rim, inside


def hull_point_maps(masks: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor, thickness_scale: float = 0.1,
                    depth: torch.Tensor | None = None, fits: list | None = None,
                    carve_masks: torch.Tensor | None = None, carve_margin_px: float = 1.0
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The visual hull's surface as each view sees it: masks `[V, H, W]`, cameras -> (world points
    `[V, H, W, 3]` float32, confidence `[V, H, W]` float32, valid `[V, H, W]` bool).

    A pixel's point is where its ray enters the hull of the other views' masks (`hull_depth_interval`); the
    surface it sees lies between there and where the ray leaves, so the point is off by at most that
    thickness: confidence = 1 / (1 + thickness / `thickness_scale`) (1 where the other views' silhouettes pin
    the surface down). Invalid pixels (outside the mask, or the ray misses the hull) hold zeros.

    With a network's `depth` `[V, H, W]` (its own cameras' depths, any scale), the point is instead where that
    depth, mapped per view onto the hull (`fit_depth_to_intervals`: affine, agreeing with the hull's rims),
    falls on the ray, clamped into the pixel's interval: the hull cannot see a concavity (a bowl's inside, a
    lamp's shade), a depth map can, and the hull keeps it from straying outside the silhouettes. Each view's
    fit (a, b, rim residual, fraction inside) is appended to `fits` when given. `carve_masks`: finer masks that
    carve the hull; `carve_margin_px`: its margin, in the carving masks' pixels (`hull_depth_interval`)."""
    z_in, z_out = hull_depth_interval(masks, w2c, K, margin_px=carve_margin_px, carve_masks=carve_masks)
    V, H, W = masks.shape
    w2c = w2c.double()
    K = K.double()
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    cen = -(R.transpose(1, 2) @ t[..., None])[..., 0]
    rows, cols = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5, torch.arange(W, dtype=torch.float64) + 0.5,
                                indexing="ij")
    dcam = torch.stack([(cols[None] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None],
                        (rows[None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None],
                        torch.ones(V, H, W, dtype=torch.float64)], -1)
    dwld = torch.einsum("vji,vhwj->vhwi", R, dcam)
    valid = torch.isfinite(z_in) & masks
    z = torch.nan_to_num(z_in.double(), nan=0.0)
    if depth is not None:  # a network's depths, mapped per view onto the intervals, then kept inside them
        z = z.clone()
        for v in range(V):
            sel = valid[v]
            a, b, rim, inside = fit_depth_to_intervals(depth[v][sel], z_in[v][sel], z_out[v][sel])
            if fits is not None:
                fits.append({"a": round(a, 4), "b": round(b, 4), "rim": round(rim, 4), "inside": round(inside, 4)})
            z[v][sel] = torch.minimum(torch.maximum(a * depth[v][sel].double() + b, z_in[v][sel].double()),
                                      z_out[v][sel].double())
    pts = cen[:, None, None, :] + dwld * z[..., None]
    pts = torch.where(valid[..., None], pts, torch.zeros_like(pts))
    thick = torch.nan_to_num((z_out - z_in).double(), nan=0.0).clamp(min=0.0)
    conf = torch.where(valid, 1.0 / (1.0 + thick / thickness_scale), torch.zeros_like(thick))
    return pts.float(), conf.float(), valid


def axis_aligning_yaw(points: torch.Tensor, steps: int = 90) -> float:
    """points `[N, 3]` (Y-up) -> the turn θ about +Y, in (−45°, 45°] (radians), after which the points' footprint
    on the XZ plane has the smallest bounding rectangle with sides along X and Z (searched at `steps` angles
    over a quarter turn, then refined by a parabola through the best and its neighbours).

    Silhouettes fix the cameras only up to a turn of the whole set about the vertical; made objects stand
    square to their own axes (and the canonical frame is defined up to quarter turns, method.md §4), so this
    turn chooses the frame in which they do. For a footprint without corners (a disc) any turn is as good."""
    check_shape(points, "[N, 3]", "points")
    if points.shape[0] < 3:
        return 0.0
    xz = points[:, [0, 2]].double()
    th = (torch.arange(steps, dtype=torch.float64) / steps - 0.5) * (math.pi / 2)  # [-45°, 45°)
    c, s = torch.cos(th), torch.sin(th)
    # a point turned by θ about +Y: x' = c·x + s·z, z' = −s·x + c·z
    x = xz[:, 0:1] * c + xz[:, 1:2] * s
    z = -xz[:, 0:1] * s + xz[:, 1:2] * c
    area = (x.amax(0) - x.amin(0)) * (z.amax(0) - z.amin(0))
    i = int(torch.argmin(area))
    a0, a1, a2 = (float(area[(i + d) % steps]) for d in (-1, 0, 1))
    denom = a0 - 2 * a1 + a2
    off = 0.5 * (a0 - a2) / denom if denom > 1e-12 else 0.0
    best = float(th[i]) + max(-1.0, min(1.0, off)) * (math.pi / 2) / steps
    if best <= -math.pi / 4:
        best += math.pi / 2
    return best


def turn_about_y(theta: float) -> torch.Tensor:
    """`[3, 3]` float64 rotation turning points by θ about +Y with the convention of `axis_aligning_yaw`
    (x' = cos θ·x + sin θ·z)."""
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)
