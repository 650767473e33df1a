"""Procedural shape categories (CSG trees of `sdf.py` primitives) and the `Shape` they build.

Every category builder takes a `random.Random` and returns a list of coloured parts; parameters AND
structure (number of legs, slats, shelves, handles, fins, wheels; symmetric or not) are drawn from it.
`Shape` normalises the union of the parts into the canonical cube (Y-up, longest bounding-box side
spanning ±0.9999, centred) by scaling the query points, so `Shape.sdf` and `Shape.mesh` agree.
"""

from __future__ import annotations

import contextlib
import math
import random
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from skimage import measure

from rpg_cli.corpus import sdf as S
from rpg_cli.corpus.sdf import SDF

Tensor = torch.Tensor
Part = tuple[SDF, tuple[float, float, float]]

HALF_EXTENT = 0.9999  # the longest bounding-box side spans [-HALF_EXTENT, HALF_EXTENT]
GRID_BOUND = 1.02  # meshes are extracted on [-GRID_BOUND, GRID_BOUND]³

PALETTE = [
    (0.80, 0.32, 0.25), (0.25, 0.50, 0.80), (0.30, 0.70, 0.35), (0.90, 0.75, 0.30), (0.60, 0.40, 0.75),
    (0.55, 0.38, 0.25), (0.85, 0.85, 0.82), (0.35, 0.35, 0.38), (0.20, 0.65, 0.70), (0.90, 0.55, 0.20),
]


# --- grid evaluation ------------------------------------------------------------------------------
@contextlib.contextmanager
def torch_threads(n: int | None):
    """Temporarily set torch's intra-op threads (None: leave as is). Grid SDF evaluation is many
    mid-sized elementwise ops; 1 thread measured ~10× faster than 2 on the shared 2-core machine."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def eval_chunked(fn: Callable[[Tensor], Tensor], pts: Tensor, chunk: int = 262_144) -> Tensor:
    """fn over `pts` [M, 3] in chunks -> [M]."""
    if pts.shape[0] <= chunk:
        return fn(pts)
    return torch.cat([fn(pts[i:i + chunk]) for i in range(0, pts.shape[0], chunk)])


def _axis(lo: float, hi: float, n: int) -> Tensor:
    return torch.linspace(lo, hi, n, dtype=torch.float32)


def _grid_points(xs: Tensor, ys: Tensor, zs: Tensor) -> Tensor:
    return torch.stack(torch.meshgrid(xs, ys, zs, indexing="ij"), dim=-1).reshape(-1, 3)


def sample_grid(fn: Callable[[Tensor], Tensor], lo: Tensor, hi: Tensor, res: int, coarse: int = 4) -> Tensor:
    """SDF on a regular grid `[res+1, res+1, res+1]` spanning the box lo..hi (indexing x, y, z).

    Narrow band: the field is first evaluated on a grid `coarse` times sparser; fine samples whose
    trilinearly upsampled coarse value is farther from 0 than 2 coarse-cell diagonals keep that
    (approximate, correctly signed) value; only the band near the surface is evaluated exactly.
    """
    n = res + 1
    axes = [_axis(float(lo[i]), float(hi[i]), n) for i in range(3)]
    if res % coarse != 0 or res < 4 * coarse:
        return eval_chunked(fn, _grid_points(*axes)).reshape(n, n, n)
    nc = res // coarse + 1
    caxes = [_axis(float(lo[i]), float(hi[i]), nc) for i in range(3)]
    cvals = eval_chunked(fn, _grid_points(*caxes)).reshape(1, 1, nc, nc, nc)
    up = torch.nn.functional.interpolate(cvals, size=(n, n, n), mode="trilinear", align_corners=True)[0, 0]
    step = (hi - lo) / res * coarse
    band = 2.0 * float(step.norm())
    near = up.abs() < band
    idx = near.nonzero()
    if idx.shape[0]:
        pts = torch.stack([axes[d][idx[:, d]] for d in range(3)], dim=-1)
        up[near] = eval_chunked(fn, pts)
    return up


def marching_cubes(vol: Tensor, lo: Tensor, hi: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Zero level set of a positive-inside volume [n, n, n] on the box lo..hi -> (verts [V, 3], faces [F, 3]).

    The volume is padded with an outside layer so the result is closed; faces wind counter-clockwise
    seen from outside (outward normals).
    """
    v = torch.nn.functional.pad(vol[None, None], (1, 1, 1, 1, 1, 1), value=-1.0)[0, 0].numpy()
    n = vol.shape[0]
    spacing = ((hi - lo) / (n - 1)).numpy().astype(np.float64)
    verts, faces, _, _ = measure.marching_cubes(v, level=0.0, spacing=tuple(spacing), allow_degenerate=False)
    faces = faces[:, ::-1]  # skimage winds a positive-inside volume inward
    verts = verts - spacing + lo.numpy()  # undo the pad layer
    return verts.astype(np.float32), faces.astype(np.int64)


