"""Shape families: thin structures (see `registry.py`). Each builder takes a `_P` and returns coloured parts.

Plates (flat, folded, curved), shells, framed panels, perforated sheets, poles, wire frames, tripods and
lattices. Every sheet is at least `T_MIN` and every rod `R_MIN` (radius) thick in the canonical cube:
designs are laid out in units where the longest side is at most 2 (so normalisation only scales up); a
design turned by an arbitrary rotation either fits the unit ball or has its members made thicker by
the factor its bounding box can grow by (`_pick_pose`). Faces of touching parts are flush or at least
~0.03 apart: a smaller step is below what the canonical grids resolve and only blurs the surface.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from rpg_cli.corpus import sdf as S
from rpg_cli.corpus.families_solids import AXIS_ROTATIONS, ratio
from rpg_cli.corpus.sdf import SDF
from rpg_cli.corpus.shapes import Part, _P

T_MIN = 0.035
"""Smallest thickness of a sheet (thin in one direction) in design units (≥ 0.03 canonical)."""

R_MIN = 0.04
"""Smallest radius (half-width) of a rod (thin in two directions): at 64 cells a narrower rod's marching
cubes section is a coarse polygon well inside the true surface."""

EDGE = 0.025
"""Edge rounding of square bars: marching cubes chamfers a sharp edge by about a cell, which on a
bar a few cells wide is much of its surface; an edge rounded by about a cell is meshed closely."""


def _bar(half: list[float]) -> SDF:
    """A box whose edges are rounded by `EDGE` (or less, for a thinner box)."""
    return S.rounded_box(half, min(EDGE, 0.9 * min(half)))


def _t(P: _P, hi: float = 0.08) -> float:
    """A member thickness in [T_MIN, hi], skewed thin."""
    return T_MIN + (hi - T_MIN) * P.u(0.0, 1.0) ** 2


def _pick_pose(P: _P, upright: float, diameter: float | None) -> tuple[torch.Tensor, float]:
    """(R, grow): keep the design as built (probability `upright`), else an axis-aligned turn, or, for a
    design with bounding-sphere `diameter`, sometimes an arbitrary rotation. Its bounding box may then
    reach `diameter`, so thin members must be made `grow` = diameter / 2 times thicker."""
    if P.p(upright):
        return torch.eye(3), 1.0
    if diameter is not None and P.p(0.5):
        return S.random_rotation(P.u(0, 1), P.u(0, 1), P.u(0, 1)), max(1.0, 1.04 * diameter / 2)
    return AXIS_ROTATIONS[P.i(0, len(AXIS_ROTATIONS) - 1)], 1.0


def _posed(parts: list[Part], R: torch.Tensor) -> list[Part]:
    if bool(torch.equal(R, torch.eye(3))):
        return parts
    return [(s.rotate_by(R), c) for s, c in parts]


def _outline(P: _P, w: float, d: float) -> tuple[S.SDF2, float, float]:
    """A plate outline within the rectangle ±w × ±d (rectangle, rounded rectangle, ellipse or n-gon) and
    the half-extents of a rectangle inscribed in it."""
    kind = P.i(0, 3)
    if kind == 0:
        return S.rect2([w, d]), w, d
    if kind == 1:
        r = P.u(0.05, 1.0) * min(w, d)
        return S.rect2([w, d], r), w - 0.3 * r, d - 0.3 * r
    if kind == 2:
        n = 48
        ring = [(w * math.cos(2 * math.pi * k / n), d * math.sin(2 * math.pi * k / n)) for k in range(n)]
        return S.polygon2(ring), w * 0.7, d * 0.7
    n, rad = P.i(3, 8), min(w, d)
    inner = rad * math.cos(math.pi / n) * 0.7
    return S.polygon2(S.regular_polygon(n, 1.0)).scale(rad), inner, inner


def plate(P: _P) -> list[Part]:
    """A flat plate (rectangle, rounded, elliptic or polygonal outline), sometimes with ribs beneath."""
    w = 1.0
    d = w * ratio(P, 0.15, full=0.2)
    region, iw, idp = _outline(P, w, d)
    ribs = P.p(0.45)
    R, grow = _pick_pose(P, 0.5, 2.0 * math.sqrt(w * w + d * d + 0.04))
    t = _t(P) * grow
    parts: list[Part] = [(S.extrude(region, t / 2, axis="y"), P.c(0))]
    if ribs:  # stiffening ribs under the plate, inside the outline
        n = P.i(1, 4)
        rh, rw = P.u(0.08, 0.15), _t(P, 0.06) * grow
        for k in range(n):
            z = 0.0 if n == 1 else -idp * 0.8 + 1.6 * idp * k / (n - 1)
            rib = _bar([iw, rh / 2, rw / 2]).translate([0.0, -t / 2 - rh / 2 + 0.005, z])
            parts.append((rib, P.c(1)))
    return _posed(parts, R)


def _fold_polyline(P: _P, folds: int) -> list[tuple[float, float]]:
    """A 2-D polyline of folds + 1 straight faces, each turn 30–120° left or right."""
    pts = [(0.0, 0.0)]
    ang = 0.0
    for k in range(folds + 1):
        if k:
            turn = P.u(math.radians(30), math.radians(120))
            ang += turn if P.p(0.5) else -turn
        length = P.u(0.35, 1.0)
        x, y = pts[-1]
        pts.append((x + length * math.cos(ang), y + length * math.sin(ang)))
    return pts


def folded_plate(P: _P) -> list[Part]:
    """A plate with 1–4 folds (V, L, zig-zag, U, Z, hooks ...): each face a part, bends rounded by the stroke."""
    folds = P.i(1, 4)
    pts = torch.tensor(_fold_polyline(P, folds))
    lo, hi = pts.min(0).values, pts.max(0).values
    pts = (pts - (lo + hi) / 2) * (1.9 / float((hi - lo).max()))  # the profile's longest side 1.9
    depth = P.u(0.3, 1.0)
    ext = pts.max(0).values - pts.min(0).values
    R, grow = _pick_pose(P, 0.4, math.sqrt(float(ext[0]) ** 2 + float(ext[1]) ** 2 + (2 * depth) ** 2) + 0.1)
    t = _t(P) * grow
    two = P.p(0.3)
    parts: list[Part] = []
    for k in range(folds + 1):
        face = S.segments2([pts[k].tolist()], [pts[k + 1].tolist()], t / 2)
        parts.append((S.extrude(face, depth, axis="z"), P.c(k % 2 if two else 0)))
    return _posed(parts, R)


def curved_plate(P: _P) -> list[Part]:
    """A cylindrical section (or a corrugated sheet), sometimes with rolled beads or flanges on its edges."""
    t = _t(P)
    depth = P.u(0.3, 1.0)
    parts: list[Part] = []
    if P.p(0.25):  # corrugated: a sine wave stroke
        waves, amp = P.i(1, 5), P.u(0.06, 0.3)
        amp = min(amp, 1.0 / (waves * 2.2))  # crests no sharper than the sheet is thick
        xs = torch.linspace(-0.95, 0.95, 24 * waves + 1)
        ys = amp * torch.sin(xs * math.pi * waves / 0.95 + P.u(0, 2 * math.pi))
        pts = torch.stack([xs, ys], -1)
        parts.append((S.extrude(S.polyline2(pts.tolist(), t / 2), depth, axis="z"), P.c(0)))
        ends = [pts[0].tolist(), pts[-1].tolist()]
        tangents = [(-1.0, 0.0), (1.0, 0.0)]
    else:
        alpha = P.u(0.25, 0.9) * math.pi
        R = 0.95 / (math.sin(alpha) if alpha < math.pi / 2 else 1.0)
        parts.append((S.extrude(S.arc2(R, alpha, t / 2), depth, axis="z"), P.c(0)))
        ends = [(-R * math.sin(alpha), R * math.cos(alpha)), (R * math.sin(alpha), R * math.cos(alpha))]
        tangents = [(-math.cos(alpha), -math.sin(alpha)), (math.cos(alpha), -math.sin(alpha))]
    edge = P.i(0, 2) if P.p(0.6) else 0
    for (x, y), (tx, ty) in zip(ends, tangents):
        if edge == 1:  # rolled bead along the edge
            rb = max(t / 2 + P.u(0.02, 0.05), R_MIN)
            parts.append((S.capsule([x, y, -depth + rb], [x, y, depth - rb], rb), P.c(1)))
        elif edge == 2:  # flat flange continuing the edge
            fl = P.u(0.1, 0.3)
            flange = S.segments2([(x, y)], [(x + fl * tx, y + fl * ty)], t / 2)
            parts.append((S.extrude(flange, depth, axis="z"), P.c(1)))
    return _posed(parts, _pick_pose(P, 0.5, None)[0])


def dome(P: _P) -> list[Part]:
    """A spherical shell section (dome, bowl, dish), sometimes with a rim, a foot ring, a finial or an oculus."""
    alpha = P.u(0.2, 0.75) * math.pi
    R = 1.0 / math.sin(alpha) if alpha < math.pi / 2 else 1.0  # the widest extent is 2
    t = _t(P, 0.1)
    up = P.p(0.5)  # the opening faces up (a bowl) or down (a dome)
    region = S.arc2(R, alpha, t / 2)
    shell: SDF = S.revolve(region if not up else region.rotate(math.pi))
    sgn = -1.0 if up else 1.0
    rim_r, rim_y = R * math.sin(alpha), sgn * R * math.cos(alpha)
    if P.p(0.25):  # an oculus at the pole
        shell = S.subtract(shell, S.cylinder(P.u(0.1, 0.4) * rim_r, R + t))
    parts: list[Part] = [(shell, P.c(0))]
    if P.p(0.4):
        parts.append((S.torus(rim_r, max(t / 2 + P.u(0.02, 0.05), R_MIN)).translate([0, rim_y, 0]), P.c(1)))
    if up and P.p(0.4):  # foot ring under the bowl
        fr = P.u(0.2, 0.5) * R
        fh = P.u(0.04, 0.12)
        pole = -R
        ring = S.extrude(S.subtract2(S.circle2(fr), S.circle2(fr - _t(P, 0.06))), fh / 2, axis="y")
        y0 = pole + R - math.sqrt(max(R * R - fr * fr, 0.0))  # where the ring meets the shell
        parts.append((ring.translate([0, y0 - fh / 2 + 0.01, 0]), P.c(2)))
    elif not up and P.p(0.4):  # finial on the dome
        parts.append((S.sphere(P.u(0.05, 0.12)).translate([0, R + t / 2, 0]), P.c(2)))
    return _posed(parts, _pick_pose(P, 0.7, None)[0])


def framed_panel(P: _P) -> list[Part]:
    """A panel in a frame: screen on a stand, mirror, door with knob and hinges, picture frame."""
    kind = P.rng.choice(["screen", "mirror", "door", "picture"])
    if kind == "door":
        H = 1.0
        W = H * P.u(0.35, 0.6)
    else:
        W = 1.0 if kind == "screen" else P.u(0.5, 1.0)
        H = W * P.u(0.45, 0.8) if kind == "screen" else P.u(0.5, 1.0)
    fw = P.u(0.04, 0.15) if kind != "screen" else P.u(0.03, 0.06)
    pt = _t(P, 0.06)
    fd = pt / 2 + P.u(0.03, 0.1)  # frame half-depth: its faces ≥ 0.03 proud of a centred panel
    oval = kind == "mirror" and P.p(0.5)
    if oval:
        n = 64
        outer = [(W * math.cos(2 * math.pi * k / n), H * math.sin(2 * math.pi * k / n)) for k in range(n)]
        inner = [((W - fw) * math.cos(2 * math.pi * k / n), (H - fw) * math.sin(2 * math.pi * k / n)) for k in range(n)]
        frame = S.polygon2(outer, inner)
        panel_region = S.polygon2([(x * 1.01, y * 1.01) for x, y in inner])  # overlaps the frame
    else:
        frame = S.subtract2(S.rect2([W, H], P.u(0.0, 0.5) * fw), S.rect2([W - fw, H - fw]))
        panel_region = S.rect2([W - fw + 0.01, H - fw + 0.01])
    recess = P.rng.choice([0.0, fd - pt / 2, pt / 2 - fd])  # panel centred, or flush with the back or front
    parts: list[Part] = [
        (S.extrude(frame, fd, axis="z", radius=min(max(P.u(0.0, 0.5) * min(fw, fd), EDGE), 0.5 * min(fw, fd))), P.c(0)),
        (S.extrude(panel_region, pt / 2, axis="z").translate([0, 0, -recess]), P.c(1)),
    ]
    bottom = -H
    if kind == "screen" and P.p(0.8):  # neck and foot
        nh = P.u(0.15, 0.35)
        nw = P.u(0.04, 0.15)
        nt = min(_t(P, 0.06) / 2 + 0.01, fd)
        parts.append((_bar([nw, nh / 2 + 0.02, nt]).translate([0, bottom - nh / 2, -fd + nt]), P.c(2)))
        fwid = P.u(0.2, 0.6)
        foot = S.rounded_box([fwid, _t(P, 0.06) / 2 + 0.005, P.u(0.12, 0.35)], 0.02)
        parts.append((foot.translate([0, bottom - nh, -fd * 0.5]), P.c(2)))
    elif kind == "mirror" and P.p(0.5):  # an easel leg behind
        leg = S.capsule([0, H * 0.3, -fd], [0, bottom - 0.02, -fd - P.u(0.3, 0.6)], P.u(R_MIN, 0.05))
        parts.append((leg, P.c(2)))
    elif kind == "door":
        side = 1.0 if P.p(0.5) else -1.0
        if P.p(0.8):  # knob: stem and ball on the front face
            kx, ky = side * (W - fw - P.u(0.05, 0.15)), P.u(-0.15, 0.1)
            kr = P.u(0.03, 0.06)
            parts.append((S.capsule([kx, ky, fd - 0.01], [kx, ky, fd + 0.06], 0.025), P.c(3)))
            parts.append((S.sphere(kr).translate([kx, ky, fd + 0.06 + kr * 0.7]), P.c(3)))
        if P.p(0.6):  # hinges on the other side
            for hy in (-0.7 * H, 0.7 * H):
                parts.append((S.cylinder(R_MIN, 0.08).translate([-side * W, hy, 0]), P.c(2)))
        if P.p(0.5):  # raised sub-panels on the door leaf
            n = P.i(1, 3)
            ph = (2 * (H - fw) - 0.1 * (n + 1)) / n
            for k in range(n):
                y = -(H - fw) + 0.1 + ph / 2 + k * (ph + 0.1)
                sub = S.box([W - fw - 0.1, ph / 2, 0.02]).translate([0, y, -recess + pt / 2 + 0.015])
                parts.append((sub, P.c(2)))
    return parts


WEB = 0.07
"""Smallest web between holes (and rim width): with the sheet's thickness a narrower web is a rod."""


