"""`geometry.silhouette_fit`: ray samples inside the hull, the per-ray cost, and the latent fit on a toy field."""

import math
from dataclasses import replace

import pytest
import torch

from rpg_cli.geometry.silhouette_fit import FitSettings, fit_latents, hull_ray_samples, ray_costs


def _camera(distance: float = 3.0, f: float = 40.0, size: int = 32):
    """One camera on +Z... looking at the origin (OpenCV: x right, y down, z forward)."""
    w2c = torch.eye(4, dtype=torch.float64)
    w2c[:3, :3] = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]], dtype=torch.float64)
    w2c[2, 3] = distance  # the camera at (0, 0, distance), looking down −Z
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]], dtype=torch.float64)
    return w2c[None], K[None]


def test_ray_samples_lie_on_each_pixels_ray_evenly_inside_its_interval():
    w2c, K = _camera()
    masks = torch.zeros(1, 32, 32, dtype=torch.bool)
    masks[0, 10, 20] = masks[0, 16, 16] = masks[0, 5, 5] = True
    z_in = torch.full((1, 32, 32), 2.0)
    z_out = torch.full((1, 32, 32), 3.0)
    z_in[0, 5, 5] = float("nan")  # the ray misses the hull: no samples
    X = hull_ray_samples(masks, w2c, K, z_in, z_out, samples=4)
    assert X.shape == (2, 4, 3) and X.dtype == torch.float32
    cam = (X.double() @ w2c[0, :3, :3].T + w2c[0, :3, 3])  # camera coordinates
    torch.testing.assert_close(cam[..., 2], torch.tensor([[2.125, 2.375, 2.625, 2.875]] * 2, dtype=torch.float64),
                               atol=1e-5, rtol=0)
    px = cam @ K[0].T
    px = px[..., :2] / px[..., 2:]
    want = torch.tensor([[20.5, 10.5], [16.5, 16.5]], dtype=torch.float64)  # (column, row) pixel centres, in order
    torch.testing.assert_close(px, want[:, None, :].expand(2, 4, 2), atol=1e-4, rtol=0)


def test_a_ray_costs_nothing_once_its_soft_maximum_reaches_the_margin():
    flat = torch.full((1, 8), 1.0)
    assert float(ray_costs(flat, margin=1.0, sharpness=2.0)[0]) == pytest.approx(0.0, abs=1e-6)
    # one sample at the margin is not enough: the soft maximum lies below the maximum (log-mean-exp)
    one = torch.tensor([[1.0] + [-5.0] * 7])
    c = ray_costs(one, margin=1.0, sharpness=2.0)
    assert float(c[0]) == pytest.approx(1.0 - (math.log(math.exp(2.0) + 7 * math.exp(-10.0)) - math.log(8)) / 2, abs=1e-5)
    # the cost falls as the field rises, and the sharper the soft maximum, the nearer the maximum
    assert float(ray_costs(one + 1.0, 1.0, 2.0)[0]) < float(c[0])
    assert float(ray_costs(one, 1.0, 50.0)[0]) < float(c[0])