# --- the Shape -----------------------------------------------------------------------------------
@dataclass
class Shape:
    """One procedural object. `parts` are coloured solids in raw units; the solid is their union.

    `center` [3] and `scale` map raw → canonical: x_canon = (x_raw − center) · scale.
    """

    category: str
    seed: int
    parts: list[Part]
    center: Tensor = field(default_factory=lambda: torch.zeros(3))
    scale: float = 1.0
    glass_parts: tuple[int, ...] = ()
    """Indices of parts meant to look like glass (a transparent shell); used only by `--appearance`."""

    @property
    def part_colors(self) -> Tensor:
        """[P, 3] RGB in [0, 1], one per part."""
        return torch.tensor([c for _, c in self.parts], dtype=torch.float32)

    def _raw(self, p: Tensor) -> Tensor:
        out = self.parts[0][0](p)
        for s, _ in self.parts[1:]:
            out = torch.maximum(out, s(p))
        return out

    def _canon(self, p: Tensor) -> Tensor:
        """The canonical SDF without chunking: [M, 3] -> [M]."""
        return self._raw(p / self.scale + self.center) * self.scale

    def sdf(self, xyz: Tensor) -> Tensor:
        """[M, 3] canonical points -> [M] signed distance, positive inside, metric in canonical units."""
        xyz = torch.as_tensor(xyz, dtype=torch.float32)
        return eval_chunked(self._canon, xyz)

    def part_id(self, xyz: Tensor) -> Tensor:
        """[M, 3] canonical points -> [M] index of the part whose SDF is largest (the part they are on)."""
        raw = torch.as_tensor(xyz, dtype=torch.float32) / self.scale + self.center
        return torch.stack([s(raw) for s, _ in self.parts], dim=-1).argmax(dim=-1)

    def vertex_colors(self, vertices: Tensor) -> Tensor:
        """[V, 3] canonical points -> [V, 3] RGB in [0, 1] (the colour of their part)."""
        return self.part_colors[self.part_id(vertices)]

    def mesh(self, resolution: int = 128, threads: int | None = 1) -> tuple[Tensor, Tensor]:
        """Watertight marching-cubes mesh on [-1.02, 1.02]³ at `resolution` cells per axis.

        Returns vertices [V, 3] float32 (canonical, Y-up) and faces [F, 3] int64 (outward winding).
        `threads`: torch threads while sampling the grid (see `torch_threads`).
        """
        lo = torch.full((3,), -GRID_BOUND)
        hi = torch.full((3,), GRID_BOUND)
        with torch_threads(threads):
            vol = sample_grid(self._canon, lo, hi, resolution)
        v, f = marching_cubes(vol, lo, hi)
        return torch.from_numpy(v), torch.from_numpy(f)

    def sample_surface(self, n: int, seed: int = 0, resolution: int = 128) -> tuple[Tensor, Tensor]:
        """Area-uniform samples of the mesh: points [n, 3] and outward unit normals [n, 3]."""
        v, f = self.mesh(resolution)
        return sample_mesh_surface(v, f, n, seed)