def _holes_grid(P: _P, w: float, d: float, margin: float) -> S.SDF2:
    """A grid of circular, square or slot holes in ±w × ±d leaving webs ≥ `WEB`."""
    pitch = P.u(0.15, 0.45)
    nx, ny = max(1, int((2 * (w - margin)) / pitch)), max(1, int((2 * (d - margin)) / pitch))
    px, py = 2 * (w - margin) / nx, 2 * (d - margin) / ny
    cs = [(-w + margin + px * (i + 0.5), -d + margin + py * (j + 0.5)) for i in range(nx) for j in range(ny)]
    cell = min(px, py)  # ≥ 0.15: holes of radius ≥ 0.04 leave webs ≥ WEB
    shape = P.i(0, 2)
    if shape == 0:
        return S.circles2(cs, min(max(P.u(0.2, 0.5) * cell, 0.04), 0.5 * (cell - WEB)))
    if shape == 1:
        hw = min(max(P.u(0.2, 0.45) * cell, 0.04), 0.5 * (cell - WEB) - 1e-3)
        return S.segments2([(x - 1e-3, y) for x, y in cs], [(x + 1e-3, y) for x, y in cs], hw, square=True)
    hw = min(max(P.u(0.12, 0.3) * py, 0.04), 0.5 * (py - WEB))  # slots along x
    ln = max(px / 2 - hw - WEB / 2, 0.005)
    return S.segments2([(x - ln, y) for x, y in cs], [(x + ln, y) for x, y in cs], hw)


