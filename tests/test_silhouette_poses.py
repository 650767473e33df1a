"""Cameras from silhouettes alone (rpg_cli.geometry.silhouette_poses), on an exact scene: an asymmetric union of
three boxes seen by four orbit cameras; masks and depths from ray-box intersections."""

from __future__ import annotations

import math

import pytest
import torch

from rpg_cli.errors import InputError
from rpg_cli.geometry.silhouette_poses import (
    axis_aligning_yaw,
    azimuth_flips,
    camera_coherence_cost,
    coherence_cost,
    elevation_prior_nll,
    fit_depth_to_intervals,
    framing_cameras,
    hull_depth_interval,
    hull_point_maps,
    hull_points,
    make_problem,
    orbit_from_w2c,
    orbit_pose_candidates,
    orbit_w2c,
    sample_elevations,
    solve_orbit_poses,
    tangency_cost,
    turn_about_y,
)

SIZE = 64
HALF_FOV = math.radians(24.0)
DIST = math.sqrt(3) / math.sin(HALF_FOV)
F = (SIZE / 2) / math.tan(HALF_FOV)
BOXES = torch.tensor([[[-0.8, -0.5, -0.4], [0.8, -0.1, 0.4]],  # a slab
                      [[0.3, -0.1, -0.4], [0.7, 0.7, 0.0]],  # a tower on one corner
                      [[-0.8, -0.1, 0.1], [-0.5, 0.3, 0.4]]], dtype=torch.float64)  # a block on the other
AZ = torch.tensor([0.0, 100.0, -130.0, 160.0], dtype=torch.float64).deg2rad()
EL = torch.tensor([15.0, 40.0, 50.0, 25.0], dtype=torch.float64).deg2rad()


def intrinsics(v: int, scale: int = 1) -> torch.Tensor:
    """The scene's intrinsics for masks of `scale`·SIZE pixels (the same cameras)."""
    f, c = F * scale, SIZE * scale / 2
    return torch.tensor([[f, 0, c], [0, f, c], [0, 0, 1]], dtype=torch.float64).repeat(v, 1, 1)


def render(w2c: torch.Tensor, K: torch.Tensor, size: int = SIZE) -> tuple[torch.Tensor, torch.Tensor]:
    """-> masks [V, H, W] bool, depth (camera z of the first hit) [V, H, W] (inf where missed)."""
    V = w2c.shape[0]
    vv, uu = torch.meshgrid(torch.arange(size, dtype=torch.float64) + 0.5,
                            torch.arange(size, dtype=torch.float64) + 0.5, indexing="ij")
    masks, depths = [], []
    for v in range(V):
        R, t = w2c[v, :3, :3], w2c[v, :3, 3]
        c = -R.T @ t
        d = torch.stack([(uu - K[v, 0, 2]) / K[v, 0, 0], (vv - K[v, 1, 2]) / K[v, 1, 1], torch.ones_like(uu)], -1) @ R
        best = torch.full((size, size), math.inf, dtype=torch.float64)
        for lo, hi in BOXES:
            with torch.no_grad():
                t1, t2 = (lo - c) / d, (hi - c) / d
                tn = torch.minimum(t1, t2).amax(-1)
                tf = torch.maximum(t1, t2).amin(-1)
            hit = (tn < tf) & (tf > 0)
            best = torch.where(hit & (tn < best), tn, best)
        masks.append(torch.isfinite(best))
        depths.append(best)  # d has camera z = 1, so the ray parameter is the depth
    return torch.stack(masks), torch.stack(depths)


@pytest.fixture(scope="module")
def scene():
    w2c = orbit_w2c(AZ, EL, torch.full((4,), DIST, dtype=torch.float64))
    K = intrinsics(4)
    masks, depth = render(w2c, K)
    return w2c, K, masks, depth


def rel_rot_err_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    errs = []
    for i in range(a.shape[0]):
        for j in range(i + 1, a.shape[0]):
            r = (a[i, :3, :3] @ a[j, :3, :3].T) @ (b[i, :3, :3] @ b[j, :3, :3].T).T
            errs.append(math.degrees(math.acos(max(-1.0, min(1.0, (float(r.trace()) - 1) / 2)))))
    return max(errs)


