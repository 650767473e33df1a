"""Photo-consistency of cameras (`geometry/photo_consistency.py`): a textured sphere, whose silhouettes say
nothing about where the cameras are, seen by four orbit cameras under lighting fixed to the object."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from rpg_cli.geometry.photo_consistency import interior_pixels, make_photo_problem, photo_cost
from rpg_cli.geometry.silhouette_poses import camera_coherence_cost, make_problem, orbit_w2c
from rpg_cli.render.raster import Light, render_views

SIZE = 96
AZ = torch.tensor([0.0, 80.0, 170.0, 260.0]).deg2rad().double()
EL = torch.tensor([20.0, 35.0, 10.0, 40.0]).deg2rad().double()
DIST = torch.full((4,), 4.0, dtype=torch.float64)


def intrinsics(fov_deg: float = 40.0) -> torch.Tensor:
    f = 0.5 * SIZE / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0, SIZE / 2], [0, f, SIZE / 2], [0, 0, 1]], dtype=torch.float64).expand(4, 3, 3)


@pytest.fixture(scope="module")
def textured_sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.9)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    f = torch.tensor(m.faces)
    colours = 0.5 + 0.45 * torch.stack([torch.sin(4 * v[:, 0] + 1), torch.sin(5 * v[:, 1] - 2 * v[:, 2]),
                                        torch.cos(3 * v[:, 2] + 2 * v[:, 0])], -1)
    w2c, K = orbit_w2c(AZ, EL, DIST), intrinsics()
    rs = render_views(v, f, K.float(), w2c.float(), SIZE, SIZE, vertex_colors=colours,
                      light=Light(ambient=1.0, diffuse=0.0))
    images = torch.stack([r.rgba[..., :3].permute(2, 0, 1).float() / 255 for r in rs])
    masks = torch.stack([r.mask for r in rs])
    return images, masks, w2c, K


def test_the_true_cameras_agree_on_the_colours_where_the_silhouettes_cannot_tell(textured_sphere):
    images, masks, w2c, K = textured_sphere
    turns = (0.0, 15.0, 30.0)
    cams = torch.stack([orbit_w2c(AZ + torch.tensor([0.0, d, -d, d]).deg2rad().double(), EL, DIST) for d in turns])
    Ks, dists = K.expand(3, 4, 3, 3), DIST.expand(3, 4)
    cost, seen = photo_cost(make_photo_problem(images, masks), cams, Ks, dists, return_seen=True)
    # the 4-view hull bulges past the sphere (median 0.06, p90 0.2), so even the true cameras compare colours
    # a little off the surface: the cost is not 0, but it grows as the views turn away
    assert float(cost[0]) < float(cost[1]) < float(cost[2])
    assert float(cost[0]) < 0.75 * float(cost[2])
    assert (seen > 0.05).all() and (seen < 0.9).all()  # a view sees some, not all, of another's surface
    coherence = camera_coherence_cost(make_problem(masks, K, DIST), cams, Ks, dists)
    assert float(coherence.max()) < 0.3  # while the silhouettes are coherent either way (pixels)


def test_views_that_share_no_surface_cost_the_unseen_cost(textured_sphere):
    images, masks, w2c, K = textured_sphere
    away = w2c.clone()
    away[1, :3, 3] += torch.tensor([0.0, 0.0, -10.0], dtype=torch.float64)  # view 1 now sees the sphere behind it
    prob = make_photo_problem(images[:2], masks[:2], unseen_cost=0.25)
    cost = photo_cost(prob, away[None, :2], K[None, :2], DIST[None, :2])
    assert float(cost[0]) == pytest.approx(0.25)


def test_the_cost_is_differentiable_in_the_cameras(textured_sphere):
    images, masks, _, K = textured_sphere
    az = (AZ + torch.tensor([0.0, 6.0, 0.0, 0.0]).deg2rad().double()).requires_grad_(True)
    cost = photo_cost(make_photo_problem(images, masks), orbit_w2c(az, EL, DIST)[None], K[None], DIST[None])
    (grad,) = torch.autograd.grad(cost.sum(), az)
    assert torch.isfinite(grad).all() and float(grad[1]) > 0  # turning view 1 back lowers the cost


def test_interior_pixels_stay_inside_the_eroded_mask():
    mask = torch.zeros(20, 30, dtype=torch.bool)
    mask[4:16, 5:25] = True
    pix = interior_pixels(mask, 50, erode_px=2.0)
    assert pix.shape == (50, 2)
    cols, rows = pix[:, 0] - 0.5, pix[:, 1] - 0.5
    assert (cols >= 7).all() and (cols <= 22).all() and (rows >= 6).all() and (rows <= 13).all()
