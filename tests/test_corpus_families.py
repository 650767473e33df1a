"""Geometric shape families (solids, thin structures, sweeps) and the `sdf.py` primitives they use.

The primitives are checked against analytic truths and brute force (dense boundary samples); the
families for what their design promises: single solids vary in proportion and include the exact cube
and sphere, thin members stay ≥ 0.03 thick in the canonical cube, shapes depend on the seed only.
"""

from __future__ import annotations

import math

import pytest
import torch

from rpg_cli.corpus import FAMILY_GROUP, HALF_EXTENT, make_parts, make_shape, sample_mesh_surface
from rpg_cli.corpus import sdf as S
from rpg_cli.corpus.families_solids import AXIS_ROTATIONS, SINGLE_PRIMITIVE

GEOMETRIC = [f for f, g in FAMILY_GROUP.items() if g in ("solids", "thin", "sweeps")]
THIN = [f for f, g in FAMILY_GROUP.items() if g == "thin"]


def _points(n: int, lo: float = -1.5, hi: float = 1.5, seed: int = 0, dim: int = 3) -> torch.Tensor:
    return torch.rand(n, dim, generator=torch.Generator().manual_seed(seed)) * (hi - lo) + lo


def _brute_2d(q: torch.Tensor, boundary: torch.Tensor) -> torch.Tensor:
    """Unsigned distance from q [M, 2] to a densely sampled boundary [B, 2]."""
    return torch.cdist(q.double(), boundary.double()).min(dim=1).values.float()


def _winding_inside(q: torch.Tensor, loop: torch.Tensor) -> torch.Tensor:
    """Point-in-polygon by the winding number (angle sum), independent of the ray-crossing rule."""
    a = loop[None].double() - q[:, None].double()
    b = torch.roll(loop, -1, 0)[None].double() - q[:, None].double()
    ang = torch.atan2(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], (a * b).sum(-1))
    return ang.sum(1).abs() > math.pi


def _densify(loop: torch.Tensor, per_edge: int = 2000) -> torch.Tensor:
    t = torch.linspace(0, 1, per_edge)[:, None, None]
    return (loop[None] * (1 - t) + torch.roll(loop, -1, 0)[None] * t).reshape(-1, 2)


# --- planar regions ------------------------------------------------------------------------------
def test_polygon2_exact_distance_and_sign_on_a_star():
    k = 7
    loop = torch.tensor([(math.cos(a) * r, math.sin(a) * r) for a, r in
                         ((2 * math.pi * j / (2 * k), 1.0 if j % 2 == 0 else 0.45) for j in range(2 * k))])
    region = S.polygon2(loop.tolist())
    q = _points(600, -1.3, 1.3, seed=1, dim=2)
    d = region(q)
    ref = _brute_2d(q, _densify(loop))
    assert torch.equal(d > 0, _winding_inside(q, loop))
    assert float((d.abs() - ref).abs().max()) < 2e-3  # boundary samples are ≤ 1e-3 apart
    # orientation does not matter (even-odd), and a hole loop is exact like a subtraction
    assert torch.allclose(S.polygon2(loop.flip(0).tolist())(q), d, atol=1e-6)
    square, hole = [(-1, -1), (1, -1), (1, 1), (-1, 1)], [(-0.4, -0.3), (0.5, -0.3), (0.5, 0.6), (-0.4, 0.6)]
    framed = torch.minimum(S.rect2([1, 1])(q), -S.rect2([0.45, 0.45]).translate([0.05, 0.15])(q))
    assert torch.allclose(S.polygon2(square, hole)(q), framed, atol=1e-6)


def test_polygon2_many_edges_culled_like_all_edges():
    """The grouped, culled nearest-edge query gives exactly what a plain sweep over all edges gives."""
    n = 160
    loop = [(math.cos(2 * math.pi * j / n) * (0.8 + 0.15 * math.sin(5 * 2 * math.pi * j / n)),
             math.sin(2 * math.pi * j / n) * (0.8 + 0.15 * math.sin(5 * 2 * math.pi * j / n))) for j in range(n)]
    region = S.polygon2(loop)
    q = _points(5000, -1.2, 1.2, seed=2, dim=2)
    d = region(q)
    t = torch.tensor(loop)
    assert torch.equal(d > 0, _winding_inside(q, t))
    assert float((d.abs() - _brute_2d(q, _densify(t, 200))).abs().max()) < 2e-3


