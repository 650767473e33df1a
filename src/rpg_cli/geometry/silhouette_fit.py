"""Fit a generated solid to the silhouettes it should fill: a few gradient steps on its latents.

Clipping the decoded field to the masks' visual hull (`stages.extract`) removes what a sample grew outside the
silhouettes; what it failed to grow (a missing leg, a pipe's bend, a dome's rim) stays missing. Every pixel of a
mask sees the object somewhere along its ray, and where the cameras agree with the masks that somewhere lies in
the ray's interval through the visual hull of the other views (`silhouette_poses.hull_depth_interval`). So the
field must be positive at some point of each such interval: with M points evenly spaced in it, the loss of a ray
is relu(margin − smax_m f(x_m)), smax the soft maximum (log-mean-exp at `sharpness`), and the latents take `steps`
Adam steps on the mean over a random batch of rays plus `prior` · mean((z − z0)²), which keeps them near the
sample the DiT drew. Rays already covered cost nothing, so a solid that fills its silhouettes is left alone.

Pure tensor functions; the field is any differentiable function of (latents, points)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from rpg_cli.checks import check_shape


@dataclass(frozen=True)
class FitSettings:
    steps: int = 30
    """Adam steps on the latents (0: no fit)."""
    lr: float = 0.05
    """Adam's learning rate, in the latents' (DiT-space, unit-variance) units."""
    beta1: float = 0.5
    """Adam's first-moment decay (its default 0.9 carries a solid on past the silhouettes' rim once the rays are
    covered; 0.5 stops there: `tests/test_silhouette_fit.py`'s sphere)."""
    prior: float = 1.0
    """Weight of mean((z − z0)²), the pull back to the DiT's sample."""
    rays: int = 2048
    """Rays drawn (without replacement) per step from all views' mask pixels."""
    samples: int = 16
    """Points per ray, evenly spaced over its interval through the visual hull."""
    margin: float = 0.0
    """Field value (the decoder's units; rpg-tiny's SDF logits rise about 20 per world unit across the surface)
    that a ray's soft maximum must reach to cost nothing: 0, just meeting the solid (stricter margins fatten it
    towards the hull: 20 test renders' mean F@0.1 0.740 at margin 1, sharpness 2, against 0.890 at 0 and 8, and
    0.810 unfitted; `tools/bench_silhouette_fit.py`, quoted in the README)."""
    sharpness: float = 8.0
    """Sharpness of the soft maximum along a ray (log-mean-exp; → ∞: the maximum)."""


def hull_ray_samples(masks: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor, z_in: torch.Tensor, z_out: torch.Tensor,
                     samples: int, bound: float | None = None) -> torch.Tensor:
    """Masks `[V, H, W]` bool, cameras w2c `[V, 4, 4]` (OpenCV), K `[V, 3, 3]` (mask pixels), the hull intervals
    `z_in`, `z_out` `[V, H, W]` (camera depths, NaN where the ray misses) -> `[P, samples, 3]` float32 world
    points: for every mask pixel with a finite interval (view, then row, then column), `samples` points at the
    centres of `samples` equal steps from z_in to z_out along the pixel centre's ray. With `bound`, each interval
    is first cut to the cube [-bound, bound]³ (one view's hull is its whole cone, which the decoder's field does
    not describe outside the cube) and rays that miss the cube are left out."""
    check_shape(masks, "[V, H, W]", "masks")
    V, H, W = masks.shape
    check_shape(w2c, f"[{V}, 4, 4]", "w2c")
    check_shape(K, f"[{V}, 3, 3]", "K")
    check_shape(z_in, f"[{V}, {H}, {W}]", "z_in")
    check_shape(z_out, f"[{V}, {H}, {W}]", "z_out")
    sel = masks.bool() & torch.isfinite(z_in) & torch.isfinite(z_out)
    v, r, c = torch.nonzero(sel, as_tuple=True)
    w2c, K = w2c.double(), K.double()
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    centre = -(R.transpose(1, 2) @ t[..., None])[..., 0]
    d_cam = torch.stack([(c.double() + 0.5 - K[v, 0, 2]) / K[v, 0, 0], (r.double() + 0.5 - K[v, 1, 2]) / K[v, 1, 1],
                         torch.ones(v.shape[0], dtype=torch.float64)], -1)
    d_world = torch.einsum("nji,nj->ni", R[v], d_cam)  # Rᵀ d: z = 1 in the camera is depth 1 along the ray
    zi, zo = z_in[sel].double(), z_out[sel].double()
    if bound is not None:  # the slabs |centre + d·z| ≤ bound along each axis: d has camera depth 1, so z is depth
        c = centre[v]
        safe = torch.where(d_world.abs() < 1e-12, torch.full_like(d_world, 1e-12), d_world)
        t0, t1 = (-bound - c) / safe, (bound - c) / safe
        zi = torch.maximum(zi, torch.minimum(t0, t1).amax(dim=1))
        zo = torch.minimum(zo, torch.maximum(t0, t1).amin(dim=1))
        keep = zo > zi
        v, centre_v, d_world, zi, zo = v[keep], c[keep], d_world[keep], zi[keep], zo[keep]
    else:
        centre_v = centre[v]
    s = (torch.arange(samples, dtype=torch.float64) + 0.5) / samples
    depth = zi[:, None] + (zo - zi).clamp(min=0.0)[:, None] * s
    return (centre_v[:, None, :] + d_world[:, None, :] * depth[..., None]).float()