def _holes_random(P: _P, w: float, d: float, margin: float) -> S.SDF2:
    """Random non-overlapping round holes (dart throwing) leaving webs ≥ `WEB`."""
    cs, rs = [], []
    for _ in range(P.i(3, 40) * 6):
        r = P.u(0.04, 0.3)
        x, y = P.u(-w + margin + r, w - margin - r), P.u(-d + margin + r, d - margin - r)
        if (w - margin - r) <= (-w + margin + r) or (d - margin - r) <= (-d + margin + r):
            continue
        if all(math.hypot(x - cx, y - cy) > r + cr + WEB for (cx, cy), cr in zip(cs, rs)):
            cs.append((x, y))
            rs.append(r)
        if len(cs) >= 40:
            break
    if not cs:
        cs, rs = [(0.0, 0.0)], [0.5 * min(w, d) - margin]
    return S.circles2(cs, rs)


def perforated_sheet(P: _P) -> list[Part]:
    """A sheet with a grid of holes or random holes, sometimes with a raised rim and feet or posts."""
    w = 1.0
    d = w * ratio(P, 0.3, full=0.3)
    t = _t(P) + 0.005
    margin = P.u(0.08, 0.2)
    holes = _holes_grid(P, w, d, margin) if P.p(0.6) else _holes_random(P, w, d, margin)
    corner = P.u(0.0, 0.5) * margin
    sheet = S.extrude(S.subtract2(S.rect2([w, d], corner), holes), t / 2, axis="y", radius=0.4 * t)  # round rims
    parts: list[Part] = [(sheet, P.c(0))]
    if P.p(0.35):  # a rim around the sheet
        rw, rh = max(P.u(0.5, 0.9) * margin, WEB), P.u(0.03, 0.1)
        rim = S.subtract2(S.rect2([w, d], corner), S.rect2([w - rw, d - rw]))
        parts.append((S.extrude(rim, (t + rh) / 2, axis="y").translate([0, rh / 2, 0]), P.c(1)))
    if P.p(0.4):  # feet or posts at the corners
        hgt = P.u(0.05, 0.6)
        fr = P.u(R_MIN, max(R_MIN, 0.45 * margin))
        for sx in (-1, 1):
            for sz in (-1, 1):
                x, z = sx * (w - margin / 2), sz * (d - margin / 2)
                parts.append((S.cylinder(fr, hgt / 2).translate([x, -t / 2 - hgt / 2 + 0.005, z]), P.c(2)))
    R = AXIS_ROTATIONS[P.i(0, len(AXIS_ROTATIONS) - 1)] if P.p(0.4) else torch.eye(3)
    return [(s.rotate_by(R), c) for s, c in parts]


