"""Shape families: basic solids (see `registry.py`). Each builder takes a `_P` and returns coloured parts.

One primitive per shape, at any proportion, from 1:1:1 (filling the canonical cube along all three
axes) to very flat or long, in an axis-aligned pose (one of the 24 rotations of the cube) or an
arbitrary one. The exact cube (`box`) and the exact sphere (`ellipsoid`) come up with a fixed
probability, since a model trained on the world must represent them. Sizes are in units where the
longest side is about 2, so the smallest proportion (0.03 of the longest half-side) stays ≥ 0.06 thick
in the canonical cube. Acute corners (cone tips, wedge edges) are rounded by ~0.02: a sharper tip
would be cut short by the marching cubes that normalisation measures the bounding box with.

`pose`, `ratio` and `AXIS_ROTATIONS` are shared with the other geometric family modules.
"""

from __future__ import annotations

import itertools
import math
from typing import Callable

import torch

from rpg_cli.corpus import sdf as S
from rpg_cli.corpus.sdf import SDF
from rpg_cli.corpus.shapes import Part, _P


def _axis_rotations() -> list[torch.Tensor]:
    """The 24 proper rotations that map the coordinate axes onto themselves (exact 0/±1 entries)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = torch.zeros(3, 3)
            for row, (col, sg) in enumerate(zip(perm, signs)):
                m[row, col] = sg
            if float(torch.det(m)) > 0:
                out.append(m)
    return out


AXIS_ROTATIONS: list[torch.Tensor] = _axis_rotations()


def pose(P: _P, s: SDF, aligned: float = 0.5) -> SDF:
    """`s` in an axis-aligned pose (probability `aligned`) or a uniformly random rotation."""
    if P.p(aligned):
        R = AXIS_ROTATIONS[P.i(0, len(AXIS_ROTATIONS) - 1)]
        return s if bool(torch.equal(R, torch.eye(3))) else s.rotate_by(R)
    return s.rotate_by(S.random_rotation(P.u(0, 1), P.u(0, 1), P.u(0, 1)))


def ratio(P: _P, lo: float, full: float = 0.25) -> float:
    """A proportion in [lo, 1]: exactly 1 with probability `full`, else log-uniform."""
    return 1.0 if P.p(full) else lo ** P.u(0.0, 1.0)


def _proportions(P: _P, lo: float, bar: float = 0.045) -> list[float]:
    """Three half-extents, the longest 1, the others `ratio`s in random axis order; thin along at most
    one axis below `bar` (a bar thinner than that is a rod that coarse grids cannot resolve)."""
    h = sorted([ratio(P, lo), ratio(P, lo)])
    h = [1.0, h[0], max(h[1], bar)]
    P.rng.shuffle(h)
    return h


def box(P: _P) -> list[Part]:
    """Boxes from the cube of half-size 1 to slabs and bars, sometimes with rounded edges."""
    if P.p(0.15):
        return [(S.box([1.0, 1.0, 1.0]), P.c(0))]
    half = _proportions(P, 0.03)
    edge = P.u(0.1, 1.0) * min(half) if P.p(0.35) else 0.0
    if sorted(half)[1] < 0.3:  # a bar: edges rounded by about a grid cell (see families_thin.EDGE)
        edge = max(edge, min(0.025, 0.9 * min(half)))
    s = S.rounded_box(half, edge) if edge > 0 else S.box(half)
    return [(pose(P, s), P.c(0))]


def ellipsoid(P: _P) -> list[Part]:
    """Ellipsoids from the sphere to discs and cigars."""
    if P.p(0.2):
        return [(S.sphere(1.0), P.c(0))]
    return [(pose(P, S.exact_ellipsoid(_proportions(P, 0.08, bar=0.1))), P.c(0))]


def cylinder(P: _P) -> list[Part]:
    """Cylinders from thin discs to long rods, along an axis or tilted; sometimes with rounded rims."""
    if P.p(0.15):
        return [(pose(P, S.cylinder(1.0, 1.0), aligned=1.0), P.c(0))]
    k = math.exp(P.u(math.log(1 / 30), math.log(22)))  # half-height / radius
    r, h = (1.0, k) if k < 1 else (1.0 / k, 1.0)
    s = S.extrude(S.circle2(r), h, axis="y", radius=P.u(0.1, 0.6) * min(r, h)) if P.p(0.25) else S.cylinder(r, h)
    return [(pose(P, s, aligned=0.6), P.c(0))]


def cone(P: _P) -> list[Part]:
    """Cones and frusta, squat to spiky (exact distance: a revolved trapezoid, its corners rounded)."""
    k = math.exp(P.u(math.log(0.3), math.log(6.0)))  # half-height / base radius (flatter rims alias)
    rb, h = (1.0, k) if k < 1 else (1.0 / k, 1.0)
    rt = 0.0 if P.p(0.45) else rb * P.u(0.1, 0.9)
    section = [(-rb, -h), (rb, -h), (rt, h), (-rt, h)] if rt > 0 else [(-rb, -h), (rb, -h), (0.0, h)]
    return [(pose(P, S.revolve(S.rounded_polygon2(section, P.u(0.015, 0.03))), aligned=0.6), P.c(0))]


def capsule(P: _P) -> list[Part]:
    """Capsules from nearly a ball to long pills."""
    k = math.exp(P.u(math.log(0.05), math.log(12.0)))  # half-length of the core segment / radius
    r = 1.0 / (1.0 + k)
    a = r * k
    return [(pose(P, S.capsule([0.0, -a, 0.0], [0.0, a, 0.0], r)), P.c(0))]


def torus(P: _P) -> list[Part]:
    """Tori from thin rings to nearly closed doughnuts (tube radius up to 0.95 R)."""
    r = math.exp(P.u(math.log(0.06), math.log(0.95)))
    return [(pose(P, S.torus(1.0, r)), P.c(0))]


def prism(P: _P) -> list[Part]:
    """Regular n-gon prisms, n = 3–8, from tiles to columns, sometimes with rounded rims."""
    n = P.i(3, 8)
    k = math.exp(P.u(math.log(0.03), math.log(5.0)))  # half-height / circumradius
    r, h = (1.0, k) if k < 1 else (1.0 / k, 1.0)
    bevel = P.u(0.1, 0.5) * min(h, r * math.cos(math.pi / n)) if P.p(0.3) else 0.0
    section = S.rounded_polygon2(S.regular_polygon(n, r), P.u(0.01, 0.03))
    return [(pose(P, S.extrude(section, h, axis="y", radius=bevel)), P.c(0))]


def wedge(P: _P) -> list[Part]:
    """Wedges: triangular cross-section (ramp to roof) of any proportion, extruded."""
    hx, hy, hz = 1.0, ratio(P, 0.05), ratio(P, 0.05)
    if max(hy, hz) < 0.1:  # not a needle
        hz = 0.1
    apex = -hx if P.p(0.5) else P.u(-hx, hx)
    section = S.rounded_polygon2([(-hx, -hy), (hx, -hy), (apex, hy)], P.u(0.015, 0.03))
    return [(pose(P, S.extrude(section, hz, axis="z")), P.c(0))]


FAMILIES: dict[str, Callable[[_P], list[Part]]] = {
    "box": box, "ellipsoid": ellipsoid, "cylinder": cylinder, "cone": cone, "capsule": capsule,
    "torus": torus, "prism": prism, "wedge": wedge,
}

SINGLE_PRIMITIVE: frozenset[str] = frozenset(FAMILIES)
"""Families whose every shape is one primitive by design (their variety is proportion and pose)."""