def test_rounded_polygon_and_strokes_and_arc():
    q = _points(4000, -1.5, 1.5, seed=3, dim=2)
    rect = [(-1.0, -0.5), (1.0, -0.5), (1.0, 0.5), (-1.0, 0.5)]
    assert torch.allclose(S.rounded_polygon2(rect, 0.2)(q), S.rect2([1.0, 0.5], 0.2)(q), atol=1e-5)
    # a square-capped stroke is its rectangle; a round-capped one a stadium
    assert torch.allclose(S.segments2([(-0.5, 0.1)], [(0.5, 0.1)], 0.2, square=True)(q),
                          S.rect2([0.7, 0.2]).translate([0.0, 0.1])(q), atol=1e-5)
    pts = torch.tensor([(-0.8, -0.4), (0.1, 0.5), (0.7, -0.2)])
    stroke = S.polyline2(pts.tolist(), 0.1)(q)
    dense = torch.cat([pts[i] + torch.linspace(0, 1, 3000)[:, None] * (pts[i + 1] - pts[i]) for i in range(2)])
    assert float((stroke - (0.1 - _brute_2d(q, dense))).abs().max()) < 1e-3
    # an arc band: distance to the arc minus the half-width, round ends
    R, alpha, hw = 0.9, 2.0, 0.05
    arc = torch.tensor([(R * math.sin(a), R * math.cos(a)) for a in torch.linspace(-alpha, alpha, 8000).tolist()])
    assert float((S.arc2(R, alpha, hw)(q) - (hw - _brute_2d(q, arc))).abs().max()) < 1e-3


# --- solids from regions -------------------------------------------------------------------------
@pytest.mark.parametrize("axis,half", [("z", [0.5, 0.3, 0.4]), ("y", [0.5, 0.4, 0.3]), ("x", [0.4, 0.5, 0.3])])
def test_extruded_square_is_a_box(axis, half):
    square = S.polygon2([(-0.5, -0.3), (0.5, -0.3), (0.5, 0.3), (-0.5, 0.3)])
    p = _points(20000, seed=4)
    assert torch.allclose(S.extrude(square, 0.4, axis=axis)(p), S.box(half)(p), atol=1e-5)


def test_extrusion_dedups_grid_rows_without_changing_values():
    ax = torch.linspace(-1.0, 1.0, 33)
    grid = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)  # 35,937 ≥ 8,192 rows
    gear = S.polygon2([(math.cos(a) * (1 if k % 2 else 0.8), math.sin(a) * (1 if k % 2 else 0.8))
                       for k, a in enumerate(torch.linspace(0, 2 * math.pi, 61)[:-1].tolist())])
    solid = S.extrude(gear, 0.3, axis="y")
    plain = torch.cat([solid(grid[i:i + 4000]) for i in range(0, grid.shape[0], 4000)])  # batches < 8,192
    assert torch.equal(solid(grid), plain)


def test_rounded_extruded_disc_is_a_rounded_cylinder():
    p = _points(20000, seed=5)
    a = S.extrude(S.circle2(0.7), 0.4, axis="y", radius=0.1)
    b = S.revolve(S.rect2([0.7, 0.4], 0.1))  # the rounded rectangle (r, y) revolved
    assert torch.allclose(a(p), b(p), atol=1e-5)


def test_lathe_rectangle_is_a_cylinder_and_matches_revolve():
    p = _points(20000, seed=6)
    assert torch.allclose(S.lathe([(0, -0.5), (0.6, -0.5), (0.6, 0.5), (0, 0.5)])(p), S.cylinder(0.6, 0.5)(p), atol=1e-5)
    half = [(0.0, -0.6), (0.7, -0.6), (0.3, 0.1), (0.5, 0.6), (0.0, 0.6)]
    full = half[1:-1] + [(-r, y) for r, y in reversed(half[1:-1])]  # the same cross-section, mirrored
    assert torch.allclose(S.lathe(half)(p), S.revolve(S.polygon2(full))(p), atol=1e-5)
    ring = S.lathe([(0.5, -0.2), (1.0, -0.2), (1.0, 0.2), (0.5, 0.2)])  # not on the axis: a closed loop
    assert torch.allclose(ring(p), S.revolve(S.rect2([0.25, 0.2]).translate([0.75, 0.0]))(p), atol=1e-5)


def test_prism_and_wedge():
    p = _points(20000, seed=7)
    square = S.prism(4, math.sqrt(2), 0.3)  # a diamond: the unit square turned by 45°
    assert torch.allclose(square(p), S.box([1.0, 0.3, 1.0]).rotate("y", math.pi / 4)(p), atol=1e-5)
    w = S.wedge([1.0, 0.5, 0.3])(p)
    inside = (p.abs() < torch.tensor([1.0, 0.5, 0.3])).all(1) & (p[:, 1] < 0.5 - 0.5 * (p[:, 0] + 1.0))
    assert torch.equal(w > 0, inside)


