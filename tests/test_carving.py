"""The visual hull's signed distance (geometry/carving.py): signs, units and the cone's boundary."""

import math

import numpy as np
import pytest
import torch

from rpg_cli.errors import InputError
from rpg_cli.geometry.carving import signed_mask_distance, visual_hull_sdf
from rpg_cli.geometry.silhouette_poses import orbit_w2c


def _sphere_views(radius=0.8, size=96, fov_deg=40.0, dist=3.0, views=((0.0, 0.3), (1.7, 0.5), (3.6, -0.2))):
    """Exact masks of a sphere at the origin from orbit cameras: (masks, w2c, K)."""
    f = (size / 2) / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    az = torch.tensor([v[0] for v in views], dtype=torch.float64)
    el = torch.tensor([v[1] for v in views], dtype=torch.float64)
    w2c = orbit_w2c(az, el, torch.full_like(az, dist))
    # a ray from the centre at angle θ off the axis touches the sphere where sin θ = r / dist
    c = (torch.arange(size, dtype=torch.float64) + 0.5 - size / 2) / f
    tan = torch.sqrt(c[None, :] ** 2 + c[:, None] ** 2)
    inside = torch.atan(tan) < math.asin(radius / dist)
    masks = inside[None].expand(len(views), -1, -1).clone()
    return masks, w2c, K[None].expand(len(views), -1, -1).clone()


def test_signed_mask_distance_signs_and_values():
    m = torch.zeros(1, 11, 11, dtype=torch.bool)
    m[0, 3:8, 3:8] = True  # a 5 × 5 square
    sd = signed_mask_distance(m)[0]
    assert sd[5, 5] == pytest.approx(2.5)  # 3 pixels to the background's centre, minus half a pixel
    assert sd[3, 5] == pytest.approx(0.5)  # an edge pixel of the mask
    assert sd[2, 5] == pytest.approx(-0.5)  # the background pixel beside it
    assert sd[0, 5] == pytest.approx(-2.5)
    assert bool((sd[m[0]] > 0).all()) and bool((sd[~m[0]] < 0).all())


def test_signed_mask_distance_border_is_background_and_empty_mask():
    full = torch.ones(1, 4, 6, dtype=torch.bool)
    assert float(signed_mask_distance(full)[0, 0, 0]) == pytest.approx(0.5)  # the image's edge bounds the mask
    empty = torch.zeros(2, 4, 6, dtype=torch.bool)
    assert bool((signed_mask_distance(empty) == -10.0).all())
    with pytest.raises(InputError):
        signed_mask_distance(torch.zeros(1, 4, 6))


def test_hull_of_a_sphere_matches_the_cones_intersection():
    """Inside the sphere: inside the hull; elsewhere the sign is that of the exact cones' intersection (a point
    lies in view k's cone when its ray makes an angle below asin(r / dist) with the axis), away from the walls."""
    masks, w2c, K = _sphere_views()
    sd = signed_mask_distance(masks)
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g, dtype=torch.float64), dim=1)
    r = torch.rand(4000, 1, generator=g, dtype=torch.float64)
    inner = d * 0.75 * r  # inside the sphere (radius 0.8), a pixel's margin
    assert bool((visual_hull_sdf(inner, sd, w2c, K) > 0).all())
    pts = d * 2.0 * r
    cen = -(w2c[:, :3, :3].transpose(1, 2) @ w2c[:, :3, 3:])[..., 0]  # [V, 3]
    ray = torch.nn.functional.normalize(pts[None] - cen[:, None], dim=-1)
    angle = torch.arccos((ray * torch.nn.functional.normalize(-cen, dim=-1)[:, None]).sum(-1).clamp(-1, 1))
    margin = angle - math.asin(0.8 / 3.0)  # < 0 inside view k's cone
    exact_inside = (margin < 0).all(0)
    clear = (margin.abs() > 0.02).all(0)  # two pixels or more from every wall
    got = visual_hull_sdf(pts, sd, w2c, K) > 0
    assert int(clear.sum()) > 3000 and 0 < int(exact_inside[clear].sum()) < int(clear.sum())
    assert bool((got[clear] == exact_inside[clear]).all())


def test_hull_distance_is_metric_near_a_cone_wall():
    """A point moved off the sphere perpendicular to view 0's ray changes the hull's value by about that much."""
    masks, w2c, K = _sphere_views(views=((0.0, 0.0),))
    sd = signed_mask_distance(masks)
    # the camera looks along −Z from +Z at distance 3: the cone's wall at depth 3 (the origin's plane) lies at
    # x = 3·tan(asin(0.8 / 3)); points on the x axis of that plane, inside and outside it
    wall = 3.0 * math.tan(math.asin(0.8 / 3.0))
    xs = torch.tensor([wall - 0.2, wall - 0.1, wall + 0.1, wall + 0.2], dtype=torch.float64)
    pts = torch.stack([xs, torch.zeros(4, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)], -1)
    got = visual_hull_sdf(pts, sd, w2c, K).double()
    px = 3.0 / float(K[0, 0, 0])  # one pixel at that depth, in world units
    want = wall - xs  # positive inside; the distance measured in the image plane at that depth
    assert torch.allclose(got, want, atol=1.5 * px)


def test_points_behind_a_camera_or_outside_its_image_are_outside():
    masks, w2c, K = _sphere_views(views=((0.0, 0.0),))
    sd = signed_mask_distance(masks)
    behind = torch.tensor([[0.0, 0.0, 5.0]], dtype=torch.float64)  # the camera sits at z = 3, looking to −z
    beside = torch.tensor([[4.0, 0.0, 0.0]], dtype=torch.float64)  # projects beyond the image's right edge
    assert float(visual_hull_sdf(behind, sd, w2c, K)[0]) < -1.0
    assert float(visual_hull_sdf(beside, sd, w2c, K)[0]) < -1.0
    assert float(visual_hull_sdf(torch.zeros(1, 3, dtype=torch.float64), sd, w2c, K)[0]) > 0.5


