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


def _box(half):
    h = torch.tensor(half, dtype=torch.float64)
    return lambda X: (h.to(X.dtype) - X.abs()).amin(dim=-1)


def _masks_of(sdf_fn, w2c, K, size=96):
    """Silhouettes `[V, size, size]` of the solid `sdf_fn`, meshed at 64³ and rasterised through the cameras."""
    from rpg_cli.mesh.marching import extract_mesh
    from rpg_cli.mesh.volume import decode_dense
    from rpg_cli.render.raster import rasterize

    v, f = extract_mesh(decode_dense(sdf_fn, 64, bounds=1.01).grid, bounds=1.01)
    return torch.stack([torch.isfinite(rasterize(v.float(), f, K[i].float(), w2c[i].float(), size, size)[0])
                        for i in range(len(w2c))])


def test_extract_clips_a_field_to_a_hull_and_measures_what_it_keeps():
    """The extract stage's helpers: min(sdf, slope · hull), and `hull_fit`'s kept fraction (whether the clip
    applies) and silhouette IoU of the clipped solid, on a sphere's exact masks: a smaller ball lies wholly
    inside its hull and covers (0.6 / 0.8)² of each silhouette; a larger one spills over, and clipped to the hull
    is the hull itself, whose silhouettes are the masks."""
    from rpg_cli.stages.extract import hull_clipped, hull_field, hull_fit

    def ball(r):
        return lambda X: r - X.norm(dim=-1)

    def left(X):  # the half-space x < 0
        return -X[..., 0]

    X = torch.tensor([[-0.3, 0.0, 0.0], [0.3, 0.0, 0.0], [-0.9, 0.0, 0.0]])
    got = hull_clipped(ball(0.6), left, slope=20.0)(X)
    assert torch.allclose(got, torch.tensor([0.3, -6.0, -0.3]))

    views = _sphere_views(radius=0.8)
    hull = hull_field(*views, margin_px=0.0)
    small = hull_fit(ball(0.6), hull, views, 32, 1.01, 8000)
    assert small["kept"] == [1.0] * 4
    assert small["iou"] == pytest.approx([(0.6 / 0.8) ** 2] * 4, abs=0.08)
    large = hull_fit(ball(0.95), hull, views, 32, 1.01, 8000)
    assert large["kept"] == pytest.approx([(0.8 / 0.95) ** 3] * 4, abs=0.1) and max(large["kept"]) < 0.8
    assert min(large["iou"]) > 0.85
    nothing = hull_fit(lambda X: -torch.ones(X.shape[:-1]), hull, views, 32, 1.01, 8000)
    assert nothing == {"kept": [1.0] * 4, "iou": [0.0] * 4}  # no inside: nothing to clip, nothing seen


def test_quarter_turn_index_samples_the_turned_solid_on_the_same_grid():
    """Permuting the decoded grid (`quarter_turn_index`) gives what decoding the turned solid (`turned`) gives."""
    from rpg_cli.mesh.volume import decode_dense
    from rpg_cli.stages.extract import quarter_turn_index, turned

    def lopsided(X):  # no symmetry under any quarter turn about +Y
        return 0.5 - (X - torch.tensor([0.3, 0.1, -0.2], dtype=X.dtype)).norm(dim=-1) + 0.2 * X[..., 0] * X[..., 2]

    grid = decode_dense(lopsided, 16, bounds=1.01).grid.reshape(-1)
    for k in range(4):
        direct = decode_dense(turned(lopsided, k), 16, bounds=1.01).grid.reshape(-1)
        assert torch.allclose(grid[quarter_turn_index(16, k)], direct, atol=1e-5), k
    assert not torch.allclose(grid[quarter_turn_index(16, 1)], grid)