def ray_costs(values: torch.Tensor, margin: float, sharpness: float) -> torch.Tensor:
    """Field values `[P, M]` along P rays -> `[P]` relu(margin − soft max along the ray), the soft maximum the
    log-mean-exp at `sharpness` (between the mean and the maximum, so a ray that costs nothing reaches `margin`
    at its maximum, whatever M)."""
    smax = (torch.logsumexp(values * sharpness, dim=1) - math.log(values.shape[1])) / sharpness
    return torch.relu(margin - smax)


def fit_latents(field: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], z0: torch.Tensor, rays: torch.Tensor,
                settings: FitSettings, generator: torch.Generator) -> tuple[torch.Tensor, dict]:
    """Latents `z0` (any shape, float32), ray points `[P, M, 3]` (`hull_ray_samples`), `field(z, X [N, 3]) -> [N]`
    differentiable in z -> (fitted latents, report: the silhouette loss and the fraction of the step's rays whose
    maximum is positive, at the first and the last step, and the latents' RMS change). Deterministic given the
    generator (it draws each step's rays)."""
    check_shape(rays, "[P, M, 3]", "rays")
    P, M, _ = rays.shape
    z = z0.detach().clone().float().requires_grad_(True)
    report = {"rays": int(P), "steps": int(settings.steps)}
    if P == 0 or settings.steps <= 0:
        return z0.detach().clone(), {**report, "skipped": "no rays" if P == 0 else "no steps"}
    opt = torch.optim.Adam([z], lr=settings.lr, betas=(settings.beta1, 0.999))
    n = min(int(settings.rays), P)
    for step in range(int(settings.steps)):
        idx = torch.randperm(P, generator=generator)[:n]
        values = field(z, rays[idx].reshape(-1, 3)).view(n, M)
        costs = ray_costs(values, settings.margin, settings.sharpness)
        loss = costs.mean() + settings.prior * ((z - z0) ** 2).mean()
        (grad,) = torch.autograd.grad(loss, z)  # the weights' .grad stay untouched
        opt.zero_grad(set_to_none=True)
        z.grad = grad
        opt.step()
        for tag, at in (("first", 0), ("last", settings.steps - 1)):
            if step == at:
                report[f"loss_{tag}"] = round(float(costs.detach().mean()), 5)
                report[f"covered_{tag}"] = round(float((values.detach().amax(dim=1) > 0).float().mean()), 4)
    z = z.detach()
    report["rms_change"] = round(float(((z - z0) ** 2).mean().sqrt()), 5)
    return z, report