# --- tubes ----------------------------------------------------------------------------------------
def test_tube_along_a_straight_polyline_is_a_capsule():
    a, b = torch.tensor([-0.7, -0.3, 0.2]), torch.tensor([0.8, 0.4, -0.1])
    chain = torch.stack([a + t * (b - a) for t in torch.linspace(0, 1, 11)])  # 10 cones: the culled path
    p = _points(6000, seed=8)
    assert torch.allclose(S.tube(chain, 0.15)(p), S.capsule(a.tolist(), b.tolist(), 0.15)(p), atol=1e-5)


def test_round_cone_exact_outside_and_culling_changes_nothing():
    a, b, ra, rb = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.8, 0.3, 0.0]), 0.3, 0.1
    cone = S.round_cones([a.tolist()], [b.tolist()], ra, rb)
    p = _points(3000, seed=9)
    t = torch.linspace(0, 1, 4001)
    balls = (ra + t * (rb - ra) - torch.cdist(p, a + t[:, None] * (b - a))).max(1).values  # union of balls
    v = cone(p)
    out = balls < 0
    assert float((v[out] - balls[out]).abs().max()) < 1e-4  # the hull of the two balls is that union
    assert bool((v[~out] >= balls[~out] - 1e-5).all()) and torch.equal(v > 0, balls > 0)
    # a long varying chain: the per-cell candidate lists give what every cone gives, also far outside
    g = torch.Generator().manual_seed(3)
    pts = torch.cumsum(torch.randn(60, 3, generator=g) * 0.12, 0)
    rad = 0.03 + 0.05 * torch.rand(60, generator=g)
    chain = S.tube(pts, rad)
    q = torch.cat([_points(6000, -1.5, 1.5, seed=10) + pts.mean(0), _points(200, 4.0, 6.0, seed=11)])
    each = torch.stack([S.round_cones(pts[i:i + 1], pts[i + 1:i + 2], rad[i:i + 1], rad[i + 1:i + 2])(q) for i in range(59)])
    assert torch.allclose(chain(q), each.max(0).values, atol=1e-5)
    balls_at = S.rods(pts, pts, rad)(q)  # zero-length cones are balls
    assert torch.allclose(balls_at, (rad - torch.cdist(q, pts)).max(1).values, atol=1e-5)


# --- ellipsoid, rotations, metric -----------------------------------------------------------------
def test_exact_ellipsoid_against_dense_surface():
    p = _points(5000, seed=12)
    assert torch.allclose(S.exact_ellipsoid([0.7, 0.7, 0.7])(p), S.sphere(0.7)(p), atol=1e-5)
    rad = torch.tensor([1.0, 0.3, 0.1])
    th, ph = torch.meshgrid(torch.linspace(0, math.pi, 500), torch.linspace(0, 2 * math.pi, 1000), indexing="ij")
    surf = torch.stack([th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()], -1).reshape(-1, 3) * rad
    q = torch.cat([_points(150, -1.2, 1.2, seed=13), _points(150, -0.9, 0.9, seed=14) * rad])
    q[-40:, 2] = 0.0  # on the plane of the shortest axis: the nearest point may leave it (degenerate case)
    inside = ((q / rad) ** 2).sum(-1) < 1
    ref = torch.cdist(q, surf).min(1).values
    v = S.exact_ellipsoid(rad.tolist())(q)
    assert torch.equal(v > 0, inside) and float((v.abs() - ref).abs().max()) < 2e-3


def test_rotations():
    R = S.random_rotation(0.3, 0.6, 0.9)
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6) and abs(float(torch.det(R)) - 1) < 1e-5
    p = _points(2000, seed=15)
    box = S.box([0.6, 0.3, 0.2])
    Ry = S.rotation_matrix("y", 0.7)
    assert torch.allclose(box.rotate_by(Ry)(p), box.rotate("y", 0.7)(p), atol=1e-6)
    for d in ([1.0, 2.0, 3.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.3, -0.9, 0.1]):
        Q = S.rotation_y_to(d)
        assert torch.allclose(Q @ torch.tensor([0.0, 1.0, 0.0]), torch.tensor(d) / torch.tensor(d).norm(), atol=1e-6)
        assert torch.allclose(Q @ Q.T, torch.eye(3), atol=1e-5)
    assert len(AXIS_ROTATIONS) == 24 and all(abs(float(torch.det(m)) - 1) < 1e-6 for m in AXIS_ROTATIONS)