def test_hull_sdf_shape_checks():
    masks, w2c, K = _sphere_views()
    sd = signed_mask_distance(masks)
    with pytest.raises(InputError, match="points"):
        visual_hull_sdf(torch.zeros(4, 2), sd, w2c, K)
    with pytest.raises(InputError, match="w2c"):
        visual_hull_sdf(torch.zeros(4, 3), sd, w2c[:2], K)
    assert visual_hull_sdf(torch.zeros(0, 3), sd, w2c, K).shape == (0,)
    assert np.isfinite(visual_hull_sdf(torch.zeros(5, 3), sd, w2c, K).numpy()).all()


def test_extract_clips_a_field_to_a_hull_and_measures_what_it_keeps():
    """The extract stage's helpers on analytic fields: min(sdf, slope · hull), and the kept fraction that
    decides whether the clip applies (a half-space through a ball's centre keeps half of it)."""
    from rpg_cli.stages.extract import hull_clipped, hull_kept_fraction

    def ball(X):
        return 0.6 - X.norm(dim=-1)

    def left(X):  # the half-space x < 0
        return -X[..., 0]

    X = torch.tensor([[-0.3, 0.0, 0.0], [0.3, 0.0, 0.0], [-0.9, 0.0, 0.0]])
    got = hull_clipped(ball, left, slope=20.0)(X)
    assert torch.allclose(got, torch.tensor([0.3, -6.0, -0.3]))
    assert hull_kept_fraction(ball, left, 32, 1.01, 8000) == pytest.approx(0.5, abs=0.05)
    assert hull_kept_fraction(ball, lambda X: torch.ones(X.shape[:-1]), 32, 1.01, 8000) == 1.0
    assert hull_kept_fraction(lambda X: -torch.ones(X.shape[:-1]), left, 32, 1.01, 8000) == 1.0  # no inside


def test_a_solid_turned_a_quarter_against_the_hull_is_turned_back_before_the_clip():
    """The canonical frame holds up to quarter turns about +Y: a bar along Z clipped to a hull along X would be
    cut to their intersection; the turn that fits it (90° or 270°, a bar is symmetric) keeps it whole."""
    from rpg_cli.stages.extract import best_quarter_turn, hull_kept_fractions, quarter_turn, turned

    def box(half):
        h = torch.tensor(half, dtype=torch.float64)
        return lambda X: (h.to(X.dtype) - X.abs()).amin(dim=-1)

    bar_z = box([0.2, 0.2, 0.8])
    hull_x = box([0.9, 0.3, 0.3])
    kept = hull_kept_fractions(bar_z, hull_x, 32, 1.01, 8000)
    assert kept[0] < 0.5 and kept[1] == pytest.approx(1.0) and kept[3] == pytest.approx(1.0)
    k = best_quarter_turn(kept, 0.1)
    assert k == 1  # the first of the equal best
    X = torch.tensor([[0.7, 0.0, 0.0], [0.0, 0.0, 0.7]], dtype=torch.float64)
    assert (turned(bar_z, k)(X) > 0).tolist() == [True, False]  # now along X
    # x' = cos·x + sin·z: a quarter turn takes +Z to +X, as `axis_aligning_yaw`'s convention
    assert torch.allclose(quarter_turn(1) @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64),
                          torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    # a solid that fits as generated is never turned, nor for a gain under the threshold
    assert best_quarter_turn(hull_kept_fractions(hull_x, hull_x, 32, 1.01, 8000), 0.1) == 0
    assert best_quarter_turn([0.50, 0.55, 0.5, 0.5], 0.1) == 0
    assert best_quarter_turn([0.50, 0.55, 0.7, 0.5], 0.1) == 2


def test_silhouette_scores_are_each_views_iou_of_the_mesh_and_the_mask():
    # a cube's mesh seen by three cameras against the exact masks of a sphere through it: the IoU of the
    # rasterised cube with each mask, 1 for the masks of the cube itself, 0 for an empty mask or no faces
    from rpg_cli.mesh.marching import extract_mesh
    from rpg_cli.mesh.volume import decode_dense
    from rpg_cli.stages.extract import silhouette_scores
    from rpg_cli.render.raster import rasterize

    masks, w2c, K = _sphere_views()
    vol = decode_dense(lambda X: 0.5 - X.abs().amax(-1), 32, bounds=1.01)  # the cube of half-size 0.5
    v, f = extract_mesh(vol.grid, bounds=1.01)
    sil = torch.stack([torch.isfinite(rasterize(v.float(), f, K[i].float(), w2c[i].float(), 96, 96)[0]) for i in range(3)])
    own = silhouette_scores(v, f, sil, w2c, K)
    assert torch.allclose(own, torch.ones(3, dtype=own.dtype))
    s = silhouette_scores(v, f, masks, w2c, K)
    expect = torch.tensor([float((sil[i] & masks[i]).sum() / (sil[i] | masks[i]).sum()) for i in range(3)], dtype=s.dtype)
    assert torch.allclose(s, expect) and bool((s > 0.3).all() and (s < 0.95).all())
    empty = masks.clone()
    empty[1] = False
    assert float(silhouette_scores(v, f, empty, w2c, K)[1]) == 0.0  # nothing in common with an empty mask
    assert bool((silhouette_scores(v, f[:0], masks, w2c, K) == 0).all())