def test_a_solid_turned_a_quarter_against_the_hull_is_turned_back_before_the_clip():
    """The canonical frame holds up to quarter turns about +Y: a bar along Z clipped to the hull of a bar along X
    would be cut to their intersection; the turn that fits it (90° or 270°, a bar is symmetric) keeps it whole."""
    from rpg_cli.stages.extract import HULL_TURN_MIN_GAIN, best_quarter_turn, hull_field, hull_fit, quarter_turn, turned

    bar_z = _box([0.2, 0.2, 0.8])
    _, w2c, K = _sphere_views()
    views = (_masks_of(_box([0.8, 0.2, 0.2]), w2c, K), w2c, K)
    fit = hull_fit(bar_z, hull_field(*views), views, 32, 1.01, 8000)
    assert fit["kept"][0] < 0.5 and fit["kept"][1] == pytest.approx(1.0) and fit["kept"][3] == pytest.approx(1.0)
    assert fit["iou"][0] < 0.5 < 0.85 < min(fit["iou"][1], fit["iou"][3])
    k = best_quarter_turn(fit["iou"], fit["kept"], HULL_TURN_MIN_GAIN)
    assert k == 1  # the first of the equal best
    X = torch.tensor([[0.7, 0.0, 0.0], [0.0, 0.0, 0.7]], dtype=torch.float64)
    assert (turned(bar_z, k)(X) > 0).tolist() == [True, False]  # now along X
    # x' = cos·x + sin·z: a quarter turn takes +Z to +X, as `axis_aligning_yaw`'s convention
    assert torch.allclose(quarter_turn(1) @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64),
                          torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    # a solid that fits as generated is never turned, nor for a gain under the threshold
    bar_x = _box([0.8, 0.2, 0.2])
    fit_x = hull_fit(bar_x, hull_field(*views), views, 32, 1.01, 8000)
    assert best_quarter_turn(fit_x["iou"], fit_x["kept"], HULL_TURN_MIN_GAIN) == 0
    same = [0.9] * 4
    assert best_quarter_turn([0.50, 0.51, 0.5, 0.5], same, 0.02) == 0
    assert best_quarter_turn([0.50, 0.51, 0.7, 0.5], same, 0.02) == 2
    # a turn that fills the silhouettes more but spills more out of the hull is not taken (an ellipsoid whose
    # solved cameras cannot tell its axes: the turned candidate scored 0.885 against 0.805, and 0.093 CD against
    # 0.050); the best of the turns that keep no less is
    assert best_quarter_turn([0.805, 0.885, 0.816, 0.860], [0.972, 0.964, 0.960, 0.967], 0.02) == 0
    assert best_quarter_turn([0.805, 0.885, 0.816, 0.860], [0.972, 0.964, 0.960, 0.972], 0.02) == 3


def test_one_view_keeps_the_turn_that_fills_its_silhouette_not_the_one_that_fits_inside_it():
    """One photo's hull is its silhouette drawn out in depth. A solid generated too large (wide along X,
    as the view sees the object) fits inside it better turned edge-on (the kept fraction rises), but then the clip
    keeps a sliver of what the view saw; the silhouette IoU keeps it as generated."""
    from rpg_cli.stages.extract import (HULL_TURN_MIN_GAIN, HULL_TURN_SCORE, best_quarter_turn, fitted_to_hull,
                                        hull_field, hull_fit)

    f = 48 / math.tan(math.radians(20.0))
    K = torch.tensor([[[f, 0.0, 48.0], [0.0, f, 48.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    w2c = torch.tensor([[[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 3.0], [0, 0, 0, 1.0]]], dtype=torch.float64)
    views = (_masks_of(_box([0.65, 0.7, 0.3]), w2c, K), w2c, K)  # seen from +Z: X across the image
    fit = hull_fit(_box([0.95, 0.7, 0.25]), hull_field(*views), views, 32, 1.01, 8000)
    assert fit["kept"][1] > fit["kept"][0] + 0.1  # inside-the-hull would turn it edge-on
    assert fit["iou"][0] > 0.9 and fit["iou"][0] > fit["iou"][1] + 0.2
    assert best_quarter_turn(fit["iou"], fit["kept"], HULL_TURN_MIN_GAIN) == 0
    params = {"octree_resolution": 256, "bounds": 1.01,
              "hull_clip": {"margin_px": 1.0, "slope": 20.0, "keep_min": 0.25, "check_resolution": 32,
                            "turn_min_gain": HULL_TURN_MIN_GAIN, "turn_score": HULL_TURN_SCORE}}
    _, clip, queries, score = fitted_to_hull(_box([0.95, 0.7, 0.25]), hull_field(*views), params, 8000, views)
    assert clip["hull_turn_deg"] == 0 and clip["hull_clipped"] is True and queries == 33 ** 3
    assert score == pytest.approx(fit["iou"][0]) and clip["hull_kept"] == pytest.approx(fit["kept"][0], abs=1e-4)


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