def test_orbit_cameras_look_at_the_origin_upright_and_round_trip():
    az = torch.tensor([0.0, 1.0, -2.5, 3.0], dtype=torch.float64)
    el = torch.tensor([0.0, 0.4, -0.7, 1.4], dtype=torch.float64)
    d = torch.tensor([2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    w2c = orbit_w2c(az, el, d)
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(4, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(4, dtype=torch.float64))
    origin_cam = t  # the origin in camera coordinates: straight ahead at the distance
    assert torch.allclose(origin_cam, torch.stack([torch.zeros(4), torch.zeros(4), d], -1).double(), atol=1e-12)
    assert torch.allclose(R[:, 0, 1], torch.zeros(4, dtype=torch.float64), atol=1e-12)  # x axis horizontal
    assert bool((R[:, 1, 1] < 0).all())  # image down = world down (upright)
    # azimuth 0 looks from +Z, azimuth 90° from +X (method.md §4's φ)
    c = -(R.transpose(1, 2) @ t[..., None])[..., 0]
    assert torch.allclose(c[0], torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64), atol=1e-12)
    a2, e2, d2 = orbit_from_w2c(w2c)
    assert torch.allclose(a2, az, atol=1e-9) and torch.allclose(e2, el, atol=1e-9) and torch.allclose(d2, d)


def test_framing_cameras_fit_the_cubes_bounding_sphere_to_the_width():
    K, dist = framing_cameras([[512, 512], [300, 400]], [[0, 0, 512, 512], [100, 50, 300, 250]], (112, 112),
                              fov_deg=40.0)
    half = math.radians(20.0)
    assert torch.allclose(dist, torch.full((2,), math.sqrt(3) / math.sin(half), dtype=torch.float64))
    assert K[0, 0, 0].item() == pytest.approx(112 / 2 / math.tan(half))  # the whole file, resized to 112
    assert K[0, 0, 2].item() == pytest.approx(56.0)
    # the second: a 200-pixel box of a 400 × 300 file, whose centre (200, 150) lands at (56, 56) of the cut
    assert K[1, 0, 0].item() == pytest.approx(200 / math.tan(half) * 112 / 200)
    assert (K[1, 0, 2].item(), K[1, 1, 2].item()) == pytest.approx((56.0, 56.0))


def test_elevation_prior_prefers_views_from_above_and_its_samples_follow_it():
    el = torch.tensor([-0.5, 0.5]).double()
    nll = elevation_prior_nll(el)
    assert float(nll[1]) < float(nll[0]) - 1.0  # 3 : 1 above the horizon
    s = sample_elevations(20000, 1, torch.Generator().manual_seed(0))
    assert float((s > 0).double().mean()) == pytest.approx(0.75, abs=0.02)
    assert float(s.abs().max()) <= math.pi / 2


def test_true_cameras_are_coherent_and_wrong_ones_are_not(scene):
    w2c, K, masks, _ = scene
    rays = torch.stack([hull_points(masks[v], K[v]) for v in range(4)])
    dist = torch.full((4,), DIST)
    az = torch.stack([AZ, AZ + torch.tensor([0, 0.35, 0, 0]).double(), AZ + torch.tensor([0, 0, -0.5, 0.3]).double()])
    el = torch.stack([EL, EL, EL + torch.tensor([0, 0.2, 0, 0]).double()])
    tang = tangency_cost(rays, dist, az.float(), el.float())
    assert float(tang[0]) < 0.03  # radians (about a pixel at this focal): the pixel discretisation only
    assert bool((tang[1:] > 2 * tang[0]).all())  # one view 20° off moves half the pairs
    prob = make_problem(masks, K, dist.double())
    coh = coherence_cost(prob, az, el, torch.zeros(3, 4))
    assert float(coh[0]) < 0.3  # pixels
    assert bool((coh[1:] > 4 * coh[0]).all())


def test_finer_masks_score_in_reference_pixels_and_tell_the_truth_apart_more_sharply(scene):
    # the same cameras on masks cut 4x finer, scored with unit_px = 4: misses of wrong cameras measure what
    # they measured on the coarse masks (reference pixels), while the truth's cost, which is the coarse
    # pixels' rounding, falls
    w2c, K, masks, _ = scene
    fine, _ = render(w2c, intrinsics(4, 4), size=4 * SIZE)
    dist = torch.full((4,), DIST, dtype=torch.float64)
    az = torch.stack([AZ, AZ + torch.tensor([0, 0.35, 0, 0]).double(), AZ + torch.tensor([0, 0, -0.5, 0.3]).double()])
    el = EL.expand(3, 4)
    coarse = coherence_cost(make_problem(masks, K, dist), az, el, torch.zeros(3, 4))
    sharp = coherence_cost(make_problem(fine, intrinsics(4, 4), dist, unit_px=4.0), az, el, torch.zeros(3, 4))
    assert torch.allclose(sharp[1:], coarse[1:], rtol=0.25)
    assert float(sharp[0]) < 0.5 * float(coarse[0])
    assert float(sharp[1:].min()) > 10 * float(sharp[0])


def test_hull_points_are_the_vertices_of_the_masks_convex_hull():
    # taken from the boundary pixels' corners only: the same vertices as the hull of every pixel's corners
    from scipy.spatial import ConvexHull

    yy, xx = torch.meshgrid(torch.arange(120), torch.arange(120), indexing="ij")
    m = ((xx - 50) ** 2 / 40 ** 2 + (yy - 60) ** 2 / 25 ** 2) < 1
    m[10:40, 90:97] = True  # a detached bar
    K = torch.tensor([[100.0, 0, 60], [0, 100.0, 60], [0, 0, 1]])
    rays = hull_points(m, K, count=256)
    rows, cols = m.nonzero(as_tuple=True)
    corners = torch.cat([torch.stack([cols + dx, rows + dy], -1) for dx in (0, 1) for dy in (0, 1)]).double()
    want = {tuple(p) for p in corners[ConvexHull(corners.numpy()).vertices].tolist()}
    got = {(round(float(x) * 100 + 60, 3), round(float(y) * 100 + 60, 3)) for x, y, _ in rays.double().tolist()}
    assert got == want


def test_azimuth_flips_turn_every_small_set_of_views_but_the_gauge():
    f = azimuth_flips(4)
    assert f.shape == (7, 4) and bool((f[:, 0] == 0).all())
    assert len({tuple(r) for r in f.tolist()}) == 7 and bool((f.sum(1) > 0).all())
    assert azimuth_flips(8).shape == (7 + 21 + 35, 8)  # at most three of the seven free views
    assert azimuth_flips(2).tolist() == [[0, 1]]


def test_the_flip_stage_brings_back_a_view_left_on_the_far_side_of_the_orbit(scene):
    # a start with view 2 half an orbit away, and no search to speak of: only the flip stage can turn it back
    w2c, K, masks, _ = scene
    dist = torch.full((4,), DIST, dtype=torch.float64)
    turned = AZ.clone()
    turned[2] += math.pi
    start = torch.stack([turned, EL], -1)[None]
    search = dict(az0=float(AZ[0]), hypotheses=4, tangent_keep=1, tangent_steps=0, keep=1, steps=0)
    stuck = solve_orbit_poses(masks, K, dist, starts=start, **search)
    back = solve_orbit_poses(masks, K, dist, starts=start, flip_keep=1, flip_steps=20, **search)
    assert rel_rot_err_deg(stuck.w2c, w2c) > 90.0
    assert rel_rot_err_deg(back.w2c, w2c) < 12.0 and back.cost < stuck.cost


def test_cameras_at_one_place_are_excluded_not_a_perfect_score(scene):
    # with no baseline every tangent plane measures 0: four views stacked at one place would score a perfect 0
    # and an exhaustive grid of hypotheses picks exactly that; such pairs count `excluded`, as unscorable ones do
    _, K, masks, _ = scene
    rays = torch.stack([hull_points(masks[v], K[v]) for v in range(4)])
    dist = torch.full((4,), DIST)
    stacked = tangency_cost(rays, dist, torch.zeros(1, 4), torch.full((1, 4), 0.3))
    assert float(stacked[0]) == pytest.approx(0.1)
    two = tangency_cost(rays, dist, torch.tensor([[0.0, 0.0, -2.0, 2.5]]), torch.tensor([[0.3, 0.3, 0.8, 0.5]]))
    true = tangency_cost(rays, dist, AZ[None].float(), EL[None].float())
    assert float(two[0]) >= 0.1 / 6 and float(true[0]) < 0.03  # one excluded pair of six at least; the truth scores


def test_any_cameras_are_scored_like_the_orbit_cameras_they_are(scene):
    # camera_coherence_cost scores given w2c / K: on the orbit cameras it is coherence_cost itself, and it
    # tells true from wrong cameras that no orbit parametrisation holds (the dataset's, as bench tools score)
    w2c, K, masks, _ = scene
    dist = torch.full((4,), DIST)
    prob = make_problem(masks, K, dist.double())
    orbit = coherence_cost(prob, AZ[None], EL[None], torch.zeros(1, 4))
    direct = camera_coherence_cost(prob, w2c[None], K[None], dist[None])
    assert float(direct[0]) == pytest.approx(float(orbit[0]), abs=1e-4)
    tilted = w2c.clone()
    roll = torch.tensor([[math.cos(0.3), -math.sin(0.3), 0], [math.sin(0.3), math.cos(0.3), 0], [0, 0, 1]],
                        dtype=torch.float64)
    tilted[2, :3, :3] = roll @ tilted[2, :3, :3]  # view 2 rolled 17°: not an orbit camera any more
    tilted[2, :3, 3] = roll @ tilted[2, :3, 3]
    both = camera_coherence_cost(prob, torch.stack([w2c, tilted]), K.expand(2, 4, 3, 3), dist.expand(2, 4))
    assert float(both[1]) > 4 * float(both[0])


def test_solver_recovers_the_cameras_from_the_masks_alone(scene):
    w2c, K, masks, _ = scene
    dist = torch.full((4,), DIST, dtype=torch.float64)
    # a start far off (as a poor network's): the solution must not stay there
    start = torch.stack([torch.zeros(4), torch.full((4,), 0.3)], -1)[None].double()
    sol = solve_orbit_poses(masks, K, dist, starts=start, az0=float(AZ[0]))
    assert sol.start_cost is not None and sol.cost < sol.start_cost
    # 64-pixel masks fix the poses to some degrees (their pixels let nearby cameras be as coherent: the solution
    # lands about 10° off, a little under or over as the survivors the search refines change); a wrong basin
    # is ≥ 30° off
    assert rel_rot_err_deg(sol.w2c, w2c) < 12.0
    assert float((sol.el - EL).abs().max()) < math.radians(6.0)
    assert float(sol.az[0]) == pytest.approx(float(AZ[0]))  # the gauge
    again = solve_orbit_poses(masks, K, dist, starts=start, az0=float(AZ[0]))
    assert torch.equal(again.w2c, sol.w2c)  # deterministic


def test_candidates_come_least_cost_first_and_the_solution_is_the_first(scene):
    w2c, K, masks, _ = scene
    dist = torch.full((4,), DIST, dtype=torch.float64)
    start = torch.stack([torch.zeros(4), torch.full((4,), 0.3)], -1)[None].double()
    cands = orbit_pose_candidates(masks, K, dist, starts=start, az0=float(AZ[0]), hypotheses=2048, keep=6)
    assert len(cands) == 6 + 1  # the survivors and the first start
    costs = [c.cost for c in cands]
    assert costs == sorted(costs) and costs[-1] > costs[0]
    assert all(float(c.az[0]) == pytest.approx(float(AZ[0])) for c in cands)  # every one keeps the gauge
    sol = solve_orbit_poses(masks, K, dist, starts=start, az0=float(AZ[0]), hypotheses=2048, keep=6)
    assert torch.equal(sol.w2c, cands[0].w2c) and sol.cost == cands[0].cost


def test_hull_contains_the_surface_and_its_points_are_near_it(scene):
    w2c, K, masks, depth = scene
    z_in, z_out = hull_depth_interval(masks, w2c, K)
    valid = torch.isfinite(z_in)
    assert float(valid.sum()) > 0.97 * float(masks.sum())  # every mask pixel's ray meets the hull
    assert bool((~valid | masks).all())
    true = depth[valid].float()
    assert bool((z_in[valid] <= true + 3e-3).all())  # the surface lies inside the hull (bisected to 1e-3)
    assert bool((z_out[valid] >= true - 3e-3).all())
    pts, conf, ok = hull_point_maps(masks, w2c, K)
    assert torch.equal(ok, valid)
    err = (z_in[valid] - true).abs()
    assert float(err.median()) < 0.2  # four views carve the boxes to a tenth of their size
    # confidence tracks the error: the most confident half is closer than the least confident half
    c = conf[valid]
    hi, lo = err[c >= c.median()], err[c < c.median()]
    assert float(hi.mean()) < float(lo.mean())
    assert bool((conf[~valid] == 0).all()) and bool((pts[~valid] == 0).all())


def test_finer_masks_carve_a_tighter_hull_that_still_holds_the_surface(scene):
    w2c, K, masks, depth = scene
    fine, _ = render(w2c, intrinsics(4, 4), size=4 * SIZE)
    z_in, z_out = hull_depth_interval(masks, w2c, K)
    f_in, f_out = hull_depth_interval(masks, w2c, K, carve_masks=fine, margin_px=1.5)
    both = torch.isfinite(z_in) & torch.isfinite(f_in)
    assert float(both.sum()) > 0.95 * float(torch.isfinite(z_in).sum())
    true = depth[both].float()
    assert bool((f_in[both] <= true + 3e-3).all()) and bool((f_out[both] >= true - 3e-3).all())
    coarse_gap, fine_gap = (true - z_in[both]).mean(), (true - f_in[both]).mean()
    assert float(fine_gap) < 0.8 * float(coarse_gap)  # the entry point nearer the surface
    pts, _, ok = hull_point_maps(masks, w2c, K, carve_masks=fine, carve_margin_px=1.5)
    assert torch.equal(ok, torch.isfinite(f_in) & masks)


def test_a_networks_depth_is_mapped_onto_the_hull_and_recovers_what_it_cannot_see(scene):
    """A depth map known only up to an affine map per view (a network's, in its own scale): where the hull
    pins the map down, the fit recovers it; where the hull is loose (view 0 of this scene fits a plane at any
    depth), it leans toward the hull's entry depths. Either way the fused points are closer to the true
    surface than the hull's own entry points, and a depth map of noise stays inside the hull."""
    w2c, K, masks, depth = scene
    z_in, z_out = hull_depth_interval(masks, w2c, K)
    valid = torch.isfinite(z_in)
    warped = torch.where(valid, (depth - 1.5) / 0.8, torch.zeros_like(depth))  # true = 0.8·warped + 1.5
    for v in range(4):
        sel = valid[v]
        a, b, rim, inside = fit_depth_to_intervals(warped[v][sel], z_in[v][sel], z_out[v][sel])
        assert 0 < a <= 0.8 * 1.05 and inside > 0.8
        if v > 0:
            assert a == pytest.approx(0.8, rel=0.15) and b == pytest.approx(1.5, abs=0.3)
    fits = []
    pts, conf, ok = hull_point_maps(masks, w2c, K, depth=warped, fits=fits)
    plain, _, _ = hull_point_maps(masks, w2c, K)
    assert len(fits) == 4 and torch.equal(ok, valid)
    R, t = w2c[:, :3, :3].float(), w2c[:, :3, 3].float()
    z_fused = torch.einsum("vij,vhwj->vhwi", R, pts)[..., 2] + t[:, None, None, 2]
    z_plain = torch.einsum("vij,vhwj->vhwi", R, plain)[..., 2] + t[:, None, None, 2]
    err_fused = (z_fused[valid] - depth[valid].float()).abs()
    err_plain = (z_plain[valid] - depth[valid].float()).abs()
    assert float(err_fused.median()) < 0.6 * float(err_plain.median()) and float(err_fused.mean()) < 0.5 * float(err_plain.mean())
    noise = torch.rand(depth.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 10
    pts_n, _, _ = hull_point_maps(masks, w2c, K, depth=noise)
    z_n = torch.einsum("vij,vhwj->vhwi", R, pts_n)[..., 2] + t[:, None, None, 2]
    assert bool((z_n[valid] >= z_in[valid] - 1e-4).all() and (z_n[valid] <= z_out[valid] + 1e-4).all())


def test_bad_input_is_named():
    m = torch.zeros(2, 8, 8, dtype=torch.bool)
    m[:, 2:5, 2:5] = True
    K = intrinsics(2)
    with pytest.raises(InputError, match="at least 2 views"):
        make_problem(m[:1], K[:1], torch.ones(1))
    with pytest.raises(InputError, match="bool"):
        make_problem(m.float(), K, torch.ones(2))
    empty = m.clone()
    empty[1] = False
    with pytest.raises(InputError, match="view 1: empty mask"):
        make_problem(empty, K, torch.ones(2))


def test_axis_aligning_yaw_squares_a_turned_box_and_keeps_the_quarter_turn_range():
    g = torch.Generator().manual_seed(0)
    box = (torch.rand(4000, 3, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor([0.9, 0.5, 0.4]).double()
    for deg in (0.0, 17.0, -38.0, 44.0):
        turned = box @ turn_about_y(math.radians(deg)).T
        theta = axis_aligning_yaw(turned)
        assert -math.pi / 4 < theta <= math.pi / 4
        back = turned @ turn_about_y(theta).T
        # squared again: the footprint's bounding rectangle is the box's own (up to the quarter turn)
        ext = sorted([float(back[:, 0].amax() - back[:, 0].amin()), float(back[:, 2].amax() - back[:, 2].amin())])
        assert ext == pytest.approx([0.8, 1.8], abs=0.03)
    z_turned = turn_about_y(math.pi / 2) @ torch.tensor([0.0, 0.0, 1.0]).double()
    assert torch.allclose(z_turned, torch.tensor([1.0, 0.0, 0.0]).double(), atol=1e-12)  # +Z towards +X (§4's φ)