def _sphere_field(z: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """A sphere about the origin whose radius is z[0], in SDF logits (slope 20, positive inside)."""
    return 20.0 * (z[0] - X.norm(dim=-1))


def _sphere_rays(radius: float, samples: int = 16):
    """Rays of the pixels whose ray meets a sphere of `radius`, sampled over their chord of a 1.2-radius hull."""
    w2c, K = _camera()
    n = 32
    rows, cols = torch.meshgrid(torch.arange(n) + 0.5, torch.arange(n) + 0.5, indexing="ij")
    d = torch.stack([(cols - 16) / 40.0, (rows - 16) / 40.0, torch.ones(n, n)], -1).double()
    d = d / d.norm(dim=-1, keepdim=True)
    # distance of the ray through the camera centre (0,0,3) from the origin: 3 sin(angle to the axis)
    sin = (1 - d[..., 2] ** 2).sqrt()
    masks = (3.0 * sin < radius)[None]
    hull = 1.2 * radius
    half = (hull ** 2 - (3.0 * sin) ** 2).clamp(min=0).sqrt()
    along = 3.0 * d[..., 2]  # the ray's parameter at its closest approach
    z_in = ((along - half) * d[..., 2]).float()[None]  # camera depth = ray length × cos
    z_out = ((along + half) * d[..., 2]).float()[None]
    return hull_ray_samples(masks, w2c, K, z_in, z_out, samples)


def test_the_fit_grows_a_solid_that_misses_its_silhouettes_and_leaves_one_that_fills_them():
    rays = _sphere_rays(0.5)
    settings = FitSettings(steps=40, lr=0.02, prior=0.0, rays=256)  # the shipped margin, sharpness and momentum
    small = torch.tensor([0.3])
    z, rep = fit_latents(_sphere_field, small, rays, settings, torch.Generator().manual_seed(0))
    assert rep["covered_first"] < 0.5 and rep["covered_last"] == 1.0 and rep["loss_last"] < rep["loss_first"]
    assert 0.5 <= float(z[0]) <= 0.52  # just past the silhouettes' rim, short of the hull's (0.6)
    # with Adam's default momentum the solid runs on past the rim once every ray is covered
    z_momentum, _ = fit_latents(_sphere_field, small, rays, replace(settings, beta1=0.9), torch.Generator().manual_seed(0))
    assert float(z_momentum[0]) > 0.55
    big = torch.tensor([0.7])
    z_big, rep_big = fit_latents(_sphere_field, big, rays, settings, torch.Generator().manual_seed(0))
    assert rep_big["loss_first"] == 0.0 and float(z_big[0]) == pytest.approx(0.7)  # covered rays cost nothing
    # the prior holds the latents near the sample: a strong one leaves most of the gap
    z_held, _ = fit_latents(_sphere_field, small, rays, replace(settings, prior=1e4),
                            torch.Generator().manual_seed(0))
    assert float(z_held[0]) < 0.35


def test_the_fit_is_deterministic_given_its_generator_and_can_be_switched_off():
    rays = _sphere_rays(0.5)
    settings = FitSettings(steps=5, lr=0.05, rays=64, samples=16)
    a, _ = fit_latents(_sphere_field, torch.tensor([0.3]), rays, settings, torch.Generator().manual_seed(3))
    b, _ = fit_latents(_sphere_field, torch.tensor([0.3]), rays, settings, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    off, rep = fit_latents(_sphere_field, torch.tensor([0.3]), rays, FitSettings(steps=0), torch.Generator())
    assert float(off[0]) == pytest.approx(0.3) and rep["skipped"] == "no steps"
    none, rep = fit_latents(_sphere_field, torch.tensor([0.3]), rays[:0], settings, torch.Generator())
    assert float(none[0]) == pytest.approx(0.3) and rep["skipped"] == "no rays"


def test_ray_samples_can_be_cut_to_the_cube():
    w2c, K = _camera(distance=3.0)
    masks = torch.zeros(1, 32, 32, dtype=torch.bool)
    masks[0, 16, 16] = True  # the axis ray (very nearly): through the cube from depth 2 to 4
    masks[0, 0, 0] = True  # a corner ray, which misses a small cube
    z_in, z_out = torch.full((1, 32, 32), 1.0), torch.full((1, 32, 32), 5.0)
    X = hull_ray_samples(masks, w2c, K, z_in, z_out, samples=4, bound=1.0)
    assert X.shape[0] == 2
    assert float(X.abs().max()) <= 1.0 + 1e-5  # every sample inside the cube
    depth = 3.0 - X[1, :, 2].double()  # the axis ray (rows first: pixel (0, 0) comes before (16, 16))
    torch.testing.assert_close(depth, torch.tensor([2.25, 2.75, 3.25, 3.75], dtype=torch.float64), atol=2e-3, rtol=0)
    small = hull_ray_samples(masks, w2c, K, z_in, z_out, samples=4, bound=0.2)
    assert small.shape[0] == 1  # the corner ray misses the small cube