def pole(P: _P) -> list[Part]:
    """A pole on a base (disc, block, cross feet or none) with a top (ball, crossbars, ring, flag, hooks)
    and rings or collars along it; the whole within ±1."""
    r = P.u(R_MIN, 0.08)
    round_pole = P.p(0.7)
    y0 = -1.0
    parts: list[Part] = []
    top, top_h = P.i(0, 4), 0.0
    ball_r = P.u(1.3, 3.0) * r + 0.01
    ring_R, ring_r = P.u(0.15, 0.4), P.u(R_MIN, 0.06)
    if top == 1:
        top_h = ball_r
    elif top == 3:
        top_h = 2 * ring_R + ring_r
    y1 = 1.0 - top_h
    base = P.i(0, 3)
    if base == 1:
        bh = _t(P, 0.1)
        parts.append((S.cylinder(P.u(0.15, 0.5), bh / 2).translate([0, y0 + bh / 2, 0]), P.c(1)))
    elif base == 2:
        bs, bh = P.u(0.12, 0.4), P.u(0.05, 0.2)
        parts.append((S.box([bs, bh / 2, bs]).translate([0, y0 + bh / 2, 0]), P.c(1)))
    elif base == 3:  # splayed feet
        n = P.i(3, 5)
        reach, fr, rise = P.u(0.25, 0.6), P.u(R_MIN, 0.05), P.u(0.05, 0.3)
        for k in range(n):
            a = 2 * math.pi * k / n
            parts.append((S.capsule([0, y0 + rise, 0], [reach * math.cos(a), y0 + fr, reach * math.sin(a)], fr), P.c(1)))
    body = S.cylinder(r, (y1 - y0) / 2) if round_pole else _bar([r, (y1 - y0) / 2, r])
    parts.insert(0, (body.translate([0, (y0 + y1) / 2, 0]), P.c(0)))
    if top == 1:
        parts.append((S.sphere(ball_r).translate([0, y1, 0]), P.c(2)))
    elif top == 2:  # crossbars (a signpost, a coat stand)
        for k in range(P.i(1, 3)):
            length, a = P.u(0.2, 0.7), P.u(0, math.pi)
            y = y1 - 0.08 - k * P.u(0.15, 0.3)
            off = P.u(-0.5, 0.5) * length
            bar = _bar([length / 2, P.u(R_MIN, 0.1), P.u(0.02, 0.05)]).rotate("y", a)
            parts.append((bar.translate([off * math.cos(a), y, -off * math.sin(a)]), P.c(2)))
    elif top == 3:  # a ring standing on the pole
        ring = S.torus(ring_R, ring_r).rotate("x", math.pi / 2)
        parts.append((ring.translate([0, y1 + ring_R, 0]), P.c(2)))
    elif top == 4:  # a flag or hooks
        if P.p(0.5):
            fwid, fh = P.u(0.3, 0.7), P.u(0.2, 0.45)
            parts.append((S.box([fwid / 2, fh / 2, _t(P, 0.04) / 2]).translate([r + fwid / 2 - 0.005, y1 - fh / 2, 0]), P.c(2)))
        else:
            n = P.i(2, 6)
            for k in range(n):
                a = 2 * math.pi * k / n
                tip = [0.25 * math.cos(a), y1 - 0.05, 0.25 * math.sin(a)]
                parts.append((S.capsule([0, y1 - 0.25, 0], tip, R_MIN), P.c(2)))
    for _ in range(P.i(1, 3) if P.p(0.5) else 0):  # collars along the pole
        y = P.u(y0 + 0.3, y1 - 0.3)
        parts.append((S.cylinder(r + P.u(0.04, 0.08), P.u(0.03, 0.06)).translate([0, y, 0]), P.c(3)))
    return parts