@pytest.mark.parametrize("name", ["extrude", "lathe", "tube", "arc", "ellipsoid"])
def test_new_primitives_are_close_to_metric(name):
    """|∇f| ≈ 1 almost everywhere (the fields are distances, not just signs)."""
    solid = {
        "extrude": S.extrude(S.rounded_polygon2(S.regular_polygon(5, 0.8), 0.05), 0.3, axis="z", radius=0.05),
        "lathe": S.lathe([(0, -0.8), (0.5, -0.8), (0.2, 0.0), (0.6, 0.7), (0, 0.8)]),
        "tube": S.tube([[math.cos(t) * 0.6, t / 8, math.sin(t) * 0.6] for t in torch.linspace(0, 9, 40).tolist()], 0.08),
        "arc": S.extrude(S.arc2(0.8, 2.0, 0.05), 0.5, axis="z"),
        "ellipsoid": S.exact_ellipsoid([1.0, 0.4, 0.15]),
    }[name]
    p = _points(4000, -1.2, 1.2, seed=16)
    e = torch.eye(3) * 1e-3
    g = torch.stack([(solid(p + e[k]) - solid(p - e[k])) / 2e-3 for k in range(3)], -1).norm(dim=-1)
    assert float(((g - 1).abs() < 0.02).float().mean()) > 0.9


# --- families ------------------------------------------------------------------------------------
def _principal_ratio(s: S.SDF) -> float:
    """Smallest / largest principal extent of a solid's inside (rotation invariant), from a coarse grid."""
    axes = [torch.linspace(float(s.lo[i]), float(s.hi[i]), 28) for i in range(3)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pts = grid[s(grid) > 0]
    ev = torch.linalg.eigvalsh(torch.cov(pts.T.double()))
    return float((ev[0] / ev[-1]).clamp(min=0).sqrt())


@pytest.mark.parametrize("family", sorted(SINGLE_PRIMITIVE))
def test_single_primitive_families_vary_in_proportion(family):
    ratios = []
    for seed in range(16):
        parts = make_parts(family, seed)
        assert len(parts) == 1
        ratios.append(_principal_ratio(parts[0][0]))
    assert max(ratios) - min(ratios) > 0.35, ratios


def test_cube_and_sphere_come_up_regularly():
    p = _points(3000, -1.2, 1.2, seed=17)
    unit_box, unit_ball = S.box([1.0, 1.0, 1.0])(p), S.sphere(1.0)(p)
    cubes = [s for s in range(48) if torch.allclose(make_parts("box", s)[0][0](p), unit_box, atol=1e-6)]
    balls = [s for s in range(48) if torch.allclose(make_parts("ellipsoid", s)[0][0](p), unit_ball, atol=1e-6)]
    assert len(cubes) >= 3 and len(balls) >= 3, (cubes, balls)
    q = _points(3000, -1.0, 1.0, seed=18)
    cube = make_shape("box", cubes[0])  # in the canonical cube: the box of half-size 0.9999 itself
    assert torch.allclose(cube.sdf(q), S.box([HALF_EXTENT] * 3)(q), atol=2e-3)
    ball = make_shape("ellipsoid", balls[0])
    assert torch.allclose(ball.sdf(q), HALF_EXTENT - q.norm(dim=-1), atol=2e-3)


def _ray_thickness(shape, p: torch.Tensor, step: float = 0.0015, reach: float = 0.2) -> torch.Tensor:
    """Thickness at surface points: projected onto the zero set, then marched inwards along the SDF
    gradient until the ray leaves the solid again -> [N]."""
    e = torch.eye(3) * 1e-3

    def grad(x):
        return torch.stack([(shape.sdf(x + e[k]) - shape.sdf(x - e[k])) / 2e-3 for k in range(3)], -1)

    for _ in range(3):
        g = grad(p)
        p = p - shape.sdf(p)[:, None] * g / (g * g).sum(-1, keepdim=True).clamp(min=1e-12)
    g = grad(p)
    g = g / g.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    s = torch.arange(1, int(reach / step) + 1) * step
    vals = shape.sdf((p[:, None] + s[None, :, None] * g[:, None]).reshape(-1, 3)).reshape(p.shape[0], -1)
    out = vals < 0
    first = torch.where(out.any(1), out.float().argmax(1), torch.full((p.shape[0],), len(s) - 1))
    return s[first] - step / 2


@pytest.mark.parametrize("family", THIN)
def test_thin_families_are_at_least_0_03_thick(family):
    for seed in (200_000, 200_001):
        shape = make_shape(family, seed)
        v, f = shape.mesh(64)
        p, _ = sample_mesh_surface(v, f, 300, seed=0)
        th = _ray_thickness(shape, p)
        assert float(th.min()) >= 0.03, (seed, float(th.min()))


@pytest.mark.parametrize("family", GEOMETRIC)
def test_geometric_families_depend_on_the_seed_only(family):
    p = _points(3000, -1.2, 1.2, seed=19)

    def raw(seed):
        parts = make_parts(family, seed)
        return torch.stack([s(p) for s, _ in parts]).max(0).values

    a = raw(7)
    assert torch.equal(a, raw(7))
    assert float((a - raw(8)).abs().max()) > 0.01