def sample_mesh_surface(vertices: Tensor, faces: Tensor, n: int, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Area-uniform surface samples of a triangle mesh [V, 3], [F, 3] -> points [n, 3], unit face normals [n, 3]."""
    g = torch.Generator().manual_seed(int(seed))
    tri = vertices[faces]  # [F, 3, 3]
    cross = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = cross.norm(dim=-1)
    cdf = torch.cumsum(area.double(), 0)
    r = torch.rand(n, generator=g, dtype=torch.float64) * cdf[-1]
    fi = torch.searchsorted(cdf, r).clamp(max=faces.shape[0] - 1)
    a, b = torch.rand(n, generator=g), torch.rand(n, generator=g)
    flip = a + b > 1
    a, b = torch.where(flip, 1 - a, a), torch.where(flip, 1 - b, b)
    t = tri[fi]
    pts = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
    nrm = cross[fi] / area[fi].clamp(min=1e-20)[:, None]
    return pts, nrm


def build_shape(category: str, seed: int, parts: list[Part], bounds_resolution: int = 64,
                glass_parts: tuple[int, ...] = ()) -> Shape:
    """Normalise `parts` into the canonical cube: the marching-cubes bounding box of the raw solid at
    `bounds_resolution` is centred and its longest side scaled to 2·HALF_EXTENT."""
    shape = Shape(category, seed, parts, glass_parts=tuple(glass_parts))
    lo = torch.stack([s.lo for s, _ in parts]).min(0).values
    hi = torch.stack([s.hi for s, _ in parts]).max(0).values
    pad = (hi - lo).max() * 0.02
    lo, hi = lo - pad, hi + pad
    side = float((hi - lo).max())  # cubic cells keep the bounds estimate equally accurate on each axis
    mid = (lo + hi) / 2
    lo, hi = mid - side / 2, mid + side / 2
    with torch_threads(1):
        vol = sample_grid(shape._raw, lo, hi, bounds_resolution)
    v, _ = marching_cubes(vol, lo, hi)
    vmin, vmax = torch.from_numpy(v.min(0)), torch.from_numpy(v.max(0))
    shape.center = (vmin + vmax) / 2
    shape.scale = 2.0 * HALF_EXTENT / float((vmax - vmin).max())
    return shape


# --- category builders ----------------------------------------------------------------------------
class _P:
    """Parameter helper around `random.Random` with a per-shape palette."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng
        self.colors = rng.sample(PALETTE, 4)
        self.glass: list[int] = []  # builders append the indices of glass-like parts (appearance only)

    def u(self, a: float, b: float) -> float:
        return self.rng.uniform(a, b)

    def i(self, a: int, b: int) -> int:
        return self.rng.randint(a, b)

    def p(self, prob: float) -> bool:
        return self.rng.random() < prob

    def c(self, k: int) -> tuple[float, float, float]:
        return self.colors[k % len(self.colors)]


def _leg_positions(n: int, hx: float, hz: float) -> list[tuple[float, float]]:
    """n legs: 3 on a triangle, 4 at the corners, 6 along the long sides."""
    if n == 3:
        return [(0.0, hz), (-hx, -hz), (hx, -hz)]
    if n == 4:
        return [(sx * hx, sz * hz) for sx in (-1, 1) for sz in (-1, 1)]
    return [(sx * hx, z) for sx in (-1, 1) for z in (-hz, 0.0, hz)]


def chair(P: _P) -> list[Part]:
    w, d, t = P.u(0.4, 0.6), P.u(0.4, 0.6), P.u(0.04, 0.07)
    hs = P.u(0.4, 0.55)
    parts: list[Part] = [(S.rounded_box([w / 2, t / 2, d / 2], P.u(0.0, 0.02)).translate([0, hs, 0]), P.c(0))]
    if P.p(0.25):  # swivel: post + star base
        parts.append((S.cylinder(0.035, hs / 2).translate([0, hs / 2, 0]), P.c(1)))
        for k in range(P.i(4, 6)):
            a = 2 * math.pi * k / 5 + 0.3
            parts.append((S.capsule([0, 0.04, 0], [0.3 * math.cos(a), 0.03, 0.3 * math.sin(a)], 0.03), P.c(1)))
    else:
        lr = P.u(0.025, 0.04)
        for x, z in _leg_positions(4, w / 2 - lr, d / 2 - lr):
            leg = S.cylinder(lr, hs / 2) if P.rng.random() < 0.5 else S.box([lr, hs / 2, lr])
            parts.append((leg.translate([x, hs / 2, z]), P.c(1)))
    hb = P.u(0.35, 0.6)
    zb = -d / 2 + 0.025
    style = P.i(0, 2)
    if style == 0:
        parts.append((S.box([w / 2, hb / 2, 0.025]).translate([0, hs + hb / 2, zb]).rotate("x", -P.u(0, 0.15)), P.c(2)))
    else:
        n = P.i(2, 5)
        parts.append((S.box([w / 2, 0.035, 0.03]).translate([0, hs + hb, zb]), P.c(2)))
        for k in range(n):
            if style == 1:  # vertical slats
                x = -w / 2 + 0.03 + (w - 0.06) * k / max(n - 1, 1)
                parts.append((S.box([0.025, hb / 2, 0.02]).translate([x, hs + hb / 2, zb]), P.c(2)))
            else:  # horizontal rails on two posts
                y = hs + 0.1 + (hb - 0.15) * k / max(n - 1, 1)
                parts.append((S.box([w / 2, 0.025, 0.02]).translate([0, y, zb]), P.c(2)))
        if style == 2:
            for sx in (-1, 1):
                parts.append((S.box([0.03, hb / 2, 0.03]).translate([sx * (w / 2 - 0.03), hs + hb / 2, zb]), P.c(2)))
    arms = P.i(0, 2) if P.p(0.5) else 0
    for sx in ([-1, 1] if arms == 2 else [1] if arms == 1 else []):
        parts.append((S.box([0.03, 0.02, d / 2]).translate([sx * w / 2, hs + 0.22, 0]), P.c(3)))
        parts.append((S.box([0.02, 0.11, 0.02]).translate([sx * w / 2, hs + 0.11, d / 2 - 0.05]), P.c(3)))
    return parts


def stool(P: _P) -> list[Part]:
    h, r = P.u(0.45, 0.8), P.u(0.15, 0.25)
    round_seat = P.p(0.6)
    seat = S.cylinder(r, 0.03) if round_seat else S.rounded_box([r, 0.03, r], 0.015)
    parts: list[Part] = [(seat.translate([0, h, 0]), P.c(0))]
    n = P.i(3, 4)
    splay = P.u(0.0, 0.15)
    for k in range(n):
        a = 2 * math.pi * k / n + math.pi / 4
        top = [0.7 * r * math.cos(a), h, 0.7 * r * math.sin(a)]
        bot = [(0.7 * r + splay) * math.cos(a), 0.02, (0.7 * r + splay) * math.sin(a)]
        parts.append((S.capsule(top, bot, P.u(0.02, 0.03)), P.c(1)))
    if P.p(0.5):
        parts.append((S.torus(0.7 * r + splay * 0.6, 0.015).translate([0, h * 0.35, 0]), P.c(2)))
    return parts


def table(P: _P) -> list[Part]:
    w, d, h, t = P.u(0.8, 1.6), P.u(0.5, 1.0), P.u(0.5, 0.8), P.u(0.03, 0.06)
    round_top = P.p(0.3)
    top = S.cylinder(d / 2, t / 2) if round_top else S.rounded_box([w / 2, t / 2, d / 2], 0.01)
    parts: list[Part] = [(top.translate([0, h, 0]), P.c(0))]
    base = P.i(0, 2) if not round_top else P.i(0, 1)
    if base == 0:  # legs
        n = 3 if round_top and P.p(0.5) else 4
        hx, hz = (d / 2 * 0.6, d / 2 * 0.6) if round_top else (w / 2 - 0.05, d / 2 - 0.05)
        for x, z in _leg_positions(n, hx, hz):
            parts.append((S.box([0.03, h / 2, 0.03]).translate([x, h / 2, z]), P.c(1)))
    elif base == 1:  # pedestal
        parts.append((S.cylinder(0.05, h / 2).translate([0, h / 2, 0]), P.c(1)))
        parts.append((S.cone(P.u(0.2, 0.35), 0.06, 0.04).translate([0, 0.04, 0]), P.c(1)))
    else:  # two panel ends
        for sx in (-1, 1):
            parts.append((S.box([0.03, h / 2, d / 2 - 0.05]).translate([sx * (w / 2 - 0.1), h / 2, 0]), P.c(1)))
    if not round_top and base != 1 and P.p(0.4):
        parts.append((S.box([w / 2 - 0.06, 0.015, d / 2 - 0.06]).translate([0, h * P.u(0.15, 0.4), 0]), P.c(2)))
    return parts


def bench(P: _P) -> list[Part]:
    w, d, h = P.u(1.0, 1.8), P.u(0.3, 0.45), P.u(0.4, 0.5)
    n = min(P.i(1, 5), int((d + 0.05) / (0.07 + 0.05)))  # slats at least 0.07 wide
    gap = 0.05 if n > 1 else 0.0
    sw = (d - gap * (n - 1)) / n
    parts: list[Part] = []
    for k in range(n):
        z = -d / 2 + sw / 2 + k * (sw + gap)
        parts.append((S.box([w / 2, 0.03, sw / 2]).translate([0, h, z]), P.c(0)))
    if P.p(0.5):
        for sx in (-1, 1):
            parts.append((S.box([0.035, h / 2, d / 2]).translate([sx * (w / 2 - 0.08), h / 2, 0]), P.c(1)))
    else:
        nl = P.i(2, 3)  # legs per long side
        for k in range(nl):
            x = -(w / 2 - 0.08) + (w - 0.16) * k / (nl - 1)
            for sz in (-1, 1):
                parts.append((S.box([0.03, h / 2, 0.03]).translate([x, h / 2, sz * (d / 2 - 0.04)]), P.c(1)))
    if P.p(0.4):
        hb = P.u(0.25, 0.4)
        parts.append((S.box([w / 2, hb / 2, 0.035]).translate([0, h + 0.05 + hb / 2, -d / 2]), P.c(2)))
        for sx in (-1, 1):
            parts.append((S.box([0.03, (hb + 0.05) / 2, 0.03]).translate([sx * (w / 2 - 0.08), h + (hb + 0.05) / 2, -d / 2]), P.c(2)))
    return parts


def shelf(P: _P) -> list[Part]:
    w, h, d, t = P.u(0.5, 1.2), P.u(0.6, 1.8), P.u(0.25, 0.4), P.u(0.02, 0.035)
    parts: list[Part] = [
        (S.box([t, h / 2, d / 2]).translate([sx * (w / 2 - t), h / 2, 0]), P.c(0)) for sx in (-1, 1)
    ]
    n = P.i(2, 6)
    for k in range(n):
        y = t + (h - 2 * t) * k / (n - 1)
        parts.append((S.box([w / 2, t, d / 2]).translate([0, y, 0]), P.c(1)))
    if P.p(0.6):
        parts.append((S.box([w / 2, h / 2, t]).translate([0, h / 2, -d / 2 + t]), P.c(2)))
    if P.p(0.4):  # asymmetric divider in one compartment
        k = P.i(0, n - 2)
        y0, y1 = t + (h - 2 * t) * k / (n - 1), t + (h - 2 * t) * (k + 1) / (n - 1)
        x = P.u(-w / 4, w / 4)
        parts.append((S.box([t, (y1 - y0) / 2, d / 2]).translate([x, (y0 + y1) / 2, 0]), P.c(3)))
    return parts


def _handle(R: float, r: float, x: float, y: float, side: float) -> SDF:
    """Half torus in the XY plane sticking out along ±x, attached at x."""
    ring = S.torus(R, r).rotate("x", math.pi / 2)  # ring now in the XY plane
    half = S.box([R + r, R + r, r * 1.5]).translate([side * (R + r), 0, 0])
    return S.intersection(ring, half).translate([x, y, 0])


def mug(P: _P) -> list[Part]:
    r, h, wall = P.u(0.3, 0.45), P.u(0.6, 1.1), P.u(0.04, 0.07)
    body = S.cylinder(r, h / 2).translate([0, h / 2, 0])
    if P.p(0.3):
        body = S.cone(r * P.u(0.7, 0.9), r, h / 2).translate([0, h / 2, 0])
    inner = S.cylinder(r - wall, h / 2).translate([0, h / 2 + wall, 0])
    parts: list[Part] = [(S.subtract(body, inner), P.c(0))]
    nh = P.i(0, 2) if P.p(0.3) else 1
    hr = P.u(0.15, 0.25) * h
    for side in ([1.0] if nh == 1 else [-1.0, 1.0] if nh == 2 else []):
        parts.append((_handle(hr, P.u(0.03, 0.05), side * (r - 0.02), h * P.u(0.45, 0.6), side), P.c(1)))
    return parts


def bowl(P: _P) -> list[Part]:
    R, t = P.u(0.5, 0.7), P.u(0.04, 0.07)
    flat = P.u(0.3, 1.0)
    shell = S.subtract(S.ellipsoid([R, R * flat, R]), S.ellipsoid([R - t, R * flat - t, R - t]))
    cut = S.box([R + 0.1, R, R + 0.1]).translate([0, -R * P.u(0.0, 0.2), 0])  # keep the lower part
    parts: list[Part] = [(S.intersection(shell, cut), P.c(0))]
    if P.p(0.6):
        parts.append((S.cylinder(R * P.u(0.3, 0.5), 0.04).translate([0, -R * flat + 0.03, 0]), P.c(1)))
    if P.p(0.3):
        parts.append((S.torus(R - t / 2, t * 0.8).translate([0, -R * 0.0, 0]), P.c(2)))
    return parts


def vase(P: _P) -> list[Part]:
    n = P.i(2, 4)
    y = 0.0
    solid: SDF | None = None
    for _ in range(n):
        hh = P.u(0.2, 0.45)
        rx = P.u(0.15, 0.45)
        seg = (S.ellipsoid([rx, hh, rx]) if P.p(0.5) else S.cone(rx, P.u(0.1, 0.4), hh)).translate([0, y + hh, 0])
        solid = seg if solid is None else S.smooth_union(solid, seg, 0.08)
        y += hh * 1.6
    neck_r = P.u(0.08, 0.15)
    neck = S.cylinder(neck_r, 0.12).translate([0, y + 0.05, 0])
    solid = S.smooth_union(solid, neck, 0.05)
    solid = S.subtract(solid, S.cylinder(neck_r - 0.035, 0.2).translate([0, y + 0.12, 0]))
    solid = S.intersection(solid, S.box([2, (y + 0.17) / 2, 2]).translate([0, (y + 0.17) / 2 + 0.02, 0]))
    parts: list[Part] = [(solid, P.c(0))]
    if P.p(0.35):
        for side in (-1.0, 1.0):
            parts.append((_handle(0.12, 0.025, side * (neck_r + 0.02), y - 0.05, side), P.c(1)))
    return parts


def bottle(P: _P) -> list[Part]:
    r, h = P.u(0.15, 0.3), P.u(0.5, 0.9)
    square = P.p(0.3)
    body = S.rounded_box([r, h / 2, r], 0.05) if square else S.cylinder(r, h / 2)
    sh = P.u(0.08, 0.2)
    nr = P.u(0.05, 0.09)
    nh = P.u(0.08, 0.2)
    parts: list[Part] = [
        (body.translate([0, h / 2, 0]), P.c(0)),
        (S.cone(r * 0.98, nr, sh / 2).translate([0, h + sh / 2, 0]), P.c(0)),
        (S.cylinder(nr, nh / 2).translate([0, h + sh + nh / 2, 0]), P.c(0)),
        (S.cylinder(nr * 1.2, 0.04).translate([0, h + sh + nh + 0.03, 0]), P.c(1)),
    ]
    if P.p(0.4):
        parts.append((S.cylinder(r * 1.02, h * 0.15).translate([0, h * 0.5, 0]), P.c(2)))
    return parts


def lamp(P: _P) -> list[Part]:
    br = P.u(0.15, 0.3)
    parts: list[Part] = [(S.cylinder(br, 0.03).translate([0, 0.03, 0]), P.c(0))]
    h = P.u(0.6, 1.2)
    if P.p(0.5):  # straight pole, shade on top
        parts.append((S.cylinder(0.02, h / 2).translate([0, h / 2, 0]), P.c(1)))
        top = [0.0, h, 0.0]
    else:  # two-segment arm with joints
        a = P.u(0.2, 0.6)
        mid = [0.0, h * 0.6, 0.0]
        top = [h * 0.5 * math.sin(a), h * 0.6 + h * 0.4 * math.cos(a), 0.0]
        parts.append((S.capsule([0, 0, 0], mid, 0.022), P.c(1)))
        parts.append((S.capsule(mid, top, 0.02), P.c(1)))
        parts.append((S.sphere(0.04).translate(mid), P.c(2)))
    sr, sh = P.u(0.15, 0.3), P.u(0.12, 0.25)
    outer = S.cone(sr, sr * P.u(0.4, 0.8), sh / 2)
    inner = S.cone(sr - 0.025, sr * 0.6 - 0.025, sh / 2 + 0.01).translate([0, -0.02, 0])
    shade = S.subtract(outer, inner).translate([top[0], top[1] - sh * 0.3, top[2]])
    parts.append((shade, P.c(3)))
    return parts


def rocket(P: _P) -> list[Part]:
    r, h = P.u(0.1, 0.18), P.u(0.8, 1.4)
    parts: list[Part] = [
        (S.cylinder(r, h / 2).translate([0, h / 2, 0]), P.c(0)),
        (S.cone(r, 0.02, 0.2).translate([0, h + 0.2, 0]), P.c(1)),
    ]
    nf = P.i(3, 6)
    fh, fw = P.u(0.15, 0.3), P.u(0.1, 0.2)
    for k in range(nf):
        fin = S.box([fw / 2, fh / 2, 0.012]).rotate("z", 0.3).translate([r + fw / 2 - 0.02, fh / 2, 0])
        parts.append((fin.rotate("y", 2 * math.pi * k / nf), P.c(2)))
    nb = P.rng.choice([0, 0, 2, 4])
    for k in range(nb):
        a = 2 * math.pi * k / nb + math.pi / nf
        pos = [(r + 0.06) * math.cos(a), h * 0.2, (r + 0.06) * math.sin(a)]
        parts.append((S.cylinder(0.05, h * 0.2).translate(pos), P.c(3)))
        parts.append((S.cone(0.05, 0.015, 0.06).translate([pos[0], h * 0.4 + 0.06, pos[2]]), P.c(3)))
    return parts


def car(P: _P) -> list[Part]:
    L, W, H = P.u(1.2, 2.0), P.u(0.6, 0.9), P.u(0.25, 0.4)
    wr = P.u(0.12, 0.2)
    parts: list[Part] = [(S.rounded_box([W / 2, H / 2, L / 2], 0.06).translate([0, wr + H / 2, 0]), P.c(0))]
    cl = L * P.u(0.35, 0.6)
    parts.append((S.rounded_box([W / 2 - 0.05, P.u(0.12, 0.22), cl / 2], 0.05).translate([0, wr + H + 0.08, -P.u(0, 0.2) * L]), P.c(1)))
    axles = [L / 2 - wr - 0.05, -(L / 2 - wr - 0.05)]
    if P.p(0.25):
        axles.append(-(L / 2 - wr - 0.05) + 2.2 * wr)
    for z in axles:
        for sx in (-1, 1):
            wheel = S.cylinder(wr, 0.06).rotate("z", math.pi / 2).translate([sx * (W / 2 - 0.02), wr, z])
            parts.append((wheel, P.c(3)))
    if P.p(0.35):  # spoiler
        parts.append((S.box([W / 2, 0.015, 0.08]).translate([0, wr + H + 0.12, -L / 2 + 0.08]), P.c(2)))
        for sx in (-1, 1):
            parts.append((S.box([0.02, 0.06, 0.03]).translate([sx * W * 0.3, wr + H + 0.06, -L / 2 + 0.08]), P.c(2)))
    return parts


def airplane(P: _P) -> list[Part]:
    L, r = P.u(1.2, 2.0), P.u(0.07, 0.13)
    parts: list[Part] = [(S.capsule([0, 0, -L / 2], [0, 0, L / 2], r), P.c(0))]
    span, chord = P.u(0.8, 1.6), P.u(0.15, 0.3)
    sweep = P.u(0.0, 0.5)
    wz = P.u(-0.1, 0.15) * L
    for sx in (-1, 1):
        wing = S.box([span / 4, 0.015, chord / 2]).rotate("y", sx * sweep).translate([sx * span / 4, 0, wz])
        parts.append((wing, P.c(1)))
    parts.append((S.box([0.015, P.u(0.12, 0.25), 0.1]).translate([0, r + 0.1, -L / 2 + 0.08]), P.c(2)))
    for sx in (-1, 1):
        parts.append((S.box([P.u(0.12, 0.25), 0.012, 0.06]).translate([sx * 0.15, 0, -L / 2 + 0.08]), P.c(2)))
    ne = P.rng.choice([0, 2, 2, 4])
    for k in range(ne):
        sx = -1 if k % 2 == 0 else 1
        x = sx * span * (0.18 if k < 2 else 0.36)
        parts.append((S.cylinder(0.05, 0.1).rotate("x", math.pi / 2).translate([x, -0.07, wz + 0.05]), P.c(3)))
    return parts


def sofa(P: _P) -> list[Part]:
    w, d, hs = P.u(1.2, 2.2), P.u(0.6, 0.9), P.u(0.2, 0.3)
    parts: list[Part] = [(S.rounded_box([w / 2, hs / 2, d / 2], 0.03).translate([0, 0.08 + hs / 2, 0]), P.c(0))]
    hb = P.u(0.3, 0.5)
    parts.append((S.rounded_box([w / 2, hb / 2, 0.08], 0.04).translate([0, 0.08 + hs + hb / 2 - 0.05, -d / 2 + 0.08]), P.c(0)))
    arms = P.rng.choice([0, 1, 2, 2])
    for sx in ([-1, 1] if arms == 2 else [1] if arms == 1 else []):
        parts.append((S.rounded_box([0.08, (hs + 0.2) / 2, d / 2], 0.04).translate([sx * (w / 2 - 0.08), 0.08 + (hs + 0.2) / 2, 0]), P.c(1)))
    n = P.i(1, 4)
    inner = w - 0.32 if arms else w - 0.04
    cw = inner / n
    for k in range(n):
        x = -inner / 2 + cw * (k + 0.5)
        parts.append((S.rounded_box([cw / 2 - 0.01, 0.05, d / 2 - 0.1], 0.04).translate([x, 0.08 + hs + 0.04, 0.05]), P.c(2)))
    for x, z in _leg_positions(4, w / 2 - 0.06, d / 2 - 0.06):
        parts.append((S.cylinder(0.03, 0.045).translate([x, 0.045, z]), P.c(3)))
    return parts


#: The 14 original categories (rpg-tiny v1 was trained on these; their shapes never change).
BUILDERS: dict[str, Callable[[_P], list[Part]]] = {
    "chair": chair, "stool": stool, "table": table, "bench": bench, "shelf": shelf, "mug": mug,
    "bowl": bowl, "vase": vase, "bottle": bottle, "lamp": lamp, "rocket": rocket, "car": car,
    "airplane": airplane, "sofa": sofa,
}

LEGACY_CATEGORIES: tuple[str, ...] = tuple(BUILDERS)
