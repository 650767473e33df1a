"""Analytic signed distance primitives and CSG operators, in torch.

Convention (rpg-wide): the SDF is POSITIVE INSIDE, 0 on the surface, negative outside, and close to
metric (exact for sphere, box, rounded box, capsule, cylinder, torus; a good bound for the capped cone,
the ellipsoid and the smooth union). Axes are Y-up. Every node is an `SDF`: call it on points
`[M, 3]` to get values `[M]`; `lo`/`hi` are a conservative axis-aligned box around the solid, used to
place the sampling grid.

CSG with positive-inside values: union = max, intersection = min, subtraction a − b = min(a, −b),
smooth union = smooth max.

Beyond the primitives: planar regions (`SDF2`: exact polygons with holes, strokes, arcs, discs) that
`extrude` (prisms, wedges, letters, gears, plates) and `revolve` / `lathe` (surfaces of revolution)
turn into solids with exact distance; `round_cones` / `tube` / `rods` (unions of capsules and round
cones along polylines, culled per grid cell); `rotate_by`, `random_rotation`, `rotation_y_to`.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

Tensor = torch.Tensor
Vec3 = Sequence[float]


class SDF:
    """A solid: `sdf(p [M, 3]) -> [M]` (positive inside) plus a conservative box `lo`, `hi` (each [3])."""

    def __init__(self, fn: Callable[[Tensor], Tensor], lo: Vec3, hi: Vec3) -> None:
        self.fn = fn
        self.lo = torch.as_tensor(lo, dtype=torch.float32).reshape(3)
        self.hi = torch.as_tensor(hi, dtype=torch.float32).reshape(3)

    def __call__(self, p: Tensor) -> Tensor:
        return self.fn(p)

    # --- transforms -------------------------------------------------------------------------------
    def translate(self, t: Vec3) -> "SDF":
        tt = torch.as_tensor(t, dtype=torch.float32)
        return SDF(lambda p: self.fn(p - tt), self.lo + tt, self.hi + tt)

    def rotate(self, axis: str, angle: float) -> "SDF":
        """Rotate the solid by `angle` radians about the world `axis` ("x", "y" or "z"), right-handed."""
        R = rotation_matrix(axis, angle)
        corners = _box_corners(self.lo, self.hi) @ R.T
        # A point p of the rotated solid is R·q with q in the original: q = Rᵀp, i.e. row form p @ R.
        return SDF(lambda p: self.fn(p @ R), corners.min(0).values, corners.max(0).values)

    def scale(self, s: float) -> "SDF":
        """Uniform scale about the origin (keeps the field metric)."""
        return SDF(lambda p: self.fn(p / s) * s, self.lo * s, self.hi * s)

    def mirror_x(self) -> "SDF":
        """Union of the solid and its mirror image across the x = 0 plane (left/right symmetry)."""
        lo = torch.minimum(self.lo, torch.stack([-self.hi[0], self.lo[1], self.lo[2]]))
        hi = torch.maximum(self.hi, torch.stack([-self.lo[0], self.hi[1], self.hi[2]]))
        sign = torch.tensor([-1.0, 1.0, 1.0])
        return SDF(lambda p: torch.maximum(self.fn(p), self.fn(p * sign)), lo, hi)

    def rotate_by(self, R: Tensor | Sequence[Sequence[float]]) -> "SDF":
        """Rotate the solid by the [3, 3] rotation matrix `R` (a point q of the solid moves to R·q)."""
        Rt = torch.as_tensor(R, dtype=torch.float32).reshape(3, 3)
        corners = _box_corners(self.lo, self.hi) @ Rt.T
        return SDF(lambda p: self.fn(p @ Rt), corners.min(0).values, corners.max(0).values)


def rotation_matrix(axis: str, angle: float) -> Tensor:
    """[3, 3] right-handed rotation about a world axis."""
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        m = [[1, 0, 0], [0, c, -s], [0, s, c]]
    elif axis == "y":
        m = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    elif axis == "z":
        m = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    else:
        raise ValueError(f"axis must be x, y or z, got {axis!r}")
    return torch.tensor(m, dtype=torch.float32)


def _box_corners(lo: Tensor, hi: Tensor) -> Tensor:
    idx = torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=torch.bool)
    return torch.where(idx, hi, lo)


def _length2(x: Tensor, y: Tensor) -> Tensor:
    return torch.sqrt(x * x + y * y)


# --- primitives (centred at the origin, Y is the main axis) ------------------------------------------
def sphere(r: float) -> SDF:
    return SDF(lambda p: r - p.norm(dim=-1), [-r] * 3, [r] * 3)


def box(half: Vec3) -> SDF:
    """Axis-aligned box with half-extents `half` [3]."""
    b = torch.as_tensor(half, dtype=torch.float32)

    def f(p: Tensor) -> Tensor:
        q = p.abs() - b
        outside = q.clamp(min=0).norm(dim=-1)
        inside = q.max(dim=-1).values.clamp(max=0)
        return -(outside + inside)

    return SDF(f, -b, b)


def rounded_box(half: Vec3, radius: float) -> SDF:
    """Box of half-extents `half` whose edges are rounded with `radius` (≤ the smallest half-extent)."""
    b = torch.as_tensor(half, dtype=torch.float32)
    r = float(min(radius, float(b.min()) * 0.999))
    inner = box((b - r).tolist())
    return SDF(lambda p: inner(p) + r, -b, b)


def capsule(a: Vec3, b: Vec3, r: float) -> SDF:
    """Segment a→b swept by a ball of radius r."""
    ta = torch.as_tensor(a, dtype=torch.float32)
    tb = torch.as_tensor(b, dtype=torch.float32)
    ba = tb - ta
    denom = float((ba * ba).sum()) or 1e-12

    def f(p: Tensor) -> Tensor:
        pa = p - ta
        h = ((pa @ ba) / denom).clamp(0.0, 1.0)
        return r - (pa - h[:, None] * ba).norm(dim=-1)

    return SDF(f, torch.minimum(ta, tb) - r, torch.maximum(ta, tb) + r)


def cylinder(r: float, half_h: float) -> SDF:
    """Capped cylinder about the Y axis: radius r, y in [−half_h, half_h]."""

    def f(p: Tensor) -> Tensor:
        dx = _length2(p[:, 0], p[:, 2]) - r
        dy = p[:, 1].abs() - half_h
        outside = _length2(dx.clamp(min=0), dy.clamp(min=0))
        inside = torch.maximum(dx, dy).clamp(max=0)
        return -(outside + inside)

    return SDF(f, [-r, -half_h, -r], [r, half_h, r])


def cone(r_bottom: float, r_top: float, half_h: float) -> SDF:
    """Capped cone / frustum about the Y axis: radius r_bottom at y = −half_h, r_top at y = +half_h."""
    rmax = max(r_bottom, r_top)
    k2 = torch.tensor([r_top - r_bottom, 2.0 * half_h])
    k2dot = float((k2 * k2).sum())

    def f(p: Tensor) -> Tensor:
        qx = _length2(p[:, 0], p[:, 2])
        qy = p[:, 1]
        rr = torch.where(qy < 0, torch.full_like(qx, r_bottom), torch.full_like(qx, r_top))
        cax = qx - torch.minimum(qx, rr)
        cay = qy.abs() - half_h
        # cb = q - k1 + k2 * clamp(dot(k1 - q, k2) / dot(k2, k2), 0, 1), with k1 = (r_top, half_h)
        t = (((r_top - qx) * k2[0] + (half_h - qy) * k2[1]) / k2dot).clamp(0.0, 1.0)
        cbx = qx - r_top + k2[0] * t
        cby = qy - half_h + k2[1] * t
        s = torch.where((cbx < 0) & (cay < 0), -1.0, 1.0)
        d2 = torch.minimum(cax * cax + cay * cay, cbx * cbx + cby * cby)
        return -(s * torch.sqrt(d2))

    return SDF(f, [-rmax, -half_h, -rmax], [rmax, half_h, rmax])


def torus(R: float, r: float) -> SDF:
    """Torus in the XZ plane (axis Y): major radius R, tube radius r."""

    def f(p: Tensor) -> Tensor:
        qx = _length2(p[:, 0], p[:, 2]) - R
        return r - _length2(qx, p[:, 1])

    return SDF(f, [-R - r, -r, -R - r], [R + r, r, R + r])


def ellipsoid(radii: Vec3) -> SDF:
    """Axis-aligned ellipsoid (bound-style approximation of the distance, exact sign)."""
    rad = torch.as_tensor(radii, dtype=torch.float32)

    def f(p: Tensor) -> Tensor:
        k0 = (p / rad).norm(dim=-1)
        k1 = (p / (rad * rad)).norm(dim=-1).clamp(min=1e-9)
        return -(k0 * (k0 - 1.0) / k1)

    return SDF(f, -rad, rad)


def exact_ellipsoid(radii: Vec3, iterations: int = 12) -> SDF:
    """Axis-aligned ellipsoid with the exact signed distance (unlike `ellipsoid`, right at any
    proportion): the nearest surface point y_i = a_i² x_i / (a_i² + t) with t the root of
    Σ (a_i x_i / (a_i² + t))² = 1, found by Newton steps from below (monotone: the function is convex
    and decreasing), in float64. Points on the plane of the shortest axis whose nearest point leaves
    that plane (the degenerate case, and within 1e-5 of it, where Newton would crawl) are handled in
    closed form."""
    rad = [float(r) for r in radii]
    order = sorted(range(3), key=lambda i: -rad[i])  # longest axis first
    a = torch.tensor([rad[i] for i in order], dtype=torch.float64)
    a2 = a * a
    amin = float(a[2])
    tied = (a - amin).abs() <= 1e-9 * amin  # axes as short as the shortest
    perm = torch.tensor(order)

    def f(p: Tensor) -> Tensor:
        y = p[:, perm].double().abs()
        ay = a * y
        norm = y.norm(dim=-1)
        t = torch.maximum((ay - a2).amax(dim=-1), -a2[2] * (1 - 1e-9))  # F(t) ≥ 0 here
        for _ in range(iterations):
            q = ay / (a2 + t[:, None])
            F = (q * q).sum(-1) - 1.0
            dF = -2.0 * (q * q / (a2 + t[:, None])).sum(-1)
            t = t - F / dF.clamp(max=-1e-300)
        t = torch.minimum(t, float(a[0]) * norm)
        near = a2 * y / (a2 + t[:, None])
        dist = (near - y).norm(dim=-1)
        # degenerate: on the shortest axis' plane with Σ over the longer axes of (a_i y_i/(a_i² − a_min²))² < 1
        den = torch.where(tied, torch.ones_like(a2), a2 - a2[2])
        yd = torch.where(tied, torch.zeros_like(y), a2 * y / den)
        rest = 1.0 - ((yd / a) ** 2).sum(-1)
        degenerate = (y[:, tied].amax(dim=-1) <= 1e-5 * amin) & (rest > 0)  # (within 1e-5 of it)
        d_deg = torch.sqrt(((yd - y) ** 2).sum(-1) + a2[2] * rest.clamp(min=0))
        dist = torch.where(degenerate, d_deg, dist)
        inside = ((y / a) ** 2).sum(-1) < 1.0
        return torch.where(inside, dist, -dist).float()

    r = torch.tensor(rad)
    return SDF(f, -r, r)


# --- CSG ------------------------------------------------------------------------------------------
def union(*parts: SDF) -> SDF:
    def f(p: Tensor) -> Tensor:
        out = parts[0](p)
        for s in parts[1:]:
            out = torch.maximum(out, s(p))
        return out

    lo = torch.stack([s.lo for s in parts]).min(0).values
    hi = torch.stack([s.hi for s in parts]).max(0).values
    return SDF(f, lo, hi)


def intersection(*parts: SDF) -> SDF:
    def f(p: Tensor) -> Tensor:
        out = parts[0](p)
        for s in parts[1:]:
            out = torch.minimum(out, s(p))
        return out

    lo = torch.stack([s.lo for s in parts]).max(0).values
    hi = torch.stack([s.hi for s in parts]).min(0).values
    return SDF(f, lo, torch.maximum(hi, lo))


def subtract(a: SDF, *cutters: SDF) -> SDF:
    """a minus every cutter."""

    def f(p: Tensor) -> Tensor:
        out = a(p)
        for s in cutters:
            out = torch.minimum(out, -s(p))
        return out

    return SDF(f, a.lo, a.hi)


def smooth_union(a: SDF, b: SDF, k: float) -> SDF:
    """Polynomial smooth max with blend radius k (positive-inside form of iq's smooth-min)."""

    def f(p: Tensor) -> Tensor:
        da, db = a(p), b(p)
        h = (0.5 + 0.5 * (da - db) / k).clamp(0.0, 1.0)
        return db + (da - db) * h + k * h * (1.0 - h)

    return SDF(f, torch.minimum(a.lo, b.lo) - k, torch.maximum(a.hi, b.hi) + k)


# --- rotations ------------------------------------------------------------------------------------
def random_rotation(u1: float, u2: float, u3: float) -> Tensor:
    """[3, 3] rotation, uniformly distributed over SO(3) when u1, u2, u3 are uniform in [0, 1) (Shoemake)."""
    a, b = math.sqrt(1.0 - u1), math.sqrt(u1)
    x, y = a * math.sin(2 * math.pi * u2), a * math.cos(2 * math.pi * u2)
    z, w = b * math.sin(2 * math.pi * u3), b * math.cos(2 * math.pi * u3)
    m = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return torch.tensor(m, dtype=torch.float32)


# --- planar regions (cross-sections for extrusions and surfaces of revolution) ----------------------
class SDF2:
    """A planar region: `region(q [M, 2]) -> [M]` signed distance, positive inside, plus a conservative
    box `lo`, `hi` (each [2]). `extrude` and `revolve` turn regions into solids; an exact region field
    gives an exact solid field."""

    def __init__(self, fn: Callable[[Tensor], Tensor], lo: Sequence[float], hi: Sequence[float]) -> None:
        self.fn = fn
        self.lo = torch.as_tensor(lo, dtype=torch.float32).reshape(2)
        self.hi = torch.as_tensor(hi, dtype=torch.float32).reshape(2)

    def __call__(self, q: Tensor) -> Tensor:
        return self.fn(q)

    def translate(self, t: Sequence[float]) -> "SDF2":
        tt = torch.as_tensor(t, dtype=torch.float32).reshape(2)
        return SDF2(lambda q: self.fn(q - tt), self.lo + tt, self.hi + tt)

    def rotate(self, angle: float) -> "SDF2":
        """Rotate the region counter-clockwise by `angle` radians about the origin."""
        c, s = math.cos(angle), math.sin(angle)
        R = torch.tensor([[c, -s], [s, c]], dtype=torch.float32)
        corners = torch.tensor([[self.lo[0], self.lo[1]], [self.lo[0], self.hi[1]],
                                [self.hi[0], self.lo[1]], [self.hi[0], self.hi[1]]]) @ R.T
        return SDF2(lambda q: self.fn(q @ R), corners.min(0).values, corners.max(0).values)

    def scale(self, s: float) -> "SDF2":
        """Uniform scale about the origin (keeps the field metric)."""
        return SDF2(lambda q: self.fn(q / s) * s, self.lo * s, self.hi * s)

    def offset(self, r: float) -> "SDF2":
        """The region grown by r (the level set −r of the field; exact outside for an exact field)."""
        return SDF2(lambda q: self.fn(q) + r, self.lo - r, self.hi + r)


_BLOCK = 1 << 21  # elements of one [points, edges] temporary


def _edges_d2_crossings(q: Tensor, a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Squared distance from q [m, 2] to the nearest of the segments a→b [g, 2], and how many of them a
    ray from q towards +x crosses (half-open in y, so a vertex on the ray counts once) -> [m], [m]."""
    ex, ey = (b[:, 0] - a[:, 0]), (b[:, 1] - a[:, 1])
    inv = 1.0 / (ex * ex + ey * ey).clamp(min=1e-30)
    wx = q[:, 0:1] - a[:, 0]
    wy = q[:, 1:2] - a[:, 1]
    t = ((wx * ex + wy * ey) * inv).clamp(0.0, 1.0)
    dx, dy = wx - t * ex, wy - t * ey
    d2 = (dx * dx + dy * dy).min(dim=1).values
    qy = q[:, 1:2]
    span = (a[:, 1] > qy) != (b[:, 1] > qy)
    crosses = span & ((ex * wy - ey * wx) * ey > 0)  # left of an upward edge / right of a downward one
    return d2, crosses.sum(dim=1)


class _EdgeSet:
    """Planar segments a→b [E, 2] in groups of consecutive edges, for exact nearest-edge distance and
    ray-crossing parity with bounding-circle culling (a smooth outline's neighbouring edges are close)."""

    def __init__(self, a: Tensor, b: Tensor, group: int = 8) -> None:
        self.a, self.b = a.contiguous(), b.contiguous()
        n = a.shape[0]
        self.groups = [(i, min(i + group, n)) for i in range(0, n, group)]
        cen, rad, box = [], [], []
        for i, j in self.groups:
            pts = torch.cat([a[i:j], b[i:j]])
            lo, hi = pts.min(0).values, pts.max(0).values
            c = (lo + hi) / 2
            cen.append(c)
            rad.append(float((pts - c).norm(dim=-1).max()))
            box.append([float(lo[1]), float(hi[1]), float(hi[0])])
        self.centre = torch.stack(cen)
        self.radius = torch.tensor(rad)
        self.box = box  # per group: y min, y max, x max

    def _all(self, q: Tensor) -> tuple[Tensor, Tensor]:
        step = max(1, _BLOCK // max(q.shape[0], 1))
        d2 = torch.full((q.shape[0],), float("inf"))
        n = torch.zeros(q.shape[0], dtype=torch.long)
        for i in range(0, self.a.shape[0], step):
            e2, c = _edges_d2_crossings(q, self.a[i:i + step], self.b[i:i + step])
            d2, n = torch.minimum(d2, e2), n + c
        return d2, n

    def query(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """q [M, 2] -> (distance to the nearest edge [M], odd number of +x ray crossings [M] bool)."""
        m = q.shape[0]
        if len(self.groups) <= 2 or m < 256:
            d2, n = self._all(q)
            return d2.sqrt(), n % 2 == 1
        lb = (torch.cdist(q, self.centre) - self.radius).clamp(min=0.0)  # [M, G] lower bounds
        first = lb.argmin(dim=1)
        d2 = torch.full((m,), float("inf"))
        n = torch.zeros(m, dtype=torch.long)
        for k, (i, j) in enumerate(self.groups):  # each point against its nearest group first
            idx = (first == k).nonzero().squeeze(1)
            if idx.numel():
                d2[idx], n[idx] = _edges_d2_crossings(q[idx], self.a[i:j], self.b[i:j])
        qx, qy = q[:, 0], q[:, 1]
        for k, (i, j) in enumerate(self.groups):  # then every group that may be nearer or is crossed
            ylo, yhi, xhi = self.box[k]
            lbk = lb[:, k]
            need = ((lbk * lbk < d2) | ((qy >= ylo) & (qy <= yhi) & (qx <= xhi))) & (first != k)
            idx = need.nonzero().squeeze(1)
            if idx.numel():
                e2, c = _edges_d2_crossings(q[idx], self.a[i:j], self.b[i:j])
                d2[idx] = torch.minimum(d2[idx], e2)
                n[idx] += c
        return d2.sqrt(), n % 2 == 1


def _loop_edges(loops: Sequence[Sequence[Sequence[float]]]) -> tuple[Tensor, Tensor]:
    a, b = [], []
    for loop in loops:
        v = torch.as_tensor(loop, dtype=torch.float32).reshape(-1, 2)
        if v.shape[0] < 3:
            raise ValueError(f"a polygon loop needs at least 3 vertices, got {v.shape[0]}")
        a.append(v)
        b.append(torch.roll(v, -1, dims=0))
    return torch.cat(a), torch.cat(b)


def polygon2(*loops: Sequence[Sequence[float]]) -> SDF2:
    """Exact signed distance to a polygon given as closed vertex loops [(x, y), ...] (even-odd rule:
    a loop inside another is a hole). Loops must not cross each other or themselves."""
    a, b = _loop_edges(loops)
    edges = _EdgeSet(a, b)

    def f(q: Tensor) -> Tensor:
        d, inside = edges.query(q)
        return torch.where(inside, d, -d)

    pts = torch.cat([a, b])
    return SDF2(f, pts.min(0).values, pts.max(0).values)


def _signed_area(v: Tensor) -> float:
    return 0.5 * float((v[:, 0] * torch.roll(v[:, 1], -1) - torch.roll(v[:, 0], -1) * v[:, 1]).sum())


def inset_polygon(vertices: Sequence[Sequence[float]], d: float) -> list[tuple[float, float]] | None:
    """The simple polygon's edges moved inwards by d, each vertex where its two edge lines meet (a mitre
    offset); None when d is too large for that to keep every edge's direction (the outline would change
    its topology)."""
    v = torch.as_tensor(vertices, dtype=torch.float64).reshape(-1, 2)
    if _signed_area(v) < 0:
        v = v.flip(0)
    e = torch.roll(v, -1, 0) - v
    t = e / e.norm(dim=-1, keepdim=True).clamp(min=1e-300)
    nrm = torch.stack([-t[:, 1], t[:, 0]], -1)  # inward normals of a counter-clockwise outline
    p = v + d * nrm  # a point on each moved edge line
    prev_t, prev_p = torch.roll(t, 1, 0), torch.roll(p, 1, 0)
    den = prev_t[:, 0] * t[:, 1] - prev_t[:, 1] * t[:, 0]  # cross(prev edge, edge)
    w = p - prev_p
    s = (w[:, 0] * t[:, 1] - w[:, 1] * t[:, 0]) / torch.where(den.abs() < 1e-12, torch.ones_like(den), den)
    out = torch.where((den.abs() < 1e-12)[:, None], p, prev_p + s[:, None] * prev_t)
    e2 = torch.roll(out, -1, 0) - out
    if bool(((e2 * e).sum(-1) <= 0).any()) or _signed_area(out) <= 0:
        return None
    return [(float(x), float(y)) for x, y in out]


def rounded_polygon2(vertices: Sequence[Sequence[float]], r: float) -> SDF2:
    """A simple polygon whose convex corners are rounded with radius r (reflex corners stay sharp): the
    polygon inset by r, grown by r. Exact for a convex polygon. r is halved until the inset is valid."""
    while r > 1e-4:
        inner = inset_polygon(vertices, r)
        if inner is not None:
            return polygon2(inner).offset(r)
        r /= 2
    return polygon2(vertices)


def regular_polygon(n: int, r: float, phase: float = 0.0) -> list[tuple[float, float]]:
    """Vertices of a regular n-gon of circumradius r, counter-clockwise, the first at angle π/2 + phase."""
    return [(r * math.cos(math.pi / 2 + phase + 2 * math.pi * k / n), r * math.sin(math.pi / 2 + phase + 2 * math.pi * k / n))
            for k in range(n)]


def circle2(r: float) -> SDF2:
    return SDF2(lambda q: r - q.norm(dim=-1), [-r, -r], [r, r])


def rect2(half: Sequence[float], radius: float = 0.0) -> SDF2:
    """Axis-aligned rectangle of half-extents `half` [2], corners rounded with `radius` (exact)."""
    h = torch.as_tensor(half, dtype=torch.float32).reshape(2)
    r = float(min(radius, float(h.min()) * 0.999))
    hi = h - r

    def f(q: Tensor) -> Tensor:
        d = q.abs() - hi
        return r - (d.clamp(min=0).norm(dim=-1) + d.max(dim=-1).values.clamp(max=0))

    return SDF2(f, -h, h)


def circles2(centres: Sequence[Sequence[float]], radii: Sequence[float] | float) -> SDF2:
    """Union of discs (exact outside; inside exact where the discs do not overlap)."""
    c = torch.as_tensor(centres, dtype=torch.float32).reshape(-1, 2)
    r = torch.as_tensor(radii, dtype=torch.float32).expand(c.shape[0]).clone()

    def f(q: Tensor) -> Tensor:
        out = torch.full((q.shape[0],), -float("inf"))
        step = max(1, _BLOCK // max(q.shape[0], 1))
        for i in range(0, c.shape[0], step):
            out = torch.maximum(out, (r[i:i + step] - torch.cdist(q, c[i:i + step])).max(dim=1).values)
        return out

    return SDF2(f, (c - r[:, None]).min(0).values, (c + r[:, None]).max(0).values)


def arc2(radius: float, half_angle: float, half_width: float) -> SDF2:
    """Band of half-width `half_width` around the circular arc of `radius` centred on the origin that
    spans ±`half_angle` (≤ π) about the +y axis; round ends. Exact."""
    sa, ca = math.sin(half_angle), math.cos(half_angle)
    end = torch.tensor([radius * sa, radius * ca])

    def f(q: Tensor) -> Tensor:
        x, y = q[:, 0].abs(), q[:, 1]
        on_arc = ca * x <= sa * y  # the angle of q from +y is at most half_angle
        d_arc = (_length2(x, y) - radius).abs()
        d_end = _length2(x - end[0], y - end[1])
        return half_width - torch.where(on_arc, d_arc, d_end)

    reach = radius + half_width
    ylo = -reach if half_angle >= math.pi / 2 else radius * ca - half_width
    xhi = reach if half_angle >= math.pi / 2 else radius * sa + half_width
    return SDF2(f, [-xhi, ylo], [xhi, reach])


def segments2(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], half_width: float,
              square: bool = False) -> SDF2:
    """Strokes: the segments a→b [E, 2] thickened by `half_width`, with round caps, or with square caps
    (each stroke an oriented rectangle reaching `half_width` past its ends). Exact outside."""
    ta = torch.as_tensor(a, dtype=torch.float32).reshape(-1, 2)
    tb = torch.as_tensor(b, dtype=torch.float32).reshape(-1, 2)
    e = tb - ta
    length = e.norm(dim=-1).clamp(min=1e-9)
    ux, uy = e[:, 0] / length, e[:, 1] / length
    mid = (ta + tb) / 2
    hw = float(half_width)

    def f(q: Tensor) -> Tensor:
        wx, wy = q[:, 0:1] - mid[:, 0], q[:, 1:2] - mid[:, 1]
        along = (wx * ux + wy * uy).abs() - length / 2
        across = (wx * uy - wy * ux).abs()
        if square:
            dx, dy = along - hw, across - hw
            d = _length2(dx.clamp(min=0), dy.clamp(min=0)) + torch.maximum(dx, dy).clamp(max=0)
            return -d.min(dim=1).values
        return hw - _length2(along.clamp(min=0), across).min(dim=1).values

    pts = torch.cat([ta, tb])
    pad = hw * (1.5 if square else 1.0)
    return SDF2(f, pts.min(0).values - pad, pts.max(0).values + pad)


def polyline2(points: Sequence[Sequence[float]], half_width: float, closed: bool = False,
              square: bool = False) -> SDF2:
    """A polyline [(x, y), ...] thickened by `half_width` (see `segments2`)."""
    v = torch.as_tensor(points, dtype=torch.float32).reshape(-1, 2)
    b = torch.roll(v, -1, dims=0) if closed else v[1:]
    a = v if closed else v[:-1]
    return segments2(a, b, half_width, square=square)


def union2(*regions: SDF2) -> SDF2:
    def f(q: Tensor) -> Tensor:
        out = regions[0](q)
        for r in regions[1:]:
            out = torch.maximum(out, r(q))
        return out

    return SDF2(f, torch.stack([r.lo for r in regions]).min(0).values, torch.stack([r.hi for r in regions]).max(0).values)


def subtract2(a: SDF2, *cutters: SDF2) -> SDF2:
    """a minus every cutter (exact where the cutters lie inside a and do not touch its outline)."""

    def f(q: Tensor) -> Tensor:
        out = a(q)
        for c in cutters:
            out = torch.minimum(out, -c(q))
        return out

    return SDF2(f, a.lo, a.hi)


# --- solids from regions --------------------------------------------------------------------------
def _on_unique_rows(fn: Callable[[Tensor], Tensor], q: Tensor) -> Tensor:
    """fn(q) for q [M, 2], evaluated once per distinct row when the rows repeat a lot (an extrusion
    sampled on a grid aligned with its axis sees each (u, v) once per depth sample); same values."""
    m = q.shape[0]
    if m < 8192:
        return fn(q)
    ux, ix = torch.unique(q[:, 0], return_inverse=True)
    if ux.shape[0] * 16 > m:
        return fn(q)
    uy, iy = torch.unique(q[:, 1], return_inverse=True)
    if ux.shape[0] * uy.shape[0] * 4 > m:
        return fn(q)
    key, inv = torch.unique(ix * uy.shape[0] + iy, return_inverse=True)
    rep = torch.empty(key.shape[0], dtype=torch.long).scatter_(0, inv, torch.arange(m))
    return fn(q[rep])[inv]


_PLANE = {"z": (0, 1, 2), "y": (0, 2, 1), "x": (1, 2, 0)}  # axis -> (region u, region v, depth) coords


def extrude(region: SDF2, half_depth: float, axis: str = "z", radius: float = 0.0) -> SDF:
    """The region swept along `axis` over [−half_depth, half_depth]. The region's (u, v) are (x, y) for
    axis "z", (x, z) for "y" and (y, z) for "x". `radius` rounds the rims (the caps' edges); exact for an
    exact region when radius is 0."""
    if axis not in _PLANE:
        raise ValueError(f"axis must be x, y or z, got {axis!r}")
    iu, iv, iw = _PLANE[axis]
    h = float(half_depth)
    r = float(min(max(radius, 0.0), 0.95 * h))

    def f(p: Tensor) -> Tensor:
        d2 = _on_unique_rows(region, p[:, [iu, iv]])
        wx = r - d2
        wy = p[:, iw].abs() - (h - r)
        outside = _length2(wx.clamp(min=0), wy.clamp(min=0))
        inside = torch.maximum(wx, wy).clamp(max=0)
        return r - (outside + inside)

    lo, hi = [0.0] * 3, [0.0] * 3
    lo[iu], lo[iv], lo[iw] = float(region.lo[0]), float(region.lo[1]), -h
    hi[iu], hi[iv], hi[iw] = float(region.hi[0]), float(region.hi[1]), h
    return SDF(f, lo, hi)


def revolve(region: SDF2) -> SDF:
    """The region of the (r, y) plane revolved about the Y axis. Only r ≥ 0 is used: give a region that
    lies in r ≥ 0 or is symmetric about r = 0 (then the solid's field is as exact as the region's)."""
    rmax = float(max(region.hi[0].abs(), region.lo[0].abs()))

    def f(p: Tensor) -> Tensor:
        return region(torch.stack([_length2(p[:, 0], p[:, 2]), p[:, 1]], dim=-1))

    return SDF(f, [-rmax, float(region.lo[1]), -rmax], [rmax, float(region.hi[1]), rmax])


def lathe(profile: Sequence[Sequence[float]]) -> SDF:
    """Solid of revolution about Y of a profile polyline [(r, y), ...] (r ≥ 0). A profile that starts and
    ends on the axis (r = 0) bounds the solid together with the axis; any other profile is closed into a
    loop (a ring-shaped cross-section). Exact distance, no seam along the axis."""
    v = torch.as_tensor(profile, dtype=torch.float32).reshape(-1, 2)
    if v.shape[0] < 3 or bool((v[:, 0] < 0).any()):
        raise ValueError("lathe: the profile needs ≥ 3 points, all with r ≥ 0")
    if float(v[0, 0]) == 0.0 and float(v[-1, 0]) == 0.0:
        a, b = v[:-1], v[1:]  # the closing edge along the axis is never crossed by a +r ray
    else:
        a, b = v, torch.roll(v, -1, dims=0)
    edges = _EdgeSet(a, b)

    def f(p: Tensor) -> Tensor:
        d, inside = edges.query(torch.stack([_length2(p[:, 0], p[:, 2]), p[:, 1]], dim=-1))
        return torch.where(inside, d, -d)

    rmax = float(v[:, 0].max())
    return SDF(f, [-rmax, float(v[:, 1].min()), -rmax], [rmax, float(v[:, 1].max()), rmax])


def prism(n: int, r: float, half_h: float, radius: float = 0.0) -> SDF:
    """Regular n-gon prism about the Y axis: circumradius r, y in [−half_h, half_h] (exact)."""
    if n < 3:
        raise ValueError(f"a prism needs n ≥ 3 sides, got {n}")
    return extrude(polygon2(regular_polygon(n, r)), half_h, axis="y", radius=radius)


def wedge(half: Vec3) -> SDF:
    """Ramp inside the box of half-extents `half`: cross-section in XY the right triangle with its right
    angle at (−hx, −hy), extruded along z (exact)."""
    hx, hy, hz = (float(v) for v in half)
    return extrude(polygon2([(-hx, -hy), (hx, -hy), (-hx, hy)]), hz, axis="z")


# --- tubes ----------------------------------------------------------------------------------------
def _cone_chain_field(p: Tensor, a: Tensor, d: Tensor, L: Tensor, ra: Tensor, sn: Tensor, cs: Tensor) -> Tensor:
    """Positive-inside field of the union of round cones (segment start a, unit direction d, length L,
    start radius ra, side-line sin/cos) at p [m, 3] -> [m]."""
    wx, wy, wz = p[:, 0:1] - a[:, 0], p[:, 1:2] - a[:, 1], p[:, 2:3] - a[:, 2]  # [m, g] each
    u = wx * d[:, 0] + wy * d[:, 1] + wz * d[:, 2]
    ww = wx * wx + wy * wy + wz * wz
    v = (ww - u * u).clamp(min=0.0).sqrt()
    h = u * cs - v * sn
    rb = ra - sn * L
    d_a = ww.sqrt() - ra
    d_b = _length2(u - L, v) - rb
    d_side = u * sn + v * cs - ra
    dist = torch.where(h < 0, d_a, torch.where(h > L * cs, d_b, d_side))
    return -dist.min(dim=1).values


def _cone_field_pairs(px: Tensor, py: Tensor, pz: Tensor, T: Tensor, capsules: bool = False) -> Tensor:
    """Round-cone field for (point, cone) pairs: points (px, py, pz) [P] and the cones' parameter
    columns T [10, P] = (start xyz, unit axis xyz, length, start radius, side sin, side cos) -> [P].
    `capsules`: every cone has one radius (side sin 0), so the capsule formula serves."""
    wx, wy, wz = px - T[0], py - T[1], pz - T[2]
    u = wx * T[3] + wy * T[4] + wz * T[5]
    if capsules:
        h = torch.minimum(u.clamp(min=0.0), T[6])
        dx, dy, dz = wx - h * T[3], wy - h * T[4], wz - h * T[5]
        return T[7] - (dx * dx + dy * dy + dz * dz).sqrt()
    ww = wx * wx + wy * wy + wz * wz
    v = (ww - u * u).clamp(min=0.0).sqrt()
    L, ra, sn, cs = T[6], T[7], T[8], T[9]
    h = u * cs - v * sn
    d_a = ww.sqrt() - ra
    d_b = _length2(u - L, v) - (ra - sn * L)
    d_side = u * sn + v * cs - ra
    return -torch.where(h < 0, d_a, torch.where(h > L * cs, d_b, d_side))


class _ConeCells:
    """Candidate cones per cell of a uniform grid around a union of round cones.

    Each cone k lies in the ball (mid_k, reach_k) and contains the ball (mid_k, inner_k). In a cell of
    centre c and half-diagonal δ, the union's field is at least low(c) − δ with low(c) = max_k inner_k −
    |c − mid_k|, and cone k's field is at most reach_k − |c − mid_k| + δ; a cone that cannot reach low
    anywhere in the cell is never the maximum there, so leaving it out keeps the value exact.
    """

    def __init__(self, mid: Tensor, reach: Tensor, inner: Tensor, lo: Tensor, hi: Tensor, per_axis: int = 48) -> None:
        ext = float((hi - lo).max())
        self.cell = max(ext * 1.7 / per_axis, 1e-3)
        pad = 0.35 * ext + self.cell  # points farther out are evaluated against every cone
        self.lo = lo - pad
        self.n = torch.ceil((hi + pad - self.lo) / self.cell).long().clamp(min=1)
        axes = [self.lo[i] + self.cell * (torch.arange(int(self.n[i])) + 0.5) for i in range(3)]
        centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        slack = self.cell * math.sqrt(3)  # 2 δ
        counts, flat = [], []
        step = max(1, _BLOCK // mid.shape[0])
        for i in range(0, centres.shape[0], step):
            dist = torch.cdist(centres[i:i + step], mid)
            low = (inner - dist).max(dim=1).values
            keep = reach - dist + slack >= low[:, None]
            counts.append(keep.sum(dim=1))
            flat.append(keep.nonzero()[:, 1])
        self.counts = torch.cat(counts)
        self.flat = torch.cat(flat)
        self.offsets = torch.cumsum(self.counts, 0) - self.counts
        self.strides = torch.tensor([int(self.n[1]) * int(self.n[2]), int(self.n[2]), 1])

    def pairs(self, p: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """For p [m, 3]: the points inside the grid [m'], and their (point, cone) pairs [P], [P]."""
        ijk = torch.floor((p - self.lo) / self.cell).long()
        idx = ((ijk >= 0) & (ijk < self.n)).all(dim=1).nonzero().squeeze(1)
        cell = (ijk[idx] * self.strides).sum(dim=1)
        cnt = self.counts[cell]
        pi = torch.repeat_interleave(torch.arange(idx.shape[0]), cnt)
        start = torch.cumsum(cnt, 0) - cnt
        si = self.flat[self.offsets[cell][pi] + torch.arange(pi.shape[0]) - start[pi]]
        return idx, pi, si


def round_cones(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], ra: float | Sequence[float],
                rb: float | Sequence[float] | None = None) -> SDF:
    """Union of round cones [K]: the convex hull of the ball (a_k, ra_k) and the ball (b_k, rb_k) (a
    capsule when the radii agree, a ball when a_k = b_k). Exact for one cone; the union is exact outside
    and a close lower bound inside. Many cones are evaluated through per-cell candidate lists (built
    on first use), which leave the values unchanged."""
    a = torch.as_tensor(a, dtype=torch.float32).reshape(-1, 3).clone()
    b = torch.as_tensor(b, dtype=torch.float32).reshape(-1, 3).clone()
    n = a.shape[0]
    if n < 1 or b.shape[0] != n:
        raise ValueError(f"round_cones: a and b must be [K, 3] alike, got {tuple(a.shape)} and {tuple(b.shape)}")
    ra = torch.as_tensor(ra, dtype=torch.float32).expand(n).clone()
    rb = ra.clone() if rb is None else torch.as_tensor(rb, dtype=torch.float32).expand(n).clone()
    lo = torch.minimum(a - ra[:, None], b - rb[:, None]).min(0).values
    hi = torch.maximum(a + ra[:, None], b + rb[:, None]).max(0).values
    e = b - a
    L = e.norm(dim=-1)
    swallow = L <= (ra - rb).abs() + 1e-9  # the bigger ball contains the other: just that ball
    a = torch.where((swallow & (rb > ra))[:, None], b, a)
    ra = torch.where(swallow, torch.maximum(ra, rb), ra)
    L = torch.where(swallow, torch.zeros_like(L), L)
    d = torch.where(swallow[:, None], torch.tensor([0.0, 1.0, 0.0]), e / L.clamp(min=1e-12)[:, None])
    sn = torch.where(swallow, torch.zeros_like(L), (ra - rb) / L.clamp(min=1e-12))
    cs = (1.0 - sn * sn).clamp(min=0.0).sqrt()
    table = torch.cat([a, d, L[:, None], ra[:, None], sn[:, None], cs[:, None]], dim=1).T.contiguous()  # [10, K]
    mid = a + d * L[:, None] / 2
    inner = ra - sn * L / 2  # the mean radius: that ball about the middle lies in the cone
    reach = L / 2 + torch.maximum(ra, ra - sn * L)
    cells: list[_ConeCells] = []
    capsules = bool((sn == 0).all())

    def direct(p: Tensor) -> Tensor:
        out = torch.full((p.shape[0],), -float("inf"))
        step = max(1, _BLOCK // max(p.shape[0], 1))
        for i in range(0, n, step):
            j = min(i + step, n)
            out = torch.maximum(out, _cone_chain_field(p, a[i:j], d[i:j], L[i:j], ra[i:j], sn[i:j], cs[i:j]))
        return out

    def f(p: Tensor) -> Tensor:
        if n <= 6 or p.shape[0] < 4096:
            return direct(p)
        if not cells:
            cells.append(_ConeCells(mid, reach, inner, lo, hi))
        out = torch.empty(p.shape[0])
        done = torch.zeros(p.shape[0], dtype=torch.bool)
        chunk = 1 << 17
        for s in range(0, p.shape[0], chunk):
            pc = p[s:s + chunk]
            idx, pi, si = cells[0].pairs(pc)
            q = pc[idx]
            val = _cone_field_pairs(q[:, 0][pi], q[:, 1][pi], q[:, 2][pi], table[:, si], capsules)
            out[s + idx] = torch.full((idx.shape[0],), -float("inf")).scatter_reduce(0, pi, val, reduce="amax")
            done[s + idx] = True
        rest = (~done).nonzero().squeeze(1)  # beyond the grid: every cone
        if rest.numel():
            out[rest] = direct(p[rest])
        return out

    return SDF(f, lo, hi)


def tube(points: Sequence[Sequence[float]], radius: float | Sequence[float], closed: bool = False) -> SDF:
    """A tube along the polyline `points` [K, 3] (`closed`: back to the first point): round cones between
    consecutive points, so `radius` may vary per point [K]; a constant radius gives a union of capsules."""
    v = torch.as_tensor(points, dtype=torch.float32).reshape(-1, 3)
    if v.shape[0] < 2:
        raise ValueError("tube: need at least 2 points")
    r = torch.as_tensor(radius, dtype=torch.float32).expand(v.shape[0]).clone()
    if closed:
        return round_cones(v, torch.roll(v, -1, dims=0), r, torch.roll(r, -1, dims=0))
    return round_cones(v[:-1], v[1:], r[:-1], r[1:])


def rods(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], radius: float | Sequence[float]) -> SDF:
    """Union of capsules a_k→b_k [K, 3] of radius [K] (a ball where a_k = b_k)."""
    return round_cones(a, b, radius)


def rotation_y_to(direction: Vec3) -> Tensor:
    """[3, 3] rotation that turns +Y into the unit vector along `direction` (for orienting Y-axis solids)."""
    d = torch.as_tensor(direction, dtype=torch.float32).reshape(3)
    d = d / d.norm().clamp(min=1e-12)
    y = torch.tensor([0.0, 1.0, 0.0])
    c = float(d[1])
    if c < -1 + 1e-7:
        return torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    v = torch.linalg.cross(y, d)
    K = torch.tensor([[0.0, -float(v[2]), float(v[1])], [float(v[2]), 0.0, -float(v[0])], [-float(v[1]), float(v[0]), 0.0]])
    return torch.eye(3) + K + K @ K / (1.0 + c)
