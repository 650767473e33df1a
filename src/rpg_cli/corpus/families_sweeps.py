"""Shape families: sweeps (see `registry.py`). Each builder takes a `_P` and returns coloured parts.

Surfaces of revolution (a random profile lathed about Y, solid or hollow), tubes along curves (springs,
knots, pipes), and extruded outlines (stroke-font letters, gears, logos, random polygons), optionally
bevelled. Designs are laid out in units where the longest side is about 2, so every member stays
≥ 0.03 thick in the canonical cube.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from rpg_cli.corpus import sdf as S
from rpg_cli.corpus.families_solids import AXIS_ROTATIONS
from rpg_cli.corpus.sdf import SDF, SDF2
from rpg_cli.corpus.shapes import Part, _P

Tensor = torch.Tensor


def _aligned(P: _P, prob: float) -> Tensor:
    """Identity, or (probability `prob`) one of the 24 axis-aligned rotations."""
    return AXIS_ROTATIONS[P.i(0, len(AXIS_ROTATIONS) - 1)] if P.p(prob) else torch.eye(3)


def _posed(parts: list[Part], R: Tensor) -> list[Part]:
    if bool(torch.equal(R, torch.eye(3))):
        return parts
    return [(s.rotate_by(R), c) for s, c in parts]


# --- surfaces of revolution -------------------------------------------------------------------------
def _smooth_curve(ctrl: list[float], n: int) -> list[float]:
    """n samples of the Catmull-Rom spline through the values `ctrl` (evenly spaced, ends clamped)."""
    k = len(ctrl)
    out = []
    for i in range(n):
        x = i / (n - 1) * (k - 1)
        j = min(int(x), k - 2)
        t = x - j
        p0, p1, p2, p3 = ctrl[max(j - 1, 0)], ctrl[j], ctrl[j + 1], ctrl[min(j + 2, k - 1)]
        out.append(0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t * t + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    return out


def revolved(P: _P) -> list[Part]:
    """A random smooth profile lathed about Y: with steps and a lip, rounded or pointed ends, or hollow
    (a vessel with a wall and a floor); sometimes a lid with a knob, a finial or a base ring."""
    tall = P.p(0.5)
    H, Rm = (1.0, P.u(0.2, 1.0)) if tall else (P.u(0.15, 1.0), 1.0)
    hollow = P.p(0.4)
    if hollow and not tall:
        H = max(H, 0.3)
    n = 48
    ctrl = [P.u(0.25, 1.0) for _ in range(P.i(3, 4) if hollow else P.i(3, 7))]
    if hollow:  # gentle walls: the offset wall stays as thick as asked
        ctrl = [0.5 + 0.5 * c for c in ctrl]
    ys = [-H + 2 * H * i / (n - 1) for i in range(n)]
    rs = _smooth_curve(ctrl, n)
    rs = [Rm * r / max(rs) for r in rs]
    steep = max(abs(rs[i + 1] - rs[i]) for i in range(n - 1)) / (2 * H / (n - 1))
    if steep > 1.5:  # no lens-sharp rims: compress the variation towards the widest radius
        rs = [Rm - (Rm - r) * 1.5 / steep for r in rs]
    prof: list[tuple[float, float]] = list(zip(rs, ys))
    band = 0.045  # the least height of a step's face or of a lip
    if not hollow and P.p(0.4):  # steps: the radius jumps at one or two levels, ≥ 10 samples apart
        levels = [P.i(6, n - 7)]
        if P.p(0.5):
            other = P.i(6, n - 7)
            if abs(other - levels[0]) >= 10:
                levels.append(other)
        for i in sorted(levels, reverse=True):  # from the top: the lower levels keep their index
            f = P.u(0.6, 1.4)
            r_s, y_s = prof[i]
            below = [(max(r, r_s) if y >= y_s - band else r, y) for r, y in prof[:i + 1]]  # no thin wedge under it
            above = [(r * f, y) for r, y in prof[i + 1:] if y > y_s + band]
            prof = below + [(r_s * f, y_s), (r_s * f, y_s + band)] + above
        widest = max(r for r, _ in prof)
        prof = [(Rm * r / widest, y) for r, y in prof]
    prof = [(max(r, 0.04), y) for r, y in prof]
    wall = list(prof)  # the inner wall follows the profile before the lip
    if P.p(0.4):  # a lip: a flare over the top `band`
        w = P.u(0.03, 0.12) * Rm + 0.02
        y_top = prof[-1][1]
        prof = [(r + (w if y >= y_top - band else w / 2 if y >= y_top - 2 * band else 0.0), y) for r, y in prof]
    parts: list[Part] = []
    if hollow:
        t = P.u(0.05, 0.1)
        floor = P.u(0.06, 0.3)
        inner = []
        for i in range(n - 1, -1, -1):
            r, y = wall[i]
            if y < -H + floor:
                break
            j0, j1 = max(i - 1, 0), min(i + 1, n - 1)
            slope = (wall[j1][0] - wall[j0][0]) / (wall[j1][1] - wall[j0][1])
            ri = r - t * math.sqrt(1 + slope * slope)
            if ri < 0.04:  # the cavity ends above a narrow neck
                break
            inner.append((ri, y))
        if len(inner) >= 3:
            body = [(0.0, -H)] + prof + inner + [(0.0, inner[-1][1])]
        else:
            body = [(0.0, -H)] + prof + [(0.0, H)]
        parts.append((S.lathe(body), P.c(0)))
        if len(inner) >= 3 and P.p(0.35):  # a lid resting on the rim, with a knob
            rl, lt = prof[-1][0] + P.u(0.03, 0.06), P.u(0.04, 0.08)
            parts.append((S.lathe([(0.0, H), (rl, H), (rl, H + lt), (0.0, H + lt)]), P.c(1)))
            parts.append((S.sphere(P.u(0.04, 0.1) + 0.02).translate([0, H + lt + 0.03, 0]), P.c(2)))
    else:
        start = [(0.0, -H)]
        if P.p(0.3):  # a rounded bottom
            r0 = prof[0][0]
            start = [(0.0, -H - 0.3 * r0)] + [(r0 * math.sin(a), -H - 0.3 * r0 * math.cos(a)) for a in (0.5, 1.0, 1.3)]
        end = [(0.0, H)]
        kind = P.i(0, 2)
        if kind == 1:  # domed top
            r1 = prof[-1][0]
            end = [(r1 * math.cos(a), H + 0.4 * r1 * math.sin(a)) for a in (0.3, 0.7, 1.1)] + [(0.0, H + 0.4 * r1)]
        elif kind == 2:  # pointed top, no sharper than a right angle
            end = [(0.0, H + P.u(0.2, 1.0) * prof[-1][0])]
        parts.append((S.lathe(start + prof + end), P.c(0)))
        if P.p(0.25):  # a finial
            y_top = max(y for _, y in end)
            parts.append((S.sphere(P.u(0.04, 0.12)).translate([0, y_top + 0.02, 0]), P.c(1)))
    if P.p(0.25):  # a ring around the base
        parts.append((S.torus(prof[0][0], P.u(0.04, 0.06)).translate([0, -H + 0.03, 0]), P.c(3)))
    return parts


# --- tubes along curves --------------------------------------------------------------------------
def spring(P: _P) -> list[Part]:
    """A helical coil (cylindrical, conical or barrel), sometimes with straight leads, hooks or end
    plates; the wire radius may taper. The whole within ±1, coils at least 0.04 apart."""
    end = P.i(0, 2) if P.p(0.6) else -1
    Rc = P.u(0.25, 0.9) if end != 1 else P.u(0.25, 0.55)
    r = P.u(0.04, 0.1)
    lead = P.u(0.1, 0.3)
    plate_t = P.u(0.02, 0.05)
    room = 1.0 - r - (lead if end == 0 else 0.8 * Rc if end == 1 else 2 * plate_t if end == 2 else 0.0)
    Hh = min(P.u(0.2, 1.0), room)
    turns = min(P.u(1.5, 8.0), 2 * Hh / (2 * r + 0.04))
    shape = P.i(0, 2)
    taper = P.u(0.3, 0.8)
    m = max(int(turns * 12), 18)  # 30° per segment: the polyline stays within 0.035 Rc of the helix
    pts = []
    for i in range(m + 1):
        s_ = i / m
        a = 2 * math.pi * turns * s_
        R = Rc if shape == 0 else Rc * (1 - (1 - taper) * s_) if shape == 1 else Rc * (taper + (1 - taper) * math.sin(math.pi * s_))
        pts.append([R * math.cos(a), -Hh + 2 * Hh * s_, R * math.sin(a)])
    rad = [r] * (m + 1)
    if P.p(0.2):  # tapered wire
        rad = [max(r * (1 - 0.3 * i / m), 0.04) for i in range(m + 1)]
    parts: list[Part] = []
    if end == 0:  # straight leads along the axis direction
        pts = [[pts[0][0], pts[0][1] - lead, pts[0][2]]] + pts + [[pts[-1][0], pts[-1][1] + lead, pts[-1][2]]]
        rad = [rad[0]] + rad + [rad[-1]]
    elif end == 1:  # hooks: half loops over the axis at both ends
        for top in (False, True):
            x0, y0, z0 = pts[-1] if top else pts[0]
            sgn = 1.0 if top else -1.0
            hook = [[x0 * math.cos(a), y0 + sgn * 0.8 * Rc * math.sin(a), z0 * math.cos(a)]
                    for a in torch.linspace(math.pi / 10, math.pi, 10).tolist()]
            if top:
                pts, rad = pts + hook, rad + [rad[-1]] * len(hook)
            else:
                pts, rad = hook[::-1] + pts, [rad[0]] * len(hook) + rad
    elif end == 2:  # end plates overlapping the last half turn
        for sgn in (-1.0, 1.0):
            R_end = pts[-1 if sgn > 0 else 0]
            rr = math.hypot(R_end[0], R_end[2]) + rad[-1 if sgn > 0 else 0]
            parts.append((S.cylinder(rr, plate_t).translate([0, sgn * (Hh - 0.5 * r + plate_t), 0]), P.c(1)))
    parts.insert(0, (S.tube(pts, rad), P.c(0)))
    return _posed(parts, _aligned(P, 0.35))


def _coprime_pair(P: _P) -> tuple[int, int]:
    while True:
        p, q = P.i(2, 5), P.i(3, 7)
        if math.gcd(p, q) == 1 and p != q:
            return p, q


def knot(P: _P) -> list[Part]:
    """A closed tube along a torus knot, a Lissajous curve or a random Fourier loop, radius constant or
    pulsing; sometimes with beads on it and a stand beneath."""
    kind = P.i(0, 2)
    m = 400  # resampled below by length
    ts = [2 * math.pi * i / m for i in range(m)]
    if kind == 0:
        p, q = _coprime_pair(P)
        a = P.u(0.25, 0.45)
        curve = [[(1 + a * math.cos(q * t)) * math.cos(p * t), a * math.sin(q * t),
                  (1 + a * math.cos(q * t)) * math.sin(p * t)] for t in ts]
    elif kind == 1:
        fx, fy, fz = P.rng.sample(range(1, 6), 3)  # distinct frequencies: a space curve, not a flat loop
        ph = [P.u(0, 2 * math.pi) for _ in range(3)]
        curve = [[math.sin(fx * t + ph[0]), math.sin(fy * t + ph[1]), math.sin(fz * t + ph[2])] for t in ts]
    else:
        coef = [[P.u(-1, 1) / (h + 1) for _ in range(6)] for h in range(3)]  # harmonic h, (cos, sin) per axis

        def fourier(t: float, d: int) -> float:
            return sum(c[2 * d] * math.cos((h + 1) * t) + c[2 * d + 1] * math.sin((h + 1) * t) for h, c in enumerate(coef))

        curve = [[fourier(t, d) for d in range(3)] for t in ts]
    v = torch.tensor(curve)
    v = v - (v.max(0).values + v.min(0).values) / 2
    stand = P.p(0.25)
    fit = 0.75 if stand else 1.0
    r = P.u(0.04, 0.09)
    v = v * ((fit - r * 1.5) / float(v.norm(dim=-1).max()))
    # resample to segments of about 0.12 (chord error ≤ ~0.007 where the curve bends with radius 0.25)
    seg = (torch.roll(v, -1, 0) - v).norm(dim=-1)
    arc = torch.cat([torch.zeros(1), torch.cumsum(seg, 0)])
    m = int(min(max(float(arc[-1]) / 0.12, 40), 120))
    want = torch.arange(m) * (float(arc[-1]) / m)
    j = torch.searchsorted(arc, want, right=True).clamp(1, arc.shape[0] - 1) - 1
    frac = ((want - arc[j]) / seg[j.clamp(max=seg.shape[0] - 1)].clamp(min=1e-9))[:, None]
    v = v[j] + frac * (torch.roll(v, -1, 0)[j] - v[j])
    ts = [2 * math.pi * i / m for i in range(m)]
    rad = torch.full((m,), r)
    if P.p(0.3):  # pulsing radius
        k = P.i(2, 8)
        rad = torch.tensor([max(r * (1 + 0.4 * math.sin(k * t)), 0.04) for t in ts])
    parts: list[Part] = [(S.tube(v, rad, closed=True), P.c(0))]
    if P.p(0.35):  # beads strung on the curve
        idx = [P.i(0, m - 1) for _ in range(P.i(1, 5))]
        br = r * P.u(1.5, 2.2)
        parts.append((S.rods(v[idx], v[idx], br), P.c(1)))
    if stand:
        low = int(v[:, 1].argmin())
        foot = v[low].tolist()
        parts.append((S.capsule(foot, [foot[0], -0.95, foot[2]], 0.04), P.c(2)))
        parts.append((S.cylinder(P.u(0.2, 0.5), P.u(0.02, 0.06)).translate([foot[0], -0.97, foot[2]]), P.c(2)))
    return _posed(parts, _aligned(P, 0.3) if not stand else torch.eye(3))


def _bezier(ctrl: Tensor, n: int) -> Tensor:
    """n points on the Bézier curve of control points ctrl [K, 3] (de Casteljau)."""
    t = torch.linspace(0, 1, n)[:, None, None]
    pts = ctrl[None].expand(n, -1, -1)
    while pts.shape[1] > 1:
        pts = pts[:, :-1] * (1 - t) + pts[:, 1:] * t
    return pts[:, 0]


def _radius_profile(P: _P, r0: float, n: int) -> list[float]:
    kind = P.i(0, 3)
    s = [i / (n - 1) for i in range(n)]
    if kind == 0:
        return [r0] * n
    if kind == 1:
        r1 = r0 * P.u(0.4, 1.0)
        return [r0 + (r1 - r0) * x for x in s]
    if kind == 2:
        return [r0 * (0.7 + 0.6 * math.sin(math.pi * x)) for x in s]
    k = P.i(2, 6)
    return [r0 * (1 + 0.25 * math.sin(2 * math.pi * k * x)) for x in s]


def pipe(P: _P) -> list[Part]:
    """Tubes along random Bézier curves (a main one and up to two branches from it, one solid), the
    radius constant, tapering, bulging or ribbed; ends plain, flanged or bulbous."""
    n = 40
    main = _bezier(torch.tensor([[P.u(-1, 1), P.u(-1, 1), P.u(-1, 1)] for _ in range(P.i(3, 5))]), n)
    curves = [main]
    for _ in range(P.i(0, 2) if P.p(0.4) else 0):
        start = main[P.i(5, n - 6)]
        ctrl = torch.cat([start[None], torch.tensor([[P.u(-1, 1), P.u(-1, 1), P.u(-1, 1)] for _ in range(P.i(1, 3))])])
        curves.append(_bezier(ctrl, 24))
    allpts = torch.cat(curves)
    lo, hi = allpts.min(0).values, allpts.max(0).values
    r0 = P.u(0.04, 0.14)
    scale = (2.0 - 5 * r0) / float((hi - lo).max().clamp(min=1e-6))
    curves = [(c - (lo + hi) / 2) * scale for c in curves]
    ends: list[tuple[Tensor, Tensor, float]] = []
    a, b, ra, rb = [], [], [], []
    for k, c in enumerate(curves):  # one solid for all the tubes: one set of cell lists, no far points
        rad = torch.tensor([max(x, 0.04) for x in _radius_profile(P, r0 if k == 0 else r0 * P.u(0.5, 1.0), c.shape[0])])
        a, b, ra, rb = a + [c[:-1]], b + [c[1:]], ra + [rad[:-1]], rb + [rad[1:]]
        ends.append((c[-1], c[-1] - c[-2], float(rad[-1])))
        if k == 0:
            ends.append((c[0], c[0] - c[1], float(rad[0])))
    parts: list[Part] = [(S.round_cones(torch.cat(a), torch.cat(b), torch.cat(ra), torch.cat(rb)), P.c(0))]
    cap = P.i(0, 2) if P.p(0.5) else 0
    for pos, tangent, r in ends:
        if float(tangent.norm()) < 1e-6:
            continue
        if cap == 1:  # flange: a disc across the end
            disc = S.cylinder(r * P.u(1.5, 2.0) + 0.02, P.u(0.025, 0.045)).rotate_by(S.rotation_y_to(tangent.tolist()))
            parts.append((disc.translate(pos.tolist()), P.c(2)))
        elif cap == 2:
            parts.append((S.sphere(r * P.u(1.3, 1.8)).translate(pos.tolist()), P.c(2)))
    return parts


# --- extruded outlines ---------------------------------------------------------------------------
_FONT: dict[str, str] = {
    # strokes on a 4 × 6 grid: polylines "x,y x,y ..." separated by "|"
    "A": "0,0 2,6 4,0|1,3 3,3", "B": "0,0 0,6 3,6 4,5 4,4 3,3 0,3|3,3 4,2 4,1 3,0 0,0",
    "C": "4,1 3,0 1,0 0,1 0,5 1,6 3,6 4,5", "D": "0,0 0,6 3,6 4,5 4,1 3,0 0,0", "E": "4,0 0,0 0,6 4,6|0,3 3,3",
    "F": "0,0 0,6 4,6|0,3 3,3", "G": "4,5 3,6 1,6 0,5 0,1 1,0 3,0 4,1 4,3 2,3", "H": "0,0 0,6|4,0 4,6|0,3 4,3",
    "I": "2,0 2,6|1,0 3,0|1,6 3,6", "J": "0,1 1,0 3,0 4,1 4,6", "K": "0,0 0,6|4,6 0,3 4,0", "L": "0,6 0,0 4,0",
    "M": "0,0 0,6 2,3 4,6 4,0", "N": "0,0 0,6 4,0 4,6", "O": "1,0 3,0 4,1 4,5 3,6 1,6 0,5 0,1 1,0",
    "P": "0,0 0,6 3,6 4,5 4,4 3,3 0,3", "Q": "1,0 3,0 4,1 4,5 3,6 1,6 0,5 0,1 1,0|2.5,1.5 4,0",
    "R": "0,0 0,6 3,6 4,5 4,4 3,3 0,3|2,3 4,0", "S": "4,5 3,6 1,6 0,5 0,4 1,3 3,3 4,2 4,1 3,0 1,0 0,1",
    "T": "0,6 4,6|2,6 2,0", "U": "0,6 0,1 1,0 3,0 4,1 4,6", "V": "0,6 2,0 4,6", "W": "0,6 1,0 2,4 3,0 4,6",
    "X": "0,0 4,6|0,6 4,0", "Y": "0,6 2,3 4,6|2,3 2,0", "Z": "0,6 4,6 0,0 4,0",
    "1": "1,5 2,6 2,0|1,0 3,0", "2": "0,5 1,6 3,6 4,5 4,4 0,0 4,0",
    "3": "0,5 1,6 3,6 4,5 4,4 3,3 4,2 4,1 3,0 1,0 0,1|1.5,3 3,3", "4": "3,0 3,6 0,2 4,2",
    "5": "4,6 0,6 0,3 3,3 4,2 4,1 3,0 0,0", "6": "4,5 3,6 1,6 0,5 0,1 1,0 3,0 4,1 4,2 3,3 0,3", "7": "0,6 4,6 1,0",
    "8": "1,3 0,4 0,5 1,6 3,6 4,5 4,4 3,3 1,3 0,2 0,1 1,0 3,0 4,1 4,2 3,3",
    "9": "0,1 1,0 3,0 4,1 4,5 3,6 1,6 0,5 0,4 1,3 4,3",
}


def glyph_segments(ch: str) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """The stroke segments (starts, ends) of a character of the 4 × 6 stroke font."""
    a, b = [], []
    for stroke in _FONT[ch].split("|"):
        pts = [tuple(float(v) for v in xy.split(",")) for xy in stroke.split()]
        a += pts[:-1]
        b += pts[1:]
    return a, b


def letters(P: _P) -> list[Part]:
    """1–4 characters of a stroke font (round or square caps), extruded and optionally bevelled, in a
    row; sometimes standing on a plinth."""
    text = [P.rng.choice(sorted(_FONT)) for _ in range(P.i(1, 4))]
    hw = P.u(0.3, 0.6)  # stroke half-width in font units
    gap = P.u(0.6, 1.5)
    width = (4 + 2 * hw + gap) * (len(text) - 1) + 4 + 2 * hw
    unit = min(2.0 / width, 2.0 / (6 + 2 * hw))
    if hw * unit < 0.04:  # strokes at least 0.08 wide: with their depth they are bars, not sheets
        hw = min(0.04 / unit, 0.6)
        width = (4 + 2 * hw + gap) * (len(text) - 1) + 4 + 2 * hw
        unit = min(2.0 / width, 2.0 / (6 + 2 * hw))
    adv = 4 + 2 * hw + gap
    depth = P.u(0.03, 0.3) * 6 * unit + 0.04
    square = P.p(0.4)
    bevel = P.u(0.2, 0.5) * min(hw * unit, depth) if P.p(0.3) else 0.0
    x0 = -width * unit / 2 + hw * unit
    parts: list[Part] = []
    for k, ch in enumerate(text):
        a, b = glyph_segments(ch)
        off = (x0 + k * adv * unit, -3 * unit)
        a = [(off[0] + x * unit, off[1] + y * unit) for x, y in a]
        b = [(off[0] + x * unit, off[1] + y * unit) for x, y in b]
        parts.append((S.extrude(S.segments2(a, b, hw * unit, square=square), depth, axis="z", radius=bevel), P.c(k)))
    if P.p(0.3):  # a plinth under the row
        ph = P.u(0.04, 0.15)
        plinth = S.box([width * unit / 2 + 0.03, ph / 2, depth + P.u(0.03, 0.15)])
        parts.append((plinth.translate([0, -3 * unit - hw * unit - ph / 2 + 0.01, 0]), P.c(3)))
    return _posed(parts, _aligned(P, 0.35))


def _gear_loop(n: int, r_root: float, r_tip: float, root_frac: float, tip_frac: float, phase: float = 0.0) -> list[tuple[float, float]]:
    """Outline of n trapezoidal teeth between the root and tip radii (fractions of the tooth pitch)."""
    pitch = 2 * math.pi / n
    pts = []
    for k in range(n):
        c = phase + k * pitch
        for r, a in ((r_root, c - root_frac * pitch), (r_tip, c - tip_frac * pitch),
                     (r_tip, c + tip_frac * pitch), (r_root, c + root_frac * pitch)):
            pts.append((r * math.cos(a), r * math.sin(a)))
    return pts


def _circle_loop(r: float, n: int = 64) -> list[tuple[float, float]]:
    return [(r * math.cos(2 * math.pi * k / n), r * math.sin(2 * math.pi * k / n)) for k in range(n)]


def _gear_region(P: _P, n: int, m: float) -> tuple[S.SDF2, float, float]:
    """A spur gear of n teeth and module m in the plane: its region, root radius and bore radius."""
    r_tip, r_root = m * (n / 2 + 1), m * (n / 2 - 1.25)
    teeth = _gear_loop(n, r_root, r_tip, P.u(0.25, 0.32), P.u(0.12, 0.2))
    bore = P.u(0.1, 0.45) * r_root if P.p(0.8) else 0.0
    cut: list[S.SDF2] = []
    if bore > 0.0:
        cut.append(S.polygon2(S.regular_polygon(6, bore)) if P.p(0.2) else S.circle2(bore))
    r_in, r_out = max(bore, 0.0) + 0.08, r_root - 0.08
    if r_out - r_in > 0.2 and P.p(0.5):
        k = P.i(3, 6)
        if P.p(0.5):  # round lightening holes
            mid = (r_in + r_out) / 2
            rh = min((r_out - r_in) / 2, mid * math.sin(math.pi / k) - 0.04)
            if rh > 0.04:
                cut.append(S.circles2([(mid * math.cos(2 * math.pi * j / k), mid * math.sin(2 * math.pi * j / k)) for j in range(k)], rh))
        else:  # spokes: annular-sector windows between them
            spoke = P.u(0.06, 0.15)
            loops = []
            for j in range(k):
                a0 = 2 * math.pi * j / k + spoke / r_in
                a1 = 2 * math.pi * (j + 1) / k - spoke / r_in
                if a1 - a0 < 0.2:
                    continue
                arc = [a0 + (a1 - a0) * i / 8 for i in range(9)]
                loops.append([(r_out * math.cos(a), r_out * math.sin(a)) for a in arc] +
                             [(r_in * math.cos(a), r_in * math.sin(a)) for a in reversed(arc)])
            if loops:
                cut.append(S.polygon2(*loops))
    region = S.polygon2(teeth)
    return (S.subtract2(region, *cut) if cut else region), r_root, bore


def gear(P: _P) -> list[Part]:
    """Spur gears (n teeth, bore, lightening holes or spokes, hub, bevel), an internal ring gear, or two
    meshing gears; sometimes on an axle."""
    kind = P.rng.choice(["spur", "spur", "spur", "ring", "pair"])
    h = math.exp(P.u(math.log(0.04), math.log(0.5)))
    bevel = P.u(0.2, 0.5) * min(h, 0.03) if P.p(0.3) else 0.0
    parts: list[Part] = []
    if kind == "ring":
        n = P.i(16, 32)
        m = 2 / (n + 8)
        r_tip, r_root = m * (n / 2 - 1), m * (n / 2 + 1.25)  # teeth point inwards
        outer = m * (n / 2 + 4)
        loop = _gear_loop(n, r_root, r_tip, P.u(0.25, 0.32), P.u(0.12, 0.2))
        parts.append((S.extrude(S.polygon2(_circle_loop(outer / math.cos(math.pi / 64)), loop), h, axis="y", radius=bevel), P.c(0)))
        return _posed(parts, _aligned(P, 0.4))
    if kind == "pair":
        n1, n2 = P.i(6, 20), P.i(6, 20)
        m = 2 / (n1 + n2 + 2)
        # gear 1 has a tooth at angle 0, towards gear 2; gear 2 a gap at angle π, towards gear 1
        specs = [(n1, -m * n2 / 2, 0.0), (n2, m * n1 / 2, math.pi / n2 if n2 % 2 == 0 else 0.0)]
    else:
        n1 = P.i(6, 40)
        m = 2 / (n1 + 2)
        specs = [(n1, 0.0, 0.0)]
    axle = P.p(0.3)
    for k, (n, x, phase) in enumerate(specs):
        region, r_root, bore = _gear_region(P, n, m)
        g: SDF = S.extrude(region.rotate(phase) if phase else region, h, axis="y", radius=bevel)
        parts.append((g.translate([x, 0.0, 0.0]), P.c(k)))
        if P.p(0.35) and r_root - bore > 0.12:  # a hub boss around the bore
            hub_r = bore + P.u(0.06, min(0.3, r_root - bore - 0.04))
            hub = S.extrude(S.subtract2(S.circle2(hub_r), S.circle2(bore)) if bore > 0 else S.circle2(hub_r), h + P.u(0.03, 0.2), axis="y")
            parts.append((hub.translate([x, 0.0, 0.0]), P.c(2)))
        if axle and bore > 0.03:
            parts.append((S.cylinder(bore + 0.005, h + P.u(0.1, 0.5)).translate([x, 0.0, 0.0]), P.c(3)))
    return _posed(parts, _aligned(P, 0.4))


def _heart(n: int = 64) -> list[tuple[float, float]]:
    pts = []
    for k in range(n):
        t = 2 * math.pi * k / n
        pts.append((16 * math.sin(t) ** 3 / 17, (13 * math.cos(t) - 5 * math.cos(2 * t) - 2 * math.cos(3 * t) - math.cos(4 * t)) / 17))
    return pts


def _star(k: int, inner: float, phase: float = 0.0) -> list[tuple[float, float]]:
    pts = []
    for j in range(2 * k):
        r = 1.0 if j % 2 == 0 else inner
        a = math.pi / 2 + phase + math.pi * j / k
        pts.append((r * math.cos(a), r * math.sin(a)))
    return pts


def _crescent(span: float, width: float, tip: float, n: int = 24) -> S.SDF2:
    """A crescent: discs along the left half-arc of the circle of radius 1 − width/2, their radius
    swelling from `tip` at both horns to width/2 in the middle (a planar chain of round cones)."""
    R = 1.0 - width / 2
    ang = [math.pi - span + 2 * span * i / n for i in range(n + 1)]
    pts = [[R * math.cos(a), R * math.sin(a), 0.0] for a in ang]
    rad = [tip + (width / 2 - tip) * math.sin(math.pi * i / n) for i in range(n + 1)]
    chain = S.tube(pts, rad)

    def f(q: torch.Tensor) -> torch.Tensor:
        return chain(torch.cat([q, torch.zeros(q.shape[0], 1)], dim=1))

    return SDF2(f, chain.lo[:2], chain.hi[:2])


def _logo_region(P: _P) -> S.SDF2:
    """A logo outline within about the unit disc: star, cross, arrow, heart, crescent, chevron, bolt (their
    corners rounded so no tip is sharper than the grids that see it), or a ring with a star window."""
    kind = P.i(0, 7)
    if kind == 7:
        k = P.i(4, 8)
        return S.polygon2(_circle_loop(1.0), [(0.6 * x, 0.6 * y) for x, y in _star(k, P.u(0.3, 0.55))])
    if kind == 0:
        k = P.i(3, 12)
        loop = _star(k, P.u(min(0.3 + 0.035 * k, 0.7), 0.8))  # no needle-thin points
    elif kind == 1:
        a = P.u(0.15, 0.4)
        c = [(a, 1), (a, a), (1, a), (1, -a), (a, -a), (a, -1), (-a, -1), (-a, -a), (-1, -a), (-1, a), (-a, a), (-a, 1)]
        turn = math.pi / 4 if P.p(0.4) else 0.0
        k = 1 / math.sqrt(1 + a * a)
        loop = [(k * (x * math.cos(turn) - y * math.sin(turn)), k * (x * math.sin(turn) + y * math.cos(turn))) for x, y in c]
    elif kind == 2:
        sw, hw, hl = P.u(0.1, 0.3), P.u(0.4, 0.9), P.u(0.3, 0.8)
        loop = [(-1, -sw), (1 - hl, -sw), (1 - hl, -hw), (1, 0), (1 - hl, hw), (1 - hl, sw), (-1, sw)]
    elif kind == 3:
        loop = [(0.95 * x, 0.95 * y) for x, y in _heart()]
    elif kind == 4:
        return _crescent(P.u(0.4, 0.85) * math.pi, P.u(0.3, 0.7), P.u(0.03, 0.06))
    elif kind == 5:
        w, d = P.u(0.2, 0.45), P.u(0.3, 0.8)
        loop = [(-1, -d - 0.2), (0, 0.8 - d), (1, -d - 0.2), (1, -d - 0.2 + w * 1.4), (0, 0.8 - d + w * 1.4), (-1, -d - 0.2 + w * 1.4)]
    else:
        j = [P.u(-0.1, 0.1) for _ in range(6)]
        loop = [(0.3 + j[0], 1), (-0.5 + j[1], -0.05), (0.0 + j[2], -0.05), (-0.3 + j[3], -1), (0.55 + j[4], 0.15), (0.05 + j[5], 0.15)]
    return S.rounded_polygon2(loop, P.u(0.015, 0.04))


def logo(P: _P) -> list[Part]:
    """A logo outline extruded (optionally bevelled): sometimes with a raised inner layer, sometimes on a
    badge (a disc or rounded plate behind it)."""
    region = _logo_region(P)
    badge = P.p(0.3)
    s = 0.72 if badge else 1.0
    h = math.exp(P.u(math.log(0.04), math.log(0.45)))
    bevel = P.u(0.2, 0.5) * min(h, 0.04) if P.p(0.3) else 0.0
    parts: list[Part] = [(S.extrude(region.scale(s), h, axis="z", radius=bevel).translate([0, 0, h]), P.c(0))]
    if P.p(0.3):  # a raised inner layer: the same outline, inset
        k = P.u(0.55, 0.8)
        h2 = P.u(0.03, 0.15)
        parts.append((S.extrude(region.scale(s * k), h2, axis="z").translate([0, 0, 2 * h + h2 - 0.01]), P.c(1)))
    if badge:
        bt = P.u(0.03, 0.12)
        plate = S.circle2(1.0) if P.p(0.5) else S.rect2([1.0, P.u(0.8, 1.0)], P.u(0.05, 0.4))
        parts.append((S.extrude(plate, bt, axis="z").translate([0, 0, -bt + 0.01]), P.c(2)))
    return _posed(parts, _aligned(P, 0.4))


def _convex_hull(pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Counter-clockwise convex hull (monotone chain)."""
    pts = sorted(set(pts))

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def _random_outline(P: _P) -> S.SDF2:
    """A random planar outline within the unit disc: star-shaped with smooth radius noise, a union of
    rectangles, or the convex hull of random points."""
    kind = P.i(0, 2)
    if kind == 0:
        k = P.i(5, 28)
        harm = [(P.u(-0.3, 0.3), P.u(0, 2 * math.pi), P.i(1, 5)) for _ in range(3)]
        angles = sorted(2 * math.pi * (j + P.u(-0.3, 0.3)) / k for j in range(k))
        rad = [max(0.35, 0.8 + sum(a * math.cos(f * t + ph) for a, ph, f in harm) + P.u(-0.08, 0.08)) for t in angles]
        top = max(rad)
        return S.rounded_polygon2([(r / top * math.cos(t), r / top * math.sin(t)) for r, t in zip(rad, angles)], P.u(0.015, 0.04))
    if kind == 1:
        rects = [S.rect2([P.u(0.1, 0.6), P.u(0.1, 0.6)]).translate([P.u(-0.4, 0.4), P.u(-0.4, 0.4)]) for _ in range(P.i(2, 5))]
        rects[0] = S.rect2([0.35, 0.35])  # a core all others are near, so the union is usually connected
        return S.union2(*[r.scale(0.95) for r in rects])
    pts = [(math.cos(a) * r, math.sin(a) * r) for a, r in ((P.u(0, 2 * math.pi), P.u(0.3, 1.0)) for _ in range(P.i(4, 12)))]
    hull = _convex_hull(pts)
    if len(hull) < 3:
        hull = S.regular_polygon(5, 1.0)
    return S.rounded_polygon2(hull, P.u(0.015, 0.04))


