"""Shape families: organic forms (see `registry.py`). Each builder takes a `_P` and returns coloured parts.

Animals, figures, toys, plants and fruit are smooth unions of primitives placed along a skeleton
(spine, limbs, stems). Raw units are chosen so the longest side is about 2, so the canonical scale is
about 1 and the thinnest features (fins, leaves, legs, antennae, stems: `THIN`, a half-thickness or
radius) stay at least 0.03 thick in the canonical cube.

The private helpers at the top add the primitives these skeletons need beside `sdf.py`: a round cone
(exact), a flat leaf-shaped lens with a rounded rim (exact, constant thickness), primitives placed in an
arbitrary frame, and an n-ary smooth union (one blend radius, box grown once).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

from rpg_cli.corpus import sdf as S
from rpg_cli.corpus.sdf import SDF
from rpg_cli.corpus.shapes import Part, _P

Tensor = torch.Tensor
Vec = Sequence[float]

THIN = 0.022
"""Half-thickness of fins, wings and leaves and the smallest radius of legs, stems and antennae (raw units
≈ canonical, longest side ≈ 2): at least 0.03 thick after normalisation for raw extents up to ≈ 2.9."""

DARK = (0.06, 0.06, 0.07)  # eyes and noses


# --- private primitives ---------------------------------------------------------------------------
def _v(a: Vec) -> Tensor:
    return torch.as_tensor(a, dtype=torch.float32).reshape(3)


def _add(a: Vec, b: Vec, s: float = 1.0) -> list[float]:
    """a + s·b as a list."""
    return [float(a[i]) + s * float(b[i]) for i in range(3)]


def _unit(d: Vec) -> list[float]:
    n = math.sqrt(sum(float(x) * float(x) for x in d)) or 1.0
    return [float(x) / n for x in d]


def _dir(yaw: float, pitch: float) -> list[float]:
    """Unit vector: `yaw` about Y from +Z towards +X, `pitch` up from the horizontal."""
    c = math.cos(pitch)
    return [c * math.sin(yaw), math.sin(pitch), c * math.cos(yaw)]


def _corners(lo: Tensor, hi: Tensor) -> Tensor:
    sel = torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=torch.bool)
    return torch.where(sel, hi, lo)


def _frame(forward: Vec, normal: Vec) -> Tensor:
    """[3, 3] rotation whose columns are local x, y, z in world axes: z along `forward`, y the part of
    `normal` orthogonal to it (another axis if they are parallel), x = y × z (right-handed)."""
    z = _v(_unit(forward))
    y = _v(normal)
    y = y - (y @ z) * z
    if float(y.norm()) < 1e-4:
        alt = torch.tensor([1.0, 0.0, 0.0]) if abs(float(z[0])) < 0.9 else torch.tensor([0.0, 1.0, 0.0])
        y = alt - (alt @ z) * z
    y = y / y.norm()
    x = torch.linalg.cross(y, z)
    return torch.stack([x, y, z], dim=1)


def _place(s: SDF, R: Tensor, t: Vec) -> SDF:
    """The solid `s` (defined in a local frame) placed at world = R·local + t (R orthonormal)."""
    tt = _v(t)
    c = _corners(s.lo, s.hi) @ R.T + tt
    return SDF(lambda p: s((p - tt) @ R), c.min(0).values, c.max(0).values)


def _ellipsoid(radii: Vec) -> SDF:
    """Axis-aligned ellipsoid: `sdf.ellipsoid`'s approximation, raised inside to at least
    r_min·(1 − k0) (a lower bound on the depth: the gap between the ellipsoid and its copy scaled by
    k0 < 1). That makes the centre positive, where the approximation is 0/0 = 0 and a grid point would
    mesh a stray vertex; the sign is exact everywhere."""
    rad = _v(radii)
    rmin = float(rad.min())

    def f(p: Tensor) -> Tensor:
        k0 = (p / rad).norm(dim=-1)
        k1 = (p / (rad * rad)).norm(dim=-1).clamp(min=1e-9)
        d = -(k0 * (k0 - 1.0) / k1)
        return torch.where(k0 < 1.0, torch.maximum(d, rmin * (1.0 - k0)), d)

    return SDF(f, -rad, rad)


def _ell(center: Vec, radii: Vec, forward: Vec | None = None, normal: Vec = (0.0, 1.0, 0.0)) -> SDF:
    """Ellipsoid with half-axes `radii` (local x, y, z), its local z along `forward` (default: world z)."""
    e = _ellipsoid(radii)
    if forward is None:
        return e.translate(center)
    return _place(e, _frame(forward, normal), center)


def _ball(center: Vec, r: float) -> SDF:
    return S.sphere(r).translate(center)


def _cone(a: Vec, b: Vec, ra: float, rb: float) -> SDF:
    """Round cone: the convex hull of the balls (a, ra) and (b, rb); exact distance."""
    ta, tb = _v(a), _v(b)
    axis = tb - ta
    L = float(axis.norm())
    if L <= abs(ra - rb) + 1e-6:  # one ball holds the other
        return _ball(a, ra) if ra >= rb else _ball(b, rb)
    u = axis / L
    sn = (ra - rb) / L  # the side line leans by asin(sn) towards the smaller ball
    cs = math.sqrt(1.0 - sn * sn)

    def f(p: Tensor) -> Tensor:
        q = p - ta
        y = q @ u  # along the axis
        r2 = (q * q).sum(-1)
        x = (r2 - y * y).clamp(min=0.0).sqrt()  # from the axis
        s = y * cs - x * sn  # coordinate along the side line; tangent points at 0 and L·cs
        d = y * sn + x * cs - ra  # to the side line
        d = torch.where(s < 0, r2.sqrt() - ra, d)
        d = torch.where(s > L * cs, (r2 - 2 * L * y + L * L).clamp(min=0.0).sqrt() - rb, d)
        return -d

    lo = torch.minimum(ta - ra, tb - rb)
    hi = torch.maximum(ta + ra, tb + rb)
    return SDF(f, lo, hi)


def _chain(points: Sequence[Vec], radii: Sequence[float]) -> list[SDF]:
    """Round cones joining consecutive skeleton points with per-point radii."""
    return [_cone(points[i], points[i + 1], radii[i], radii[i + 1]) for i in range(len(points) - 1)]


def _lens(half_len: float, half_wid: float, thick: float = THIN) -> SDF:
    """Flat leaf: a 2-D lens (two circular arcs meeting at tips on ±z, half-width `half_wid` on x) in
    the XZ plane, thickened by `thick` on each side with a round rim (exact distance)."""
    b = float(half_len)
    w = float(min(half_wid, 0.95 * b))
    R = (b * b / w + w) / 2.0  # arc radius
    d = R - w  # arc centres at (∓d, 0)

    def f(p: Tensor) -> Tensor:
        ax, az = p[:, 0].abs(), p[:, 2].abs()
        tip = (az - b) * d > ax * b
        d2 = torch.where(tip, torch.sqrt(ax * ax + (az - b) ** 2), torch.sqrt((ax + d) ** 2 + az * az) - R)
        return thick - torch.sqrt(d2.clamp(min=0.0) ** 2 + p[:, 1] ** 2)

    return SDF(f, [-w - thick, -thick, -b - thick], [w + thick, thick, b + thick])


def _leaf(base: Vec, forward: Vec, normal: Vec, half_len: float, half_wid: float, thick: float = THIN,
          sink: float = 0.1) -> SDF:
    """A lens whose base tip sits at `base` (sunk by `sink`·length into what it grows from), pointing
    along `forward`, its flat face towards `normal`."""
    c = _add(base, _unit(forward), half_len * (1.0 - 2.0 * sink))
    return _place(_lens(half_len, half_wid, thick), _frame(forward, normal), c)


def _blend(items: Sequence[SDF], k: float) -> SDF:
    """Smooth union of all `items` with blend radius k (left fold of the polynomial smooth max)."""
    items = list(items)
    if len(items) == 1:
        return items[0]

    def f(p: Tensor) -> Tensor:
        d = items[0](p)
        for s in items[1:]:
            e = s(p)
            h = (0.5 + 0.5 * (d - e) / k).clamp(0.0, 1.0)
            d = e + (d - e) * h + k * h * (1.0 - h)
        return d

    lo = torch.stack([s.lo for s in items]).min(0).values - k
    hi = torch.stack([s.hi for s in items]).max(0).values + k
    return SDF(f, lo, hi)


def _join(items: Sequence[SDF]) -> SDF:
    items = list(items)
    return items[0] if len(items) == 1 else S.union(*items)


def _above(s: SDF, y0: float) -> SDF:
    """The part of `s` with y ≥ y0."""
    return SDF(lambda p: torch.minimum(s(p), p[:, 1] - y0), [float(s.lo[0]), max(float(s.lo[1]), y0), float(s.lo[2])],
               s.hi.tolist())


def _below(s: SDF, y0: float) -> SDF:
    """The part of `s` with y ≤ y0."""
    return SDF(lambda p: torch.minimum(s(p), y0 - p[:, 1]), s.lo.tolist(),
               [float(s.hi[0]), min(float(s.hi[1]), y0), float(s.hi[2])])


def _on_ellipsoid(center: Vec, radii: Vec, d: Vec, inset: float = 0.0) -> list[float]:
    """The point of the axis-aligned ellipsoid (center, radii) in parametric direction d, moved by
    `inset` towards the centre."""
    u = _unit(d)
    p = [float(center[i]) + float(radii[i]) * u[i] for i in range(3)]
    return _add(p, _unit([p[i] - float(center[i]) for i in range(3)]), -inset)


def _eyes(center: Vec, radii: Vec, d: Vec, r: float) -> SDF:
    """A left/right pair of eyes on an axis-aligned head ellipsoid."""
    return S.sphere(r).translate(_on_ellipsoid(center, radii, d, inset=0.3 * r)).mirror_x()


# --- animals --------------------------------------------------------------------------------------
def fish(P: _P) -> list[Part]:
    """Forward +z. Body of three blended pieces, forked or round tail, 1–2 dorsal fins, paired fins."""
    L = P.u(1.4, 1.7)
    h = L * P.u(0.13, 0.3)
    w = h * P.u(0.4, 0.85)
    zt = -0.5 * L
    head_c, head_r = [0.0, -0.05 * h, 0.3 * L], [0.85 * w, 0.8 * h, 0.2 * L]
    rm = min(w, h)
    body = _blend([
        _ell([0, 0, 0.08 * L], [w, h, 0.36 * L]),
        _ell(head_c, head_r),
        _cone([0, 0, -0.1 * L], [0, 0.02 * h, zt], 0.8 * rm, max(0.045, 0.3 * rm)),
    ], 0.08)
    parts: list[Part] = []
    if P.p(0.4):  # belly: the same solid in its own colour (listed first, so it wins the tie)
        parts.append((_below(body, -P.u(0.2, 0.5) * h), P.c(3)))
    parts.append((body, P.c(0)))
    root = [0.0, 0.02 * h, zt + 0.03]
    tl = L * P.u(0.17, 0.28)
    if P.p(0.75):  # forked tail: two lobes
        a = P.u(0.35, 0.8)
        lobes = [_leaf(root, [0, sy * math.sin(a), -math.cos(a)], [1, 0, 0], tl / 2, tl * P.u(0.14, 0.28))
                 for sy in (-1, 1)]
    else:  # one rounded paddle
        lobes = [_leaf(root, [0, 0, -1], [1, 0, 0], tl / 2, tl * P.u(0.3, 0.45))]
    parts.append((_join(lobes), P.c(1)))
    dorsal = []
    for k in range(P.i(1, 2)):
        z0 = P.u(-0.12, 0.12) * L if k == 0 else -0.22 * L
        b = P.u(0.3, 1.0)
        hl = L * P.u(0.1, 0.2) * (0.7 if k else 1.0)
        dorsal.append(_leaf([0, 0.72 * h, z0], [0, math.sin(b), -math.cos(b)], [1, 0, 0], hl, hl * P.u(0.25, 0.5), sink=0.0))
    parts.append((_join(dorsal), P.c(1)))
    c = P.u(0.4, 1.0)
    hl = L * P.u(0.07, 0.13)
    pect = _leaf([0.55 * w, -0.3 * h, 0.2 * L], [math.sin(c), -0.3, -math.cos(c)], [0, 1, 0.3], hl, hl * 0.45)
    parts.append((pect.mirror_x(), P.c(2)))
    if P.p(0.5):  # pelvic pair
        hl = L * P.u(0.05, 0.09)
        pel = _leaf([0.3 * w, -0.75 * h, 0.0], [0.4, -0.6, -1.0], [0, 0.3, 1], hl, hl * 0.45)
        parts.append((pel.mirror_x(), P.c(2)))
    if P.p(0.5):  # anal fin
        hl = L * P.u(0.05, 0.1)
        parts.append((_leaf([0, -0.6 * h, -0.22 * L], [0, -0.6, -1.0], [1, 0, 0], hl, hl * 0.45, sink=0.0), P.c(1)))
    re = min(0.08, max(0.035, P.u(0.1, 0.17) * h))
    parts.append((_eyes(head_c, head_r, [0.55, 0.35, 0.75], re), DARK))
    return parts


def whale(P: _P) -> list[Part]:
    """Cetaceans, forward +z: a tapering spine of round cones, horizontal flukes, flippers; dolphin
    (beak, dorsal fin), baleen whale (long flat head) or sperm whale (blunt box head)."""
    kind = P.i(0, 2)  # 0 baleen, 1 dolphin, 2 sperm
    L = P.u(1.45, 1.75)
    r = L * P.u(0.1, 0.15)
    arch = P.u(-0.05, 0.1) * L
    n = 11
    peak = P.u(0.2, 0.4)

    def prof(t: float) -> float:  # smooth radius profile along the spine, head (t = 0) to tail (t = 1)
        if t < peak:
            return (0.95 if kind == 2 else 0.6) + (0.05 if kind == 2 else 0.4) * math.sin(0.5 * math.pi * t / peak)
        return 1.0 - 0.84 * ((t - peak) / (1.0 - peak)) ** 1.5

    ts = [i / (n - 1) for i in range(n)]
    zs = [0.45 * L - L * 0.9 * t for t in ts]
    ys = [arch * math.sin(math.pi * t) for t in ts]
    rs = [max(THIN * 1.6, r * prof(t)) for t in ts]
    items = _chain([[0, y, z] for y, z in zip(ys, zs)], rs)
    if kind == 1:  # melon and beak
        items.append(_ball([0, 0.1 * r, 0.42 * L], 0.7 * r))
        items.append(_cone([0, -0.15 * r, 0.45 * L], [0, -0.25 * r, 0.45 * L + P.u(0.5, 1.0) * r], 0.35 * r, 0.2 * r))
    elif kind == 2:
        items.append(S.rounded_box([0.8 * r, 0.9 * r, 0.22 * L], 0.5 * r).translate([0, 0.05 * r, 0.36 * L]))
    else:
        items.append(_ell([0, -0.15 * r, 0.42 * L], [0.8 * r, 0.55 * r, 0.16 * L]))
    body = _blend(items, 0.1)
    parts: list[Part] = []
    if P.p(0.5):
        parts.append((_below(body, ys[4] - P.u(0.1, 0.5) * r), P.c(3)))
    parts.append((body, P.c(0)))
    f = P.u(0.6, 1.1)
    hl = L * P.u(0.09, 0.14)
    tail = [0.0, ys[-1], zs[-1] + 0.02]
    fluke = _leaf(tail, [math.sin(f), 0.0, -math.cos(f)], [0, 1, 0], hl, hl * P.u(0.3, 0.45), sink=0.05)
    parts.append((fluke.mirror_x(), P.c(1)))
    hl = L * (P.u(0.16, 0.24) if kind == 0 and P.p(0.4) else P.u(0.07, 0.11))
    g = P.u(0.5, 1.1)
    flip = _leaf([0.55 * r, ys[2] - 0.5 * r, zs[2] - 0.1 * r], [math.sin(g), -0.5, -math.cos(g)], [0, 1, 0.2],
                 hl, hl * P.u(0.25, 0.4))
    parts.append((flip.mirror_x(), P.c(1)))
    if kind == 1 or P.p(0.3):
        hl = L * P.u(0.06, 0.1)
        b = P.u(0.5, 1.0)
        parts.append((_leaf([0, ys[6] + 0.75 * rs[6], zs[6] + 0.3 * r], [0, math.sin(b), -math.cos(b)], [1, 0, 0],
                            hl, hl * 0.5, sink=0.0), P.c(1)))
    if P.p(0.6):
        er = max(0.03, 0.12 * r)
        parts.append((_ball([0.6 * r, ys[1] - 0.1 * r, zs[0] - 0.05 * L], er).mirror_x(), DARK))
    return parts


def quadruped(P: _P) -> list[Part]:
    """Four-legged animals, forward +z: torso, four two-segment legs (walking pose), neck of any length,
    head and snout, ears (pointed, floppy or round), optional horns, hooves, tail."""
    B = P.u(0.75, 1.0)
    leg = P.u(0.45, 0.8)
    rt = P.u(0.15, 0.24)
    yt = leg + 0.5 * rt
    hip, sho = [0.0, yt, -B / 2], [0.0, yt + P.u(-0.04, 0.1), B / 2]
    items = [_cone(hip, sho, rt * P.u(0.85, 1.05), rt),
             _ell([0, yt - 0.1 * rt, 0.0], [0.95 * rt, 0.95 * rt, 0.42 * B])]
    rl = max(THIN * 2, rt * P.u(0.28, 0.42))
    swing = P.u(0.0, 0.45)
    feet = []
    for k, (sx, z) in enumerate([(-1, B / 2 - 0.7 * rl), (1, B / 2 - 0.7 * rl), (-1, -B / 2 + 0.7 * rl), (1, -B / 2 + 0.7 * rl)]):
        front = z > 0
        a1 = swing * (1 if (k in (0, 3)) else -1) + P.u(-0.08, 0.08)
        bend = P.u(0.05, 0.35) * (1 if front else -1)
        top = [sx * rt * 0.55, yt - 0.2 * rt, z]
        knee = _add(top, [0, -math.cos(a1), math.sin(a1)], leg * 0.5)
        a2 = a1 - bend
        foot = _add(knee, [0, -math.cos(a2), math.sin(a2)], leg * 0.5)
        items += _chain([top, knee, foot], [rl * 1.35, rl, rl * 0.8])
        feet.append(foot)
    neck_a = P.u(0.3, 1.3)
    ln = P.u(0.12, 0.35) if P.p(0.7) else P.u(0.4, 0.7)
    rn = rt * P.u(0.45, 0.65)
    nb = _add(sho, [0, 0.3 * rt, 0.1 * rt])
    ne = _add(nb, [0, math.sin(neck_a), math.cos(neck_a)], ln)
    rh = rt * P.u(0.55, 0.8)
    head_c = _add(ne, [0, 0.2 * rh, 0.4 * rh])
    items.append(_cone(nb, ne, rn * 1.2, rn))
    items.append(_ell(head_c, [0.8 * rh, 0.85 * rh, 1.05 * rh]))
    sa = P.u(-0.9, 0.0)
    sl = rh * P.u(0.5, 1.4)
    snout_end = _add(head_c, [0, math.sin(sa), math.cos(sa)], rh * 0.6 + sl)
    items.append(_cone(_add(head_c, [0, 0, 0.3 * rh]), snout_end, 0.6 * rh, max(THIN * 2, 0.38 * rh)))
    nt = P.i(1, 4)
    tb = [0.0, yt + 0.3 * rt, -B / 2 - 0.5 * rt]
    ta = P.u(-1.3, 0.6)
    tl = P.u(0.15, 0.5)
    pts = [tb]
    for i in range(nt):
        pts.append(_add(pts[-1], [0, math.sin(ta - 0.3 * i), -math.cos(ta - 0.3 * i)], tl / nt))
    rs = [max(THIN, rl * (0.8 - 0.5 * i / nt)) for i in range(nt + 1)]
    items += _chain(pts, rs)
    body = _blend(items, 0.06)
    parts: list[Part] = [(body, P.c(0))]
    ear = P.i(0, 2)
    eb = _on_ellipsoid(head_c, [0.8 * rh, 0.85 * rh, 1.05 * rh], [0.5, 0.8, -0.2], inset=0.25 * rh)
    el = rh * P.u(0.5, 1.1)
    if ear == 0:  # pointed
        e = _cone(eb, _add(eb, _unit([0.35, 1.0, -0.1]), el), 0.3 * rh, THIN)
    elif ear == 1:  # floppy
        e = _leaf(eb, [0.6, -0.8, -0.1], [1, 0.3, 0], el * 0.6, el * 0.3, thick=max(THIN, 0.08 * rh))
    else:  # round
        e = _ell(eb, [0.3 * rh, 0.32 * rh, 0.12 * rh])
    parts.append((e.mirror_x(), P.c(1)))
    if P.p(0.3):  # horns
        hb = _on_ellipsoid(head_c, [0.8 * rh, 0.85 * rh, 1.05 * rh], [0.3, 1.0, 0.1], inset=0.2 * rh)
        hm = _add(hb, _unit([0.6, 0.7, -0.2]), rh * P.u(0.4, 0.8))
        ht = _add(hm, _unit([0.1, 0.8, P.u(-0.9, 0.4)]), rh * P.u(0.3, 0.9))
        parts.append((_join(_chain([hb, hm, ht], [0.22 * rh, 0.14 * rh + THIN / 2, THIN])).mirror_x(), P.c(2)))
    if P.p(0.5):  # hooves / paws
        parts.append((_join([_ell(_add(f, [0, -0.2 * rl, 0.15 * rl]), [rl * 1.0, rl * 0.6, rl * 1.2]) for f in feet]), P.c(3)))
    er = max(0.028, 0.16 * rh)
    parts.append((_eyes(head_c, [0.8 * rh, 0.85 * rh, 1.05 * rh], [0.6, 0.4, 0.7], er), DARK))
    if P.p(0.5):
        parts.append((_ball(snout_end, max(0.03, 0.45 * rh * 0.5)), DARK))
    return parts


def bird(P: _P) -> list[Part]:
    """Birds, forward +z: egg body, head and beak, folded or spread wings, tail fan, legs on a perch."""
    Lb = P.u(0.55, 0.8)
    rb = Lb * P.u(0.32, 0.45)
    flying = P.p(0.35)
    tilt = 0.0 if flying else P.u(0.1, 0.6)
    up = [0.0, math.sin(tilt), math.cos(tilt)]  # body axis, head end
    c0 = [0.0, 0.0, 0.0]
    rh = rb * P.u(0.5, 0.7)
    head_c = _add(c0, up, Lb * 0.55)
    head_c[1] += rb * 0.55
    items = [_ell(c0, [rb, rb * 0.95, Lb * 0.5], forward=up), _ball(head_c, rh),
             _cone(_add(c0, up, Lb * 0.3), head_c, rb * 0.6, rh * 0.8)]
    body = _blend(items, 0.1)
    parts: list[Part] = [(body, P.c(0))]
    bl = rh * P.u(0.6, 1.8)
    bdir = _unit([0, P.u(-0.5, 0.1), 1])
    beak = _cone(_add(head_c, bdir, rh * 0.6), _add(head_c, bdir, rh * 0.6 + bl), rh * P.u(0.3, 0.45), THIN)
    parts.append((beak, P.c(3)))
    parts.append((_eyes(head_c, [rh, rh, rh], [0.7, 0.35, 0.6], max(0.028, 0.16 * rh)), DARK))
    if flying:
        span = P.u(0.5, 0.75)
        a = P.u(-0.15, 0.35)
        wb = [0.5 * rb, 0.2 * rb, 0.05 * Lb]
        wing = _leaf(wb, [math.cos(a), math.sin(a), -0.25], [0, 1, 0], span / 2, span * P.u(0.14, 0.22))
        if P.p(0.5):  # two-segment wing, the outer half swept back
            tip = _add(wb, _unit([math.cos(a), math.sin(a), -0.25]), span * 0.8)
            wing = S.union(wing, _leaf(tip, [1.0, math.sin(a) - 0.2, -0.7], [0, 1, 0], span * 0.3, span * 0.1))
        parts.append((wing.mirror_x(), P.c(1)))
    else:
        wb = _add(c0, up, 0.25 * Lb)
        wb[0] = 0.75 * rb
        wing = _leaf(wb, [0.15, -math.sin(tilt) - 0.15, -math.cos(tilt)], [1, 0.1, 0], Lb * 0.5, rb * P.u(0.4, 0.65),
                     thick=max(THIN, 0.05 * rb), sink=0.05)
        parts.append((wing.mirror_x(), P.c(1)))
    nf = P.i(1, 5)
    tb = _add(c0, up, -0.4 * Lb)
    spread = P.u(0.15, 0.5)
    tails = []
    for i in range(nf):
        yaw = math.pi + (spread * (i - (nf - 1) / 2) / max(nf - 1, 1) if nf > 1 else 0.0)
        d = _dir(yaw, -tilt * 0.8 + P.u(-0.1, 0.15))
        tails.append(_leaf(tb, d, [0, 1, 0], Lb * P.u(0.25, 0.45), Lb * P.u(0.07, 0.12)))
    parts.append((_join(tails), P.c(2)))
    if not flying:
        hipy = -rb * 0.7
        ll = P.u(0.15, 0.35)
        legs, toes = [], []
        for sx in (-1, 1):
            top = [sx * 0.35 * rb, hipy + 0.1 * rb, 0.0]
            foot = [sx * 0.35 * rb, hipy - ll, 0.05 * rb]
            legs.append(_cone(top, foot, THIN * 1.4, THIN))
            for yaw in (-0.5, 0.0, 0.5, math.pi):
                toes.append(_cone(foot, _add(foot, _dir(yaw, -0.1), 0.12 if yaw < 3 else 0.07), THIN, THIN))
        parts.append((_join(legs + toes), P.c(3)))
        if P.p(0.6):  # perch branch under the toes
            y = hipy - ll - THIN - 0.05
            parts.append((_cone([-P.u(0.4, 0.8), y, 0.06], [P.u(0.4, 0.8), y + P.u(-0.1, 0.1), 0.02], 0.055, 0.045), P.c(1)))
    if P.p(0.3):  # crest
        parts.append((_leaf(_add(head_c, [0, 0.7 * rh, 0]), [0, 0.7, -0.7], [1, 0, 0], rh * 0.7, rh * 0.3), P.c(2)))
    return parts


def insect(P: _P) -> list[Part]:
    """Insects, forward +z: head, thorax, abdomen (a thin waist or blended), six legs, antennae, wings
    (none, a pair, two pairs or beetle shells)."""
    rt = P.u(0.13, 0.2)
    la = P.u(0.3, 0.55)
    waist = P.p(0.4)
    thorax_c = [0.0, 0.45, 0.0]
    head_r = rt * P.u(0.7, 1.05)
    head_c = _add(thorax_c, [0, 0.05, rt * 0.9 + head_r * 0.8 + (0.06 if waist else 0.0)])
    ab_c = _add(thorax_c, [0, 0.05 * P.u(-1, 1), -(rt * 0.9 + la * 0.9 + (0.1 if waist else 0.0))])
    ab_r = [rt * P.u(0.9, 1.35), rt * P.u(0.8, 1.2), la]
    thor = _ell(thorax_c, [rt, rt * 0.85, rt * 1.1])
    head = _ball(head_c, head_r)
    abd = _ell(ab_c, ab_r)
    if waist:  # ant-like: separate pieces on a thin stalk
        stalk = [_cone(thorax_c, ab_c, THIN * 1.2, THIN * 1.2), _cone(thorax_c, head_c, THIN * 1.5, THIN * 1.5)]
        body = S.union(thor, head, abd, *stalk)
    else:
        body = _blend([thor, head, abd], 0.06)
    parts: list[Part] = [(body, P.c(0))]
    legs = []
    lf = P.u(0.3, 0.55)
    for i, z in enumerate((0.6, 0.0, -0.6)):
        base = _add(thorax_c, [0.6 * rt, -0.3 * rt, z * rt])
        yaw = math.pi / 2 - 0.6 * (1 - i) + P.u(-0.15, 0.15)
        knee = _add(base, _dir(yaw, P.u(0.3, 0.8)), lf)
        foot = [knee[0] + lf * 0.5 * math.sin(yaw), 0.0 + THIN, knee[2] + lf * 0.5 * math.cos(yaw)]
        legs.append(_join(_chain([base, knee, foot], [THIN * 1.6, THIN * 1.2, THIN])))
    parts.append((_join(legs).mirror_x(), P.c(1)))
    al = P.u(0.25, 0.55)
    ab = _on_ellipsoid(head_c, [head_r] * 3, [0.35, 0.6, 0.7], inset=0.1)
    am = _add(ab, _unit([0.35, P.u(0.4, 1.2), 1.0]), al * 0.5)
    at = _add(am, _unit([0.3, P.u(-0.4, 0.4), 1.0]), al * 0.5)
    ant = _join(_chain([ab, am, at], [THIN, THIN, THIN]) + ([_ball(at, THIN * 2.2)] if P.p(0.3) else []))
    parts.append((ant.mirror_x(), P.c(2)))
    wings = P.i(0, 3)  # 0 none, 1 one pair, 2 two pairs, 3 beetle shells
    if wings == 3:
        shell = _ell([0.5 * ab_r[0], ab_c[1] + 0.35 * ab_r[1], ab_c[2] + 0.1 * la], [ab_r[0] * 0.62, ab_r[1] * 0.85, la * 1.0])
        parts.append((shell.mirror_x(), P.c(3)))
    elif wings:
        wl = P.u(0.3, 0.55)
        wb = _add(thorax_c, [0.3 * rt, 0.7 * rt, 0.0])
        w = [_leaf(wb, [P.u(0.3, 1.0), P.u(0.0, 0.4), -1.0], [0, 1, 0], wl, wl * P.u(0.25, 0.4))]
        if wings == 2:
            w.append(_leaf(_add(wb, [0, 0, -0.4 * rt]), [P.u(0.5, 1.5), 0.1, -1.0], [0, 1, 0], wl * 0.8, wl * 0.25))
        parts.append((_join(w).mirror_x(), P.c(3)))
    parts.append((_eyes(head_c, [head_r] * 3, [0.7, 0.3, 0.6], head_r * P.u(0.3, 0.45)), DARK))
    return parts


def snake(P: _P) -> list[Part]:
    """Snakes and worms: a tapering tube of round cones along an S-curve, a flat coil or a rising coil,
    optionally with the head raised; banded colours alternate between two parts."""
    style = P.i(0, 2)
    r = P.u(0.06, 0.1)
    n = P.i(10, 14)  # segments of the S-curve; coils get 10 per turn
    pts: list[list[float]] = []
    if style == 0:  # S-curve on the ground, length ≈ 1.9
        amp, waves = P.u(0.15, 0.35), P.u(1.0, 2.2)
        for i in range(n + 1):
            t = i / n
            pts.append([amp * math.sin(2 * math.pi * waves * t), r, 0.95 - 1.9 * t])
    elif style == 1:  # flat spiral, turns spaced ≥ 2.6 r
        turns = P.u(1.3, 2.2)
        gap = 2.6 * r + 0.04
        r_out = min(0.85, 0.25 + gap * turns)
        m = math.ceil(10 * turns)
        for i in range(m + 1):
            t = i / m
            a = 2 * math.pi * turns * t
            rad = r_out - gap * turns * t
            pts.append([rad * math.cos(a), r, rad * math.sin(a)])
    else:  # rising coil
        turns = P.u(1.2, 2.5)
        pitch = 2.2 * r + 0.05
        rc = P.u(0.35, 0.6)
        m = math.ceil(10 * turns)
        for i in range(m + 1):
            t = i / m
            a = 2 * math.pi * turns * t
            pts.append([rc * math.cos(a), r + pitch * turns * t, rc * math.sin(a)])
        pts = pts[::-1]  # head at the top
    m = len(pts)
    rs = [max(THIN, r * min(1.0, 1.3 * (1 - i / (m - 1)) + 0.25) * (0.8 if i == 0 else 1.0)) for i in range(m)]
    if P.p(0.4) and style != 2:  # raise the head
        hr = P.u(0.2, 0.45)
        k = max(3, m // 5)
        for i in range(k):
            pts[i][1] += hr * (1 - i / k) ** 2
    segs = _chain(pts, rs)
    d = _unit([pts[0][i] - pts[1][i] for i in range(3)])
    head_c = _add(pts[0], d, 0.4 * r)
    head = _ell(head_c, [r * 1.3, r * 0.8, r * 1.7], forward=d)
    banded = P.p(0.4)
    parts: list[Part] = []
    if banded:
        parts.append((_join([head] + segs[1::2]), P.c(0)))
        parts.append((_join(segs[0::2]), P.c(1)))
    else:
        parts.append((_join([_blend([head, segs[0]], 0.03)] + segs[1:]), P.c(0)))
    side = _unit([d[2], 0.0, -d[0]])
    eye_at = _add(_add(head_c, side, r * 0.95), [0, 0.35 * r, 0])
    eye2 = _add(_add(head_c, side, -r * 0.95), [0, 0.35 * r, 0])
    parts.append((S.union(_ball(eye_at, max(0.028, 0.3 * r)), _ball(eye2, max(0.028, 0.3 * r))), DARK))
    if P.p(0.4):  # forked tongue
        tip = _add(head_c, d, r * 1.7)
        fork = _add(tip, d, 0.1)
        tongue = [_cone(_add(head_c, d, r), fork, THIN, THIN)]
        for s in (-1, 1):
            tongue.append(_cone(fork, _add(_add(fork, d, 0.07), side, s * 0.05), THIN, THIN))
        parts.append((_join(tongue), P.c(2)))
    return parts


# --- figures and toys -----------------------------------------------------------------------------
def figure(P: _P) -> list[Part]:
    """Humanoid figures, height ≈ 2, facing +z: torso, head, two-segment arms and legs posed by joint
    angles (standing, walking, waving, arms up, sitting on a block), optional hair or hat."""
    pose = P.i(0, 4)  # 0 stand, 1 walk, 2 wave, 3 arms up, 4 sit
    s = P.u(0.9, 1.05)
    th = 0.45 * s  # thigh and shin length
    ua, fa = 0.32 * s, 0.3 * s
    hip_y = 2 * th + 0.08
    sho_y = hip_y + 0.55 * s
    hw, sw = P.u(0.09, 0.13) * s, P.u(0.17, 0.24) * s
    chest = _ell([0, sho_y - 0.16 * s, 0], [sw * 0.95, 0.2 * s, 0.12 * s * P.u(0.9, 1.3)])
    belly = _ell([0, hip_y + 0.16 * s, 0], [sw * 0.75, 0.2 * s, 0.11 * s * P.u(0.9, 1.4)])
    pelvis = _ell([0, hip_y + 0.02, 0], [hw + 0.07 * s, 0.1 * s, 0.1 * s])
    rh = P.u(0.11, 0.14) * s
    head_c = [0.0, sho_y + 0.06 * s + rh * 1.1, 0.0]
    neck = _cone([0, sho_y - 0.05, 0], [0, head_c[1] - 0.5 * rh, 0], 0.055 * s, 0.045 * s)
    # joint angles: arms as (abduction from the side, forward swing, elbow bend); legs (swing, knee bend)
    if pose == 0:
        arm = [(P.u(0.05, 0.3), P.u(-0.2, 0.2), P.u(0.0, 0.4)) for _ in range(2)]
        legs = [(P.u(-0.1, 0.1), P.u(0.0, 0.1)) for _ in range(2)]
    elif pose == 1:
        a = P.u(0.25, 0.5)
        arm = [(0.1, -a, 0.3), (0.1, a, 0.5)]
        legs = [(a, 0.15), (-a, 0.45)]
    elif pose == 2:
        arm = [(P.u(0.05, 0.2), 0.0, 0.2), (P.u(1.8, 2.6), 0.0, P.u(0.4, 1.2))]
        legs = [(0.0, 0.05), (0.0, 0.05)]
    elif pose == 3:
        arm = [(P.u(2.4, 2.9), 0.0, P.u(0.0, 0.4)) for _ in range(2)]
        legs = [(0.0, 0.05), (0.0, 0.05)]
    else:
        arm = [(0.1, P.u(0.3, 0.8), P.u(0.3, 0.9)) for _ in range(2)]
        legs = [(P.u(1.3, 1.6), P.u(1.3, 1.6)) for _ in range(2)]
    # arms: the right arm (−x) first, then the left; world x of the side = sx
    arm_items, hands, leg_items, feet = [], [], [], []
    ra = 0.05 * s * P.u(0.9, 1.2)
    for sx, (ab, fw, el) in zip((-1, 1), arm):
        sh = [sx * (sw + 0.02), sho_y - 0.05, 0.0]
        d1 = _unit([sx * math.sin(ab) * math.cos(fw), -math.cos(ab) * math.cos(fw), math.sin(fw)])
        elbow = _add(sh, d1, ua)
        d2 = _unit(_add(d1, [0.0, math.sin(el) * 0.4 if ab > 1.5 else 0.0, math.sin(el)]))
        wrist = _add(elbow, d2, fa)
        arm_items += _chain([sh, elbow, wrist], [ra * 1.2, ra, ra * 0.8])
        hands.append(_ball(_add(wrist, d2, 0.03 * s), ra * 1.25))
    rl = 0.075 * s * P.u(0.9, 1.2)
    for sx, (sg, kn) in zip((-1, 1), legs):
        hp = [sx * hw, hip_y, 0.0]
        d1 = [0.0, -math.cos(sg), math.sin(sg)]
        knee = _add(hp, d1, th)
        d2 = [0.0, -math.cos(sg - kn), math.sin(sg - kn)]
        ankle = _add(knee, d2, th)
        leg_items += _chain([hp, knee, ankle], [rl * 1.25, rl, rl * 0.75])
        fd = _unit([0.0, 0.0, 1.0]) if pose != 4 else _unit([0.0, -0.2, 1.0])
        feet.append(_ell(_add(ankle, [0, -0.03, 0.06 * s]), [0.055 * s, 0.045 * s, 0.12 * s], forward=fd))
    parts: list[Part] = [
        (_blend([chest, belly, neck] + arm_items[:1] + arm_items[2:3], 0.05), P.c(0)),
        (_join(arm_items[1:2] + arm_items[3:]), P.c(0)),
        (_blend([pelvis] + leg_items, 0.04), P.c(1)),
        (_join(feet), P.c(3)),
        (S.union(_ell(head_c, [rh, rh * 1.12, rh * 1.05]), *hands), P.c(2)),
    ]
    extra = P.i(0, 2)
    if extra == 1:  # hair cap
        parts.append((_above(_ell(_add(head_c, [0, 0.02, -0.015]), [rh * 1.08, rh * 1.2, rh * 1.13]), head_c[1] - 0.1 * rh), P.c(1)))
    elif extra == 2:  # hat: brim and crown
        top = head_c[1] + rh * 0.85
        hat = S.union(S.cylinder(rh * P.u(1.3, 1.8), 0.022).translate([0, top, 0]),
                      S.cylinder(rh * 0.9, P.u(0.06, 0.14)).translate([0, top + 0.08, 0]))
        parts.append((hat, P.c(3)))
    if pose == 4:  # the block it sits on
        seat_y = hip_y - 0.09
        parts.append((S.box([0.28, seat_y / 2 + 0.0, 0.25]).translate([0, seat_y / 2, -0.05]), P.c(3)))
    return parts


def plush(P: _P) -> list[Part]:
    """Plush toys (teddy, bunny, cat): a big head on a pear body, stubby limbs, ears, snout, eyes;
    sitting or standing; optional belly patch, foot pads, bow."""
    sitting = P.p(0.6)
    rb = P.u(0.3, 0.4)
    rh = rb * P.u(1.0, 1.35)
    by = 0.5 if sitting else 0.75
    body = _blend([_ell([0, by, 0], [rb, rb * 1.2, rb * 0.9]), _ell([0, by + 0.7 * rb, 0], [rb * 0.7, rb * 0.6, rb * 0.65])], 0.1)
    head_c = [0.0, by + 1.2 * rb + 0.8 * rh, 0.05]
    head_r = [rh, rh * 0.92, rh * 0.9]
    head = _ell(head_c, head_r)
    rl = rb * P.u(0.35, 0.5)
    limbs = []
    for sx in (-1, 1):  # arms
        a = [sx * rb * 0.8, by + 0.6 * rb, 0.0]
        limbs += [_cone(a, _add(a, _unit([sx * 0.7, -0.6, P.u(0.1, 0.7)]), rb * P.u(0.6, 0.9)), rl, rl * 0.9)]
    feet = []
    for sx in (-1, 1):  # legs
        a = [sx * rb * 0.5, by - 0.6 * rb, 0.05]
        e = _add(a, [sx * 0.1, 0.0, 1.0], rb * 0.9) if sitting else _add(a, [sx * 0.05, -1.0, 0.1], by - 0.6 * rb - rl * 0.7)
        e[1] = max(e[1], rl * 1.05)
        limbs.append(_cone(a, e, rl * 1.15, rl * 1.05))
        fd = [0.0, 0.0, 1.0] if sitting else [0.0, -1.0, 0.0]
        feet.append(_ell(_add(e, fd, rl * 0.95), [rl * 0.8, rl * 0.8, 0.04] if sitting else [rl * 0.85, 0.04, rl * 0.9],
                         forward=None))
    parts: list[Part] = [(_blend([body] + limbs, 0.06), P.c(0)), (head, P.c(0))]
    kind = P.i(0, 2)  # 0 bear, 1 bunny, 2 cat
    if kind == 0:
        ear = _ball(_on_ellipsoid(head_c, head_r, [0.65, 0.75, -0.1], inset=0.1 * rh), rh * P.u(0.28, 0.38))
    elif kind == 1:
        eb = _on_ellipsoid(head_c, head_r, [0.35, 0.9, -0.1], inset=0.2 * rh)
        el = rh * P.u(0.8, 1.3)
        ed = _unit([0.25, 1.0, -0.1])
        ear = _ell(_add(eb, ed, el * 0.8), [rh * 0.22, rh * 0.12, el], forward=ed, normal=[0, 0, 1])
    else:
        eb = _on_ellipsoid(head_c, head_r, [0.55, 0.8, -0.05], inset=0.25 * rh)
        ear = _cone(eb, _add(eb, _unit([0.4, 1.0, 0.0]), rh * 0.55), rh * 0.28, 0.04)
    parts.append((ear.mirror_x(), P.c(1) if P.p(0.5) else P.c(0)))
    snout_c = _on_ellipsoid(head_c, head_r, [0.0, -0.35, 1.0], inset=0.3 * rh)
    parts.append((_ell(snout_c, [rh * 0.4, rh * 0.3, rh * 0.3]), P.c(1)))
    nose = _ball(_on_ellipsoid(snout_c, [rh * 0.4, rh * 0.3, rh * 0.3], [0.0, 0.4, 1.0], inset=0.02), rh * 0.11)
    parts.append((S.union(nose, _eyes(head_c, head_r, [0.38, 0.25, 0.9], rh * P.u(0.08, 0.13))), DARK))
    if P.p(0.5):
        parts.append((_ell(_on_ellipsoid([0, by, 0], [rb, rb * 1.2, rb * 0.9], [0, -0.1, 1.0], inset=0.07),
                           [rb * 0.6, rb * 0.75, 0.1]), P.c(2)))
    if P.p(0.5):
        parts.append((_join(feet), P.c(2)))
    if P.p(0.3):  # bow tie under the head
        c = [0.0, by + 1.2 * rb, 0.65 * rb]
        parts.append((S.union(_ell(c, [0.06, 0.06, 0.05]), _cone(c, _add(c, [0.18, 0.05, 0]), 0.05, 0.08),
                              _cone(c, _add(c, [-0.18, 0.05, 0]), 0.05, 0.08)), P.c(3)))
    return parts


# --- plants and fruit -----------------------------------------------------------------------------
def _pot(P: _P, parts: list[Part]) -> float:
    """A flower pot with soil (two parts appended); returns the height of the soil surface."""
    h = P.u(0.35, 0.6)
    rt = P.u(0.25, 0.42)
    rbot = rt * P.u(0.6, 0.95)
    square = P.p(0.25)
    if square:
        outer = S.rounded_box([rt, h / 2, rt], 0.04).translate([0, h / 2, 0])
        hole = S.box([rt - 0.05, h / 2, rt - 0.05]).translate([0, h - 0.07 + h / 2, 0])
    else:
        outer = S.cone(rbot, rt, h / 2).translate([0, h / 2, 0])
        hole = S.cylinder(rt - 0.06, h / 2).translate([0, h - 0.07 + h / 2, 0])
    pot = S.subtract(outer, hole)
    if P.p(0.5) and not square:
        pot = S.union(pot, S.torus(rt, 0.035).translate([0, h - 0.03, 0]))
    parts.append((pot, P.c(0)))
    soil = (S.box([rt - 0.05, 0.05, rt - 0.05]) if square else S.cylinder(rt - 0.06, 0.05)).translate([0, h - 0.1, 0])
    parts.append((soil, (0.3, 0.2, 0.12)))
    return h - 0.06


def plant(P: _P) -> list[Part]:
    """Potted plants: leafy stems (curved chains with lens leaves), a rosette, a cactus or flowers."""
    parts: list[Part] = []
    y0 = _pot(P, parts)
    kind = P.i(0, 3)  # 0 leafy stems, 1 rosette, 2 cactus, 3 flowers
    if kind == 2:
        hc = P.u(0.6, 1.1)
        rc = P.u(0.1, 0.17)
        items = [_cone([0, y0 - 0.05, 0], [0, y0 + hc, 0], rc, rc * 0.85)]
        for k in range(P.i(0, 3)):
            yaw = P.u(0, 2 * math.pi)
            b = [0, y0 + hc * P.u(0.3, 0.6), 0]
            e = _add(b, _dir(yaw, 0.15), P.u(0.2, 0.3))
            t = _add(e, [0, 1, 0], P.u(0.15, 0.4))
            items += _chain([b, e, t], [rc * 0.7, rc * 0.65, rc * 0.55])
        parts.append((_blend(items, 0.06), P.c(2)))
        if P.p(0.5):
            parts.append((_ball([0, y0 + hc + 0.02, 0], rc * 0.7), P.c(3)))
        return parts
    leaves, stems, flowers = [], [], []
    if kind == 1:  # rosette of long leaves from the soil
        n = P.i(5, 12)
        for k in range(n):
            yaw = 2 * math.pi * k / n + P.u(-0.2, 0.2)
            pitch = P.u(0.3, 1.2)
            d = _dir(yaw, pitch)
            leaves.append(_leaf([0, y0, 0], d, [-d[0] * d[1], 1 - d[1] * d[1], -d[2] * d[1]], P.u(0.3, 0.5), P.u(0.05, 0.1)))
    else:
        n = P.i(1, 6)
        for k in range(n):
            yaw = 2 * math.pi * k / n + P.u(-0.4, 0.4)
            lean = P.u(0.0, 0.5) if n > 1 else P.u(0.0, 0.15)
            length = P.u(0.5, 1.1)
            pts = [[0.0, y0 - 0.05, 0.0]]
            for i in range(3):
                pitch = math.pi / 2 - lean * (i + 1) * 0.6
                pts.append(_add(pts[-1], _dir(yaw, pitch), length / 3))
            stems += _chain(pts, [THIN * 1.5, THIN * 1.3, THIN * 1.1, THIN])
            if kind == 3:  # flower head: disc of petals round a centre
                tip = pts[-1]
                d = _unit([pts[-1][i] - pts[-2][i] for i in range(3)])
                flowers.append(_ball(tip, P.u(0.05, 0.08)))
                np_ = P.i(5, 9)
                R = _frame(d, [0, 0, 1])
                pl = P.u(0.08, 0.14)
                for j in range(np_):
                    a = 2 * math.pi * j / np_
                    out = (R @ torch.tensor([math.cos(a), math.sin(a), 0.15])).tolist()
                    flowers.append(_leaf(tip, out, d, pl, pl * 0.45, sink=0.15))
                nl = P.i(0, 2)
            else:
                nl = P.i(2, 4)
            for i in range(nl):  # leaves along the stem, alternating sides
                j = 1 + i % 2 + (1 if i >= 2 else 0)
                at = pts[min(j, 3)]
                yl = yaw + (math.pi / 2 if i % 2 else -math.pi / 2) + P.u(-0.3, 0.3)
                d = _dir(yl, P.u(-0.1, 0.6))
                leaves.append(_leaf(at, d, [0, 1, 0], P.u(0.12, 0.26), P.u(0.05, 0.1)))
            if kind == 0:  # a leaf at the tip
                d = _unit([pts[-1][i] - pts[-2][i] for i in range(3)])
                leaves.append(_leaf(pts[-1], d, [1, 0, 0], P.u(0.1, 0.2), P.u(0.04, 0.08)))
    if stems:
        parts.append((_join(stems), P.c(2) if kind == 3 else (0.35, 0.55, 0.25)))
    if leaves:  # flowers may come without leaves
        parts.append((_join(leaves), P.c(2)))
    if flowers:
        parts.append((_join(flowers), P.c(3)))
    return parts


def tree(P: _P) -> list[Part]:
    """Trees: a curved trunk with branches, and a blob canopy, conifer tiers, palm fronds or bare."""
    kind = P.i(0, 3)  # 0 blob canopy, 1 conifer, 2 palm, 3 bare
    H = P.u(0.9, 1.3) if kind != 1 else P.u(0.4, 0.7)
    rt = P.u(0.06, 0.12)
    lean = P.u(-0.25, 0.25) if kind != 1 else 0.0
    pts = [[0.0, 0.0, 0.0]]
    for i in range(3):
        pts.append(_add(pts[-1], [math.sin(lean * (i + 1) / 3), math.cos(lean * (i + 1) / 3), 0.0], H / 3))
    rs = [rt * 1.3, rt, rt * 0.85, rt * 0.7]
    trunk = _chain(pts, rs)
    if P.p(0.4):  # root flare
        for k in range(P.i(3, 5)):
            trunk.append(_cone([0, 0.15, 0], _add([0, 0.0, 0], _dir(2 * math.pi * k / 4 + 0.3, 0.0), rt * 2.5), rt * 0.6, THIN))
    parts: list[Part] = []
    top = pts[-1]
    tips: list[list[float]] = []
    branches = []
    if kind in (0, 3):
        nb = P.i(2, 5)
        for k in range(nb):
            at = pts[P.i(2, 3)] if k else top
            yaw = 2 * math.pi * k / nb + P.u(-0.4, 0.4)
            b1 = _add(at, _dir(yaw, P.u(0.4, 1.0)), P.u(0.25, 0.45))
            branches += [_cone(at, b1, rs[2] * 0.6, max(THIN, rt * 0.4))]
            tips.append(b1)
            if kind == 3 or P.p(0.5):  # sub-branches
                for s in (-0.6, 0.6):
                    b2 = _add(b1, _dir(yaw + s, P.u(0.5, 1.2)), P.u(0.15, 0.3))
                    branches.append(_cone(b1, b2, max(THIN, rt * 0.4), THIN))
                    tips.append(b2)
    parts.append((_join(trunk + branches) if kind != 0 else _blend(trunk + branches, 0.03), P.c(0) if P.p(0.3) else (0.45, 0.3, 0.18)))
    if kind == 0:
        blobs = [_ball(t, P.u(0.22, 0.38)) for t in tips]
        blobs.append(_ell(_add(top, [0, 0.15, 0]), [P.u(0.3, 0.5), P.u(0.25, 0.4), P.u(0.3, 0.5)]))
        parts.append((_blend(blobs, 0.15), P.c(2)))
        if P.p(0.3):  # fruit on the canopy
            fr = [_ball(_add(t, _dir(P.u(0, 6.3), P.u(-0.5, 0.5)), 0.25), 0.05) for t in tips[:4]]
            parts.append((_join(fr), P.c(3)))
    elif kind == 1:
        nt = P.i(2, 5)
        base_r = P.u(0.45, 0.7)
        tier_h = P.u(1.2, 1.5) / nt
        y = H * 0.6
        tiers = []
        for i in range(nt):
            r = base_r * (1 - 0.6 * i / nt)
            tiers.append(S.cone(r, max(0.04, r * 0.15), tier_h * 0.7).translate([0, y + tier_h * 0.7, 0]))
            tiers.append(S.cylinder(r, 0.03).translate([0, y + 0.03, 0]))  # a rim band, not a knife edge
            y += tier_h * 0.65
        parts.append((_join(tiers), P.c(2)))
    elif kind == 2:
        nf = P.i(5, 9)
        fr = []
        for k in range(nf):
            yaw = 2 * math.pi * k / nf + P.u(-0.2, 0.2)
            d = _dir(yaw, P.u(-0.4, 0.5))
            fr.append(_leaf(top, d, [0, 1, 0], P.u(0.35, 0.55), P.u(0.06, 0.12), sink=0.02))
        parts.append((_join(fr), P.c(2)))
        if P.p(0.6):
            parts.append((_join([_ball(_add(top, _dir(2.1 * k, -0.6), 0.08), 0.06) for k in range(3)]), (0.45, 0.3, 0.18)))
    if P.p(0.3):  # ground disc
        parts.append((S.cylinder(P.u(0.4, 0.7), 0.03).translate([0, 0.0, 0]), (0.35, 0.5, 0.25)))
    return parts


def fruit(P: _P) -> list[Part]:
    """Fruit: apple, pear, lemon, banana bunch, grape cluster or cherry pair, with stems and leaves."""
    kind = P.i(0, 5)
    parts: list[Part] = []
    stem_top = None
    if kind == 0:  # apple: two blended balls, dimple on top
        r = P.u(0.55, 0.7)
        body = _blend([_ball([0, 0, 0], r), _ball([P.u(-0.05, 0.05), 0.12 * r, 0], r * 0.95)], 0.2)
        body = S.subtract(body, _ball([0, r * 1.17, 0], r * 0.3))
        parts.append((body, P.c(0)))
        base = [0, r * 0.8, 0]
        stem_top = _add(base, _unit([P.u(-0.3, 0.3), 1, P.u(-0.3, 0.3)]), P.u(0.2, 0.35))
        parts.append((_cone(base, stem_top, THIN * 1.4, THIN * 1.2), (0.4, 0.28, 0.15)))
    elif kind == 1:  # pear
        r = P.u(0.45, 0.6)
        body = _blend([_ball([0, 0, 0], r), _ball([0, r * 1.1, 0], r * P.u(0.45, 0.6)),
                       _ball([0, r * 1.7, 0], r * 0.3)], 0.35)
        parts.append((body, P.c(0)))
        base = [0, r * 1.9, 0]
        stem_top = _add(base, _unit([P.u(-0.4, 0.4), 1, 0]), P.u(0.15, 0.3))
        parts.append((_cone(base, stem_top, THIN * 1.4, THIN * 1.1), (0.4, 0.28, 0.15)))
    elif kind == 2:  # lemon / orange: ellipsoid with pointed poles
        r = P.u(0.5, 0.7)
        e = P.u(1.0, 1.35)
        items = [_ell([0, 0, 0], [r, r * e, r])]
        if e > 1.1:
            items += [_cone([0, 0.8 * r * e, 0], [0, 1.08 * r * e, 0], 0.25 * r, 0.1 * r),
                      _cone([0, -0.8 * r * e, 0], [0, -1.08 * r * e, 0], 0.25 * r, 0.1 * r)]
        parts.append((_blend(items, 0.1), P.c(0)))
        if P.p(0.5):
            stem_top = [0.0, r * e + 0.02, 0.0]
    elif kind == 3:  # banana bunch: curved tapered chains from one crown
        n = P.i(1, 5)
        crown = [0.0, 0.75, 0.0]
        arc = P.u(0.7, 1.2)
        R = P.u(0.8, 1.1)
        bananas = []
        for k in range(n):
            yaw = (k - (n - 1) / 2) * 0.45
            pts, rs = [], []
            m = 7
            for i in range(m + 1):
                t = i / m
                a = arc * t
                # an arc in the plane (yaw) that starts downwards and curls up and out
                u, v = R * math.sin(a), -R * (1 - math.cos(a))
                pts.append(_add(crown, [math.sin(yaw) * u, -0.15 * u + v * -1.0 - 0.9 * u, math.cos(yaw) * u]))
                rs.append(max(THIN * 1.3, 0.13 * math.sin(math.pi * min(max(t, 0.06), 0.94)) ** 0.6))
            bananas += _chain(pts, rs)
        parts.append((_join(bananas), P.c(0)))
        parts.append((_cone(crown, _add(crown, [0, 0.2, 0.05]), 0.06, 0.045), (0.4, 0.28, 0.15)))
    elif kind == 4:  # grape cluster: balls in a downward cone
        rg = P.u(0.1, 0.15)
        rows = P.i(3, 6)
        balls = []
        for i in range(rows):
            y = -i * rg * 1.55
            ring = max(0.0, (rows - i) * rg * 0.55)
            m = max(1, int(2 * math.pi * ring / (rg * 1.9)))
            for j in range(m):
                a = 2 * math.pi * j / m + i * 0.7
                balls.append(_ball([ring * math.cos(a) + P.u(-0.02, 0.02), y + P.u(-0.03, 0.03), ring * math.sin(a)], rg))
            if ring > rg * 1.2:
                balls.append(_ball([0, y, 0], rg))
        parts.append((_join(balls), P.c(0)))
        stem_top = [P.u(-0.1, 0.1), rg * 2.5, 0.0]
        parts.append((_cone([0, 0, 0], stem_top, THIN * 1.5, THIN * 1.2), (0.4, 0.28, 0.15)))
    else:  # cherry pair on joined stems
        r = P.u(0.25, 0.35)
        gap = P.u(0.25, 0.45)
        top = [0.0, P.u(0.7, 1.0), 0.0]
        cherries, stems = [], []
        for s in (-1, 1):
            c = [s * gap, 0.0, P.u(-0.1, 0.1)]
            cherries.append(_ball(c, r))
            mid = [s * gap * 0.6, top[1] * 0.55, c[2] * 0.5]
            stems += _chain([[c[0], c[1] + r * 0.8, c[2]], mid, top], [THIN * 1.3, THIN * 1.15, THIN * 1.1])
        parts.append((_join(cherries), P.c(0)))
        parts.append((_join(stems), (0.4, 0.3, 0.15)))
        stem_top = top
    if stem_top is not None and P.p(0.6):
        d = _unit([P.u(0.5, 1.0), P.u(-0.2, 0.4), P.u(-0.5, 0.5)])
        parts.append((_leaf(stem_top, d, [0, 1, 0], P.u(0.15, 0.3), P.u(0.06, 0.12)), P.c(2)))
    return parts


def mushroom(P: _P) -> list[Part]:
    """1–4 mushrooms: curved stems, dome, flat, bell or conical caps, optional ring, spots and ground."""
    n = P.i(1, 4) if P.p(0.5) else 1
    caps, stems, spots, rings = [], [], [], []
    for k in range(n):
        s = 1.0 if k == 0 else P.u(0.45, 0.8)
        base = [0.0, 0.0, 0.0] if k == 0 else _add([0, 0, 0], _dir(P.u(0, 2 * math.pi), 0.0), P.u(0.35, 0.6))
        h = P.u(0.6, 1.0) * s
        rs = P.u(0.08, 0.16) * s
        bend = P.u(-0.25, 0.25)
        mid = _add(base, [bend * 0.5 * h * 0.5, h * 0.5, 0.0])
        top = _add(base, [bend * h * 0.5, h, P.u(-0.05, 0.05)])
        stems += _chain([base, mid, top], [rs * 1.3, rs, rs * 0.9])
        R = P.u(0.3, 0.6) * s
        style = P.i(0, 3)  # 0 dome, 1 flat, 2 bell, 3 conical
        ch = R * (0.8, 0.35, 1.2, 1.0)[style]
        if style == 3:
            cap = S.cone(R, max(THIN * 2, 0.05 * s), ch / 2).translate([0, ch / 2, 0])
            cap = S.union(cap, S.cylinder(R, 0.025).translate([0, 0.025, 0]))
        else:
            cap = _above(_ellipsoid([R, ch, R]), -0.1 * ch if style != 1 else 0.0)
        cap = cap.translate(_add(top, [0, -0.05, 0]))
        caps.append(cap)
        if P.p(0.4) and h > 0.4:
            rings.append(S.torus(rs * 1.15, 0.03).translate(_add(base, [bend * 0.7 * h * 0.5, h * 0.7, 0])))
        if style != 3 and P.p(0.5):
            for j in range(P.i(4, 10)):
                d = _dir(P.u(0, 2 * math.pi), P.u(0.25, 1.2))
                p = _on_ellipsoid(_add(top, [0, -0.05, 0]), [R, ch, R], d, inset=0.01)
                spots.append(_ball(p, P.u(0.04, 0.07) * s))
    parts: list[Part] = [(_join(stems), P.c(1)), (_join(caps), P.c(0))]
    if spots:
        parts.append((_join(spots), P.c(2)))
    if rings:
        parts.append((_join(rings), P.c(1)))
    if n > 1 or P.p(0.3):  # ground
        parts.append((S.cylinder(P.u(0.5, 0.9), 0.04).translate([0, -0.0, 0]), P.c(3)))
    return parts


FAMILIES: dict[str, Callable[[_P], list[Part]]] = {
    "fish": fish, "whale": whale, "quadruped": quadruped, "bird": bird, "insect": insect, "snake": snake,
    "figure": figure, "plush": plush, "plant": plant, "tree": tree, "fruit": fruit, "mushroom": mushroom,
}