def _polyhedron(P: _P) -> tuple[torch.Tensor, list[tuple[int, int]]]:
    """Vertices [V, 3] and edges of a random convex polyhedron: box, tetrahedron, octahedron, prism,
    pyramid, icosahedron or cuboctahedron."""
    kind = P.i(0, 6)
    if kind == 0:
        v = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    elif kind == 1:
        v = torch.tensor([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
    elif kind == 2:
        v = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    elif kind == 3 or kind == 4:
        n = P.i(3, 6)
        ring = torch.tensor([[math.cos(2 * math.pi * k / n), 0.0, math.sin(2 * math.pi * k / n)] for k in range(n)])
        if kind == 3:
            v = torch.cat([ring + torch.tensor([0.0, -1, 0]), ring + torch.tensor([0.0, 1, 0])])
        else:
            v = torch.cat([ring + torch.tensor([0.0, -1, 0]), torch.tensor([[0.0, 1, 0]])])
    elif kind == 5:
        g = (1 + math.sqrt(5)) / 2
        v = torch.tensor([c for a in (-1.0, 1.0) for b in (-g, g) for c in ([0, a, b], [a, b, 0], [b, 0, a])])
    else:
        v = torch.tensor([c for a in (-1.0, 1.0) for b in (-1.0, 1.0) for c in ([0, a, b], [a, b, 0], [b, 0, a])])
    d = torch.cdist(v, v)
    shortest = float(d[d > 1e-6].min())
    edges = [(i, j) for i in range(len(v)) for j in range(i + 1, len(v)) if d[i, j] < shortest * 1.01]
    if kind == 3 or kind == 4:  # the rings' edges are not the shortest ones: connect explicitly
        n = len(v) // 2 if kind == 3 else len(v) - 1
        edges = [(k, (k + 1) % n) for k in range(n)]
        if kind == 3:
            edges += [(n + k, n + (k + 1) % n) for k in range(n)] + [(k, n + k) for k in range(n)]
        else:
            edges += [(k, n) for k in range(n)]
    scale = torch.tensor([P.u(0.4, 1.0), P.u(0.4, 1.0), P.u(0.4, 1.0)]) if P.p(0.6) else torch.ones(3)
    v = v * scale
    return v / float(v.norm(dim=-1).max()), edges


def wireframe(P: _P) -> list[Part]:
    """The edges of a box or a polyhedron as rods, sometimes with balls at the joints or one face filled."""
    v, edges = _polyhedron(P)
    r = P.u(R_MIN, 0.07)
    v = v * (1.0 - r - 0.05)  # the whole frame inside the unit ball (any rotation keeps it within 2)
    a = torch.stack([v[i] for i, _ in edges])
    b = torch.stack([v[j] for _, j in edges])
    parts: list[Part] = [(S.rods(a, b, r), P.c(0))]
    if P.p(0.5):
        jr = r + P.u(0.025, 0.05)
        parts.append((S.rods(v, v, jr), P.c(1)))
    R = S.random_rotation(P.u(0, 1), P.u(0, 1), P.u(0, 1)) if P.p(0.4) else torch.eye(3)
    return [(s.rotate_by(R), c) for s, c in parts]


def tripod(P: _P) -> list[Part]:
    """Three or four splayed legs from a hub, an optional column and spreaders, and a head: a camera
    block, a tray, a tilted music-stand plate, a ring or a bowl; the whole within ±1."""
    n = 3 if P.p(0.75) else 4
    head = P.i(0, 4)
    hw, pw, ph, tilt = P.u(0.1, 0.3), P.u(0.3, 0.6), P.u(0.2, 0.4), P.u(0.2, 0.6)
    bowl_R, bowl_a = P.u(0.2, 0.5), P.u(0.3, 0.5) * math.pi
    head_h = [hw * 1.5, 0.05, 2 * ph * math.cos(tilt) + 0.05, 0.05, bowl_R * (1 - math.cos(bowl_a)) + 0.05][head]
    ceiling = 1.0 - head_h  # where the head sits
    hub_y = min(P.u(-0.2, 0.6), ceiling)
    spread, lr, phase = P.u(0.3, 0.95), P.u(R_MIN, 0.055), P.u(0, 2 * math.pi)
    feet = [(spread * math.cos(phase + 2 * math.pi * k / n), -1.0 + lr, spread * math.sin(phase + 2 * math.pi * k / n)) for k in range(n)]
    parts: list[Part] = [(S.capsule([0, hub_y, 0], list(f), lr), P.c(0)) for f in feet]
    parts.append((S.sphere(lr * 2.0).translate([0, hub_y, 0]), P.c(1)))
    if P.p(0.4):  # spreaders between the legs
        s = P.u(0.3, 0.6)
        mids = [(f[0] * s, hub_y + (f[1] - hub_y) * s, f[2] * s) for f in feet]
        for k in range(n):
            parts.append((S.capsule(list(mids[k]), list(mids[(k + 1) % n]), R_MIN), P.c(1)))
    top = hub_y
    if P.p(0.6) and ceiling > hub_y + 0.15:  # a centre column
        top = P.u(hub_y + 0.1, ceiling)
        parts.append((S.cylinder(lr * P.u(0.8, 1.4), (top - hub_y) / 2 + 0.02).translate([0, (top + hub_y) / 2, 0]), P.c(1)))
    if head == 0:  # camera-like block
        parts.append((S.rounded_box([hw, hw * P.u(0.5, 0.7), hw * P.u(0.5, 0.8)], 0.02).translate([0, top + hw * 0.7, 0]), P.c(2)))
    elif head == 1:  # tray
        parts.append((S.cylinder(P.u(0.2, 0.6), _t(P, 0.06) / 2 + 0.005).translate([0, top, 0]), P.c(2)))
    elif head == 2:  # tilted plate and its ledge (a music stand)
        plate_ = S.box([pw, ph, _t(P, 0.05) / 2]).rotate("x", -tilt).translate([0, top + ph * math.cos(tilt), 0])
        parts.append((plate_, P.c(2)))
        parts.append((_bar([pw, 0.03, 0.06]).rotate("x", -tilt).translate([0, top + 0.03, 0.04]), P.c(2)))
    elif head == 3:  # ring (a plant stand)
        parts.append((S.torus(P.u(0.15, 0.5), P.u(R_MIN, 0.06)).translate([0, top, 0]), P.c(2)))
    else:  # bowl
        bowl = S.revolve(S.arc2(bowl_R, bowl_a, _t(P, 0.06) / 2).rotate(math.pi))
        parts.append((bowl.translate([0, top + bowl_R, 0]), P.c(2)))
    return parts


def lattice(P: _P) -> list[Part]:
    """Rails and rungs: a ladder, a fence, a planar grille or a 3-D rack of rods."""
    kind = P.i(0, 3)
    r = P.u(R_MIN, 0.06)
    r_rail = r if P.p(0.5) else r + P.u(0.03, 0.05)  # flush with the rungs, or clearly thicker
    square = P.p(0.4)

    def bar(a: list[float], b: list[float], rad: float) -> SDF:
        if not square:
            return S.capsule(a, b, rad)
        ta, tb = torch.tensor(a), torch.tensor(b)
        d = tb - ta
        k = int(d.abs().argmax())
        half = [rad, rad, rad]
        half[k] = float(d.abs()[k]) / 2 + rad
        return _bar(half).translate(((ta + tb) / 2).tolist())

    parts: list[Part] = []
    if kind == 0:  # ladder: 2 rails, n rungs
        w = P.u(0.25, 0.6)
        n = P.i(3, 10)
        for sx in (-1, 1):
            parts.append((bar([sx * w, -1 + r, 0], [sx * w, 1 - r, 0], r_rail), P.c(0)))
        for k in range(n):
            y = -1 + (k + 1) * 2 / (n + 1)
            parts.append((bar([-w, y, 0], [w, y, 0], r), P.c(1)))
    elif kind == 1:  # fence: n posts, 2–3 rails
        n, m = P.i(2, 7), P.i(1, 3)
        h = P.u(0.3, 1.0)
        for k in range(n):
            x = -1 + r + (2 - 2 * r) * k / (n - 1)
            parts.append((bar([x, -h, 0], [x, h, 0], r_rail), P.c(0)))
        for k in range(m):
            y = -h + (k + 1) * 2 * h / (m + 1)
            parts.append((bar([-1 + r, y, 0], [1 - r, y, 0], r), P.c(1)))
    elif kind == 2:  # planar grille: nx × ny rods, optional border
        nx, ny = P.i(2, 8), P.i(2, 8)
        hx, hy = 1.0 - r, ratio(P, 0.3, 0.3) - r
        for k in range(nx):
            x = -hx + 2 * hx * k / (nx - 1)
            parts.append((bar([x, -hy, 0], [x, hy, 0], r), P.c(0)))
        for k in range(ny):
            y = -hy + 2 * hy * k / (ny - 1)
            parts.append((bar([-hx, y, 0], [hx, y, 0], r), P.c(1)))
    else:  # rack: a 3-D grid of rods along the three axes
        n = [P.i(2, 3), P.i(2, 4), P.i(2, 3)]
        h = [1.0 - r, P.u(0.5, 1.0) - r, P.u(0.3, 1.0) - r]

        def coord(axis: int, k: int) -> float:
            return -h[axis] + 2 * h[axis] * k / (n[axis] - 1)

        for axis in range(3):
            o1, o2 = [a for a in range(3) if a != axis]
            for i in range(n[o1]):
                for j in range(n[o2]):
                    a, b = [0.0] * 3, [0.0] * 3
                    a[o1] = b[o1] = coord(o1, i)
                    a[o2] = b[o2] = coord(o2, j)
                    a[axis], b[axis] = -h[axis], h[axis]
                    parts.append((bar(a, b, r), P.c(axis)))
    R = AXIS_ROTATIONS[P.i(0, len(AXIS_ROTATIONS) - 1)] if P.p(0.3) else torch.eye(3)
    return [(s.rotate_by(R), c) for s, c in parts]


FAMILIES: dict[str, Callable[[_P], list[Part]]] = {
    "plate": plate, "folded_plate": folded_plate, "curved_plate": curved_plate, "dome": dome,
    "framed_panel": framed_panel, "perforated_sheet": perforated_sheet, "pole": pole,
    "wireframe": wireframe, "tripod": tripod, "lattice": lattice,
}