def outline(P: _P) -> list[Part]:
    """A random polygon (star-shaped, rectilinear or convex) extruded to any depth, optionally bevelled
    and pierced by round holes; sometimes 2–3 shrinking tiers stacked."""
    region = _random_outline(P)
    holes = []
    for _ in range(P.i(1, 2) if P.p(0.35) else 0):
        c = (P.u(-0.5, 0.5), P.u(-0.5, 0.5))
        inside = float(region(torch.tensor([c]))[0])
        rh = min(P.u(0.05, 0.3), inside - 0.05)
        if rh >= 0.04 and all(math.hypot(c[0] - hx, c[1] - hy) > rh + hr + 0.05 for (hx, hy), hr in holes):
            holes.append((c, rh))
    if holes:
        region = S.subtract2(region, S.circles2([c for c, _ in holes], [r for _, r in holes]))
    h = math.exp(P.u(math.log(0.04), math.log(0.9)))
    bevel = P.u(0.2, 0.6) * min(h, 0.05) if P.p(0.3) else 0.0
    tiers = P.i(2, 3) if P.p(0.3) else 1
    th = max(h / tiers, 0.03)
    parts: list[Part] = []
    for k in range(tiers):
        layer = region if k == 0 else region.scale(1 - 0.25 * k)
        parts.append((S.extrude(layer, th, axis="y", radius=bevel).translate([0, -h + th + 2 * th * k - 0.005 * k, 0]), P.c(k)))
    return _posed(parts, _aligned(P, 0.5))


FAMILIES: dict[str, Callable[[_P], list[Part]]] = {
    "revolved": revolved, "spring": spring, "knot": knot, "pipe": pipe, "letters": letters,
    "gear": gear, "logo": logo, "outline": outline,
}
