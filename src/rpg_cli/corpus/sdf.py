"""Analytic signed distance primitives and CSG operators, in torch.

Convention (rpg-wide): the SDF is POSITIVE INSIDE, 0 on the surface, negative outside, and close to
metric (exact for sphere, box, rounded box, capsule, cylinder, torus; a good bound for the capped cone,
the ellipsoid and the smooth union). Axes are Y-up. Every node is an `SDF`: call it on points
`[M, 3]` to get values `[M]`; `lo`/`hi` are a conservative axis-aligned box around the solid, used to
place the sampling grid.

CSG with positive-inside values: union = max, intersection = min, subtraction a − b = min(a, −b),
smooth union = smooth max.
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
