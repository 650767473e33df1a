"""Shape families: assemblies of other families (see `registry.py`), so the world has no closed list of kinds.

- `assembly_union`: 2–8 components, each a shape of a family drawn from `POOL`, scaled, rotated and
  placed against the ones before it (touching or overlapping), unioned.
- `assembly_mixed`: 2–6 components joined by union, smooth union (a fillet between the new component
  and everything before it) or difference (the component is cut from everything before it).
- `glass_shell`: a shape of any `POOL` family inside a closed, thin, transparent-looking shell
  (sphere, box, cylinder or a dome on a base), like a snow globe or a bell jar; the shell's part index
  goes to `P.glass`.

Each component is built by its family's builder with its own `random.Random`, seeded from the parent
rng, so a component is a full shape of its family. Components are sized relative to the whole, and a
shrunk component is dilated (its field raised by a small offset) so its thin features stay ≥ 0.03 thick
in the final canonical cube.

`POOL` lists the families components are drawn from explicitly, in a frozen order: adding a family to
the registry changes no assembly. Appending to `POOL` changes every assembly drawn after the change
(draws index into it); once a world version is shipped, add new families through a new assembly family
with its own pool instead.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Callable, Sequence

import torch

from rpg_cli.corpus import sdf as S
from rpg_cli.corpus.sdf import SDF
from rpg_cli.corpus.shapes import Part, _P, eval_chunked

Tensor = torch.Tensor

#: Families components are drawn from, in a frozen order (no assembly family: no recursion).
POOL: tuple[str, ...] = (
    # legacy
    "chair", "stool", "table", "bench", "shelf", "mug", "bowl", "vase", "bottle", "lamp", "rocket", "car",
    "airplane", "sofa",
    # solids
    "box", "ellipsoid", "cylinder", "cone", "capsule", "torus", "prism", "wedge",
    # thin
    "plate", "folded_plate", "curved_plate", "dome", "framed_panel", "perforated_sheet", "pole", "wireframe",
    "tripod", "lattice",
    # sweeps
    "revolved", "spring", "knot", "pipe", "letters", "gear", "logo", "outline",
    # organic
    "fish", "whale", "quadruped", "bird", "insect", "snake", "figure", "plush", "plant", "tree", "fruit",
    "mushroom",
)

MIN_THICK = 0.03  # canonical thickness every family is designed to keep; shrunk components are dilated to it
BOX_RES = 32  # grid cells per axis when measuring a component's tight box


# --- components -----------------------------------------------------------------------------------
def _corners(lo: Tensor, hi: Tensor) -> Tensor:
    sel = torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=torch.bool)
    return torch.where(sel, hi, lo)


def _union_field(parts: Sequence[Part]) -> Callable[[Tensor], Tensor]:
    def f(p: Tensor) -> Tensor:
        out = parts[0][0](p)
        for s, _ in parts[1:]:
            out = torch.maximum(out, s(p))
        return out

    return f


def _grid(lo: Tensor, hi: Tensor, n: int) -> Tensor:
    axes = [torch.linspace(float(lo[i]), float(hi[i]), n) for i in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)


def tight_box(parts: Sequence[Part], res: int = BOX_RES) -> tuple[Tensor, Tensor, float]:
    """Box around the solid (the union of `parts`) and the grid cell it was measured with: from the
    field on a `res`³ grid over the parts' conservative box, the grid points within about a cell of the
    surface (field > −0.9 cell), so thin features are not missed. Accurate to about a cell; falls back
    to the conservative box."""
    lo = torch.stack([s.lo for s, _ in parts]).min(0).values
    hi = torch.stack([s.hi for s, _ in parts]).max(0).values
    pts = _grid(lo, hi, res + 1)
    cell = float(((hi - lo) / res).max())
    keep = eval_chunked(_union_field(parts), pts) > -0.9 * cell
    if not bool(keep.any()):
        return lo, hi, cell
    near = pts[keep]
    return near.min(0).values, near.max(0).values, cell


@dataclass
class Component:
    """One shape of `family` placed in the assembly: world = R·(raw − center)·s + t, s = size / longest.

    `op`: how it joins the components before it ("union", "smooth" with blend radius `k`, or "cut").
    `dilate`: world-units offset added to its field (thin features of a shrunk component)."""

    family: str
    parts: list[Part]
    glass: tuple[int, ...]
    center: Tensor  # raw tight-box centre [3]
    half: Tensor  # raw tight-box half extents [3]
    R: Tensor
    t: Tensor
    size: float
    cell: float = 0.0  # raw grid cell the tight box was measured with (its accuracy)
    op: str = "union"
    k: float = 0.0
    dilate: float = 0.0

    @property
    def s(self) -> float:
        return self.size / (2.0 * float(self.half.max()))

    def raw(self, p: Tensor) -> Tensor:
        """World points [M, 3] -> the component's raw frame."""
        return ((p - self.t) @ self.R) / self.s + self.center

    def part_fields(self, p: Tensor, margin: float | None = None) -> list[Tensor]:
        """World-units fields of every part at world points p. With a `margin` (world units), a part is
        evaluated only where its raw box is nearer than that (and clamped below at −margin there);
        farther away its value is the dilation minus the scaled distance to its box (see `_Assembly`)."""
        q = self.raw(p)
        s, dil = self.s, self.dilate
        if margin is None or len(self.parts) < 3:
            return [f(q) * s + dil for f, _ in self.parts]
        out = []
        for f, _ in self.parts:
            d = ((f.lo - q).clamp(min=0) + (q - f.hi).clamp(min=0)).norm(dim=-1)
            g = dil - s * d
            near = g > -margin
            if bool(near.all()):
                out.append((f(q) * s + dil).clamp(min=-margin))
                continue
            idx = near.nonzero().squeeze(1)
            if idx.numel():
                g[idx] = (f(q[idx]) * s + dil).clamp(min=-margin)
            out.append(g)
        return out

    def field(self, p: Tensor) -> Tensor:
        return torch.stack(self.part_fields(p)).max(0).values

    def world_box(self, lo: Tensor | None = None, hi: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """World box of the raw box lo..hi (default: the tight box), grown by the dilation."""
        if lo is None:
            lo, hi = self.center - self.half, self.center + self.half
        c = (_corners(lo, hi) - self.center) * self.s @ self.R.T + self.t
        return c.min(0).values - self.dilate, c.max(0).values + self.dilate


def make_component(P: _P, family: str) -> Component:
    """A shape of `family` from its builder, with its own rng drawn from P's; placed at the origin, size 2."""
    from rpg_cli.corpus.registry import BUILDERS

    if family not in BUILDERS:
        raise RuntimeError(f"assembly pool names {family!r}, which is not a registered family")
    sub = _P(random.Random(P.rng.getrandbits(64)))
    parts = BUILDERS[family](sub)
    lo, hi, cell = tight_box(parts)
    return Component(family, parts, tuple(sub.glass), (lo + hi) / 2, ((hi - lo) / 2).clamp(min=1e-3),
                     torch.eye(3), torch.zeros(3), 2.0, cell)


def random_rotation(P: _P) -> Tensor:
    """Upright with a random yaw (60 %), lying on a side (25 %) or any orientation (15 %)."""
    yaw = S.rotation_matrix("y", P.u(0.0, 2 * math.pi))
    r = P.rng.random()
    if r < 0.6:
        return yaw
    if r < 0.85:
        tip = S.rotation_matrix(P.rng.choice(["x", "z"]), P.rng.choice([-1, 1]) * math.pi / 2)
        return yaw @ tip
    u1, u2, u3 = P.rng.random(), P.u(0, 2 * math.pi), P.u(0, 2 * math.pi)  # uniform unit quaternion
    a, b = math.sqrt(1 - u1), math.sqrt(u1)
    x, y, z, w = a * math.sin(u2), a * math.cos(u2), b * math.sin(u3), b * math.cos(u3)
    return torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]], dtype=torch.float32)


def _box_of(comps: Sequence[Component]) -> tuple[Tensor, Tensor]:
    boxes = [c.world_box() for c in comps]
    return torch.stack([b[0] for b in boxes]).min(0).values, torch.stack([b[1] for b in boxes]).max(0).values


def _field_of(comps: Sequence[Component]) -> Callable[[Tensor], Tensor]:
    """Union of the components (ignoring cuts and blends): for placement checks."""
    return lambda p: torch.stack([c.field(p) for c in comps if c.op != "cut"]).max(0).values


def _contact(comps: Sequence[Component], new: Component, n: int = 16) -> tuple[bool, float]:
    """(touches, removed): whether `new` touches or overlaps the union of `comps` (field within half a
    cell on an n³ grid over the two boxes' overlap), and the fraction of the union's volume inside
    `new` (on an n³ grid over the union's box)."""
    lo_a, hi_a = _box_of([c for c in comps if c.op != "cut"])
    lo_b, hi_b = new.world_box()
    lo, hi = torch.maximum(lo_a, lo_b), torch.minimum(hi_a, hi_b)
    if bool((hi <= lo).any()):
        return False, 0.0
    fa, fb = _field_of(comps), new.field
    pts = _grid(lo, hi, n)
    cell = float(((hi - lo) / (n - 1)).max())
    touches = bool((torch.minimum(fa(pts), fb(pts)) > -0.5 * cell).any())
    pts = _grid(lo_a, hi_a, n)
    inside = fa(pts) > 0
    removed = float((inside & (fb(pts) > 0)).sum()) / max(1, int(inside.sum()))
    return touches, removed


def _support(c: Component, d: Tensor) -> float:
    """Half-extent of the component's world box along the unit direction d."""
    lo, hi = c.world_box()
    return float(((hi - lo) / 2 * d.abs()).sum())


def _centre(box: tuple[Tensor, Tensor]) -> Tensor:
    return (box[0] + box[1]) / 2


def place(P: _P, comps: list[Component], new: Component, op: str, cut_range: tuple[float, float] = (0.03, 0.5),
          tries: int = 6) -> str:
    """Move `new` against a random earlier component: along a random direction (upwards, sideways or
    below), its box overlapping the anchor's box by a random fraction; then step it towards the anchor
    until it touches the solid (a cut: until it removes a fraction of the volume within `cut_range`,
    shrinking it if it removes too much). Returns the op actually used: a cut that never fits becomes
    a union. (A component's world box is centred on its `t`.)"""
    anchor = P.rng.choice([c for c in comps if c.op != "cut"])
    ac = _centre(anchor.world_box())
    az = P.u(0, 2 * math.pi)
    el = P.rng.choice([P.u(0.9, 1.5), P.u(-0.3, 0.5), P.u(-0.3, 0.5), P.u(-1.3, -0.7)])
    d = torch.tensor([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])
    ov = P.u(0.3, 0.8) if op == "cut" else P.u(0.15, 0.6)
    new.t = ac + d * (_support(anchor, d) + _support(new, d) * (1 - 2 * ov))
    for _ in range(tries):
        touches, removed = _contact(comps, new)
        if op != "cut" and touches:
            return op
        if op == "cut" and cut_range[0] <= removed <= cut_range[1]:
            return op
        if op == "cut" and removed > cut_range[1]:
            new.size *= 0.75
        else:
            new.t = new.t + (ac - new.t) * 0.3
    return "union" if op == "cut" else op


# --- evaluation -----------------------------------------------------------------------------------
class _Assembly:
    """Evaluates every component's parts once per query tensor and applies the ops in order.

    `values(p)` [P, M] are the final fields of the kept parts (a cut component's own parts are not
    kept); their max is the assembly's solid. A smooth union adds the same fillet term
    smax(a, b) − max(a, b) to every part, so the parts' max is the smooth union and each part keeps its
    colour. The last query is cached (by tensor identity and version: an in-place change is seen), as
    `Shape` asks every part in turn about the same points; the cache holds [P, M] values until the next
    query.

    A component is evaluated only at the points within `margin` of its box B; there each part's field
    is clamped below at −margin, and farther away it is −dist(p, B). That leaves the field exact within
    `margin` of every surface, continuous, and a bound (correct sign, smaller magnitude) farther out.
    The margin also covers the blend radii and the error of the tight boxes."""

    def __init__(self, comps: Sequence[Component], margin: float = 0.25) -> None:
        self.comps = list(comps)
        base = max([margin] + [2.0 * c.k for c in comps])
        self.margins = [max(base, 3.0 * c.cell * c.s) for c in self.comps]  # ≥ the tight boxes' error
        self.boxes = [c.world_box() for c in self.comps]
        self._last: tuple[Tensor, int, Tensor] | None = None  # (query, its version, values), swapped whole

    def values(self, p: Tensor) -> Tensor:
        last = self._last
        if last is not None and last[0] is p and last[1] == p._version:
            return last[2]
        val = self._compute(p)
        self._last = (p, p._version, val)
        return val

    def _fields(self, i: int, p: Tensor) -> list[Tensor]:
        c, (lo, hi), m = self.comps[i], self.boxes[i], self.margins[i]
        q = (lo - p).clamp(min=0) + (p - hi).clamp(min=0)
        far = -q.norm(dim=-1)  # −distance to the box (0 inside it)
        idx = (far > -m).nonzero().squeeze(1)
        if idx.numel() == p.shape[0]:
            return [f.clamp(min=-m) for f in c.part_fields(p, m)]
        out = []
        sub = c.part_fields(p[idx], m) if idx.numel() else [None] * len(c.parts)
        for f in sub:
            full = far.clone()
            if f is not None:
                full[idx] = f.clamp(min=-m)
            out.append(full)
        return out

    def _compute(self, p: Tensor) -> Tensor:
        vals: list[Tensor] = []
        for i, c in enumerate(self.comps):
            new = self._fields(i, p)
            if c.op == "union" or not vals:
                vals += new
            elif c.op == "cut":
                cut = torch.stack(new).max(0).values
                vals = [torch.minimum(v, -cut) for v in vals]
            else:
                a = torch.stack(vals).max(0).values
                b = torch.stack(new).max(0).values
                h = (0.5 + 0.5 * (a - b) / c.k).clamp(0.0, 1.0)
                bump = c.k * h * (1.0 - h)  # smooth max − max, for the polynomial smooth max
                vals = [v + bump for v in vals] + [v + bump for v in new]
        return torch.stack(vals)

    def parts(self) -> list[Part]:
        """One `Part` per kept part: its row of `values`, its colour, and its world box (grown by the
        blend radius of every smooth union at or after it)."""
        boxes: list[tuple[Tensor, Tensor]] = []
        colors = []
        for c in self.comps:
            if c.op == "cut" and boxes:
                continue
            grow = c.k if (c.op == "smooth" and boxes) else 0.0
            boxes = [(lo - grow, hi + grow) for lo, hi in boxes]
            for f, col in c.parts:
                lo, hi = c.world_box(f.lo, f.hi)
                boxes.append((lo - grow, hi + grow))
                colors.append(col)
        return [(self._row(i, lo, hi), col) for i, ((lo, hi), col) in enumerate(zip(boxes, colors))]

    def _row(self, i: int, lo: Tensor, hi: Tensor) -> SDF:
        return SDF(lambda p: self.values(p)[i], lo, hi)

    def glass(self) -> list[int]:
        """Indices (into `parts()`) of the components' own glass parts."""
        out, n = [], 0
        for c in self.comps:
            if c.op == "cut" and n:
                continue
            out += [n + g for g in c.glass]
            n += len(c.parts)
        return out


def _finish(P: _P, comps: list[Component], extent: float | None = None) -> list[Part]:
    """Dilate shrunk components (so their thin features stay ≥ MIN_THICK in the final cube, whose
    longest side is `extent` in world units: default the components' box) and return the assembly's
    parts; records the components' glass parts in P.glass."""
    if extent is None:
        lo, hi = _box_of(comps)
        extent = float((hi - lo).max())
    for c in comps:  # a cutter too: its thin features become slots, which must stay resolvable
        c.dilate = 0.25 * MIN_THICK * max(0.0, extent - c.size)
    asm = _Assembly(comps)
    P.glass.extend(asm.glass())
    return asm.parts()


# --- families -------------------------------------------------------------------------------------
def _draw_families(P: _P, n: int) -> list[str]:
    """n families from POOL, at least two distinct ones."""
    fams = [P.rng.choice(POOL) for _ in range(n)]
    if len(set(fams)) == 1:
        fams[-1] = P.rng.choice([f for f in POOL if f != fams[0]])
    return fams


#: (fewest, most components, ops a later component joins with) of each assembly family
ASSEMBLIES: dict[str, tuple[int, int, tuple[str, ...]]] = {
    "assembly_union": (2, 8, ("union",)),
    "assembly_mixed": (2, 6, ("union", "smooth", "cut")),
}


def recipe(P: _P, family: str) -> tuple[list[str], list[str]]:
    """The first draws of an assembly: its component families (at least two distinct) and the op each
    joins with ("union" for the first; a mixed assembly has at least one smooth union or cut)."""
    n_min, n_max, ops = ASSEMBLIES[family]
    n = P.i(n_min, n_max)
    fams = _draw_families(P, n)
    opl = ["union"] + [P.rng.choice(ops) for _ in range(n - 1)]
    if len(ops) > 1 and all(o == "union" for o in opl):
        opl[P.i(1, n - 1)] = P.rng.choice([o for o in ops if o != "union"])
    return fams, opl


def plan(P: _P, family: str) -> list[Component]:
    """The placed components of an assembly: the first at the origin (size 2), each later one sized,
    rotated and placed against the ones before it. A cut that finds nothing to cut becomes a union."""
    fams, ops = recipe(P, family)
    first = make_component(P, fams[0])
    first.R = random_rotation(P)
    comps = [first]
    for fam, op in zip(fams[1:], ops[1:]):
        c = make_component(P, fam)
        c.R = random_rotation(P)
        c.size = 2.0 * P.u(0.4, 0.95)
        if op == "smooth":
            c.k = P.u(0.05, 0.15)
        c.op = place(P, comps, c, op)
        comps.append(c)
    return comps


def assembly_union(P: _P) -> list[Part]:
    return _finish(P, plan(P, "assembly_union"))


def assembly_mixed(P: _P) -> list[Part]:
    return _finish(P, plan(P, "assembly_mixed"))


def _rng(family: str, seed: int) -> _P:
    return _P(random.Random(f"rpg-corpus:{family}:{int(seed)}"))  # as registry.make_parts_and_hints


def component_families(family: str, seed: int) -> list[str]:
    """The component families of assembly (family, seed), cheaply (no component is built)."""
    return recipe(_rng(family, seed), family)[0]


def describe(family: str, seed: int) -> list[tuple[str, str]]:
    """The components of assembly (family, seed) as (family, op) after placement (a cut may have
    become a union); builds and places the components but not the solid."""
    if family not in ASSEMBLIES:
        raise ValueError(f"describe: {family!r} is not one of {', '.join(ASSEMBLIES)}")
    return [(c.family, c.op) for c in plan(_rng(family, seed), family)]


# --- glass shell ----------------------------------------------------------------------------------
def _solid_points(c: Component, n: int = 24) -> tuple[Tensor, float]:
    """World points (placed as it is, with its box centred on t) within about a cell of the component's
    solid or inside it, from an n³ grid over its box, and that cell."""
    lo, hi = c.world_box()
    pts = _grid(lo, hi, n + 1)
    cell = float(((hi - lo) / n).max())
    keep = c.field(pts) > -0.9 * cell
    return (pts[keep] if bool(keep.any()) else pts) - c.t, cell


def glass_shell(P: _P) -> list[Part]:
    """A shape of a POOL family inside a closed thin shell (sphere, rounded box, cylinder, or a dome
    on a base plate that the shape stands on), with clearance between them; the shell part's index goes
    to P.glass. The shell is the largest thing (longest side 2), so its thickness is canonical."""
    kind = P.i(0, 3)  # 0 sphere, 1 box, 2 cylinder, 3 dome on a base
    t = P.u(0.04, 0.065)  # shell thickness (≥ 0.035 canonical with the widest base plate)
    clear = P.u(0.05, 0.12)  # between the shape's box and the cavity, before the shape's dilation (≤ 0.015)
    inner = make_component(P, P.rng.choice(POOL))
    inner.R = S.rotation_matrix("y", P.u(0, 2 * math.pi)) if P.p(0.8) else random_rotation(P)
    pts, cell = _solid_points(inner)  # at size 2, box centred on the origin
    pts = pts / (inner.size / 2)  # per unit of size/2
    pad = cell / (inner.size / 2)
    base: SDF | None = None
    if kind == 0:
        outer, cavity = S.sphere(1.0), S.sphere(1.0 - t)
        room = (1.0 - t - clear) / (float(pts.norm(dim=-1).max()) + pad)
    elif kind == 1:
        half = torch.tensor([P.u(0.6, 1.0), P.u(0.6, 1.0), P.u(0.6, 1.0)])
        half = half / half.max()
        rr = P.u(0.0, 0.2) * float(half.min())
        outer, cavity = S.rounded_box(half.tolist(), rr + t), S.rounded_box((half - t).tolist(), rr)
        room = float(((half - t - clear - rr) / (pts.abs().max(0).values + pad)).min())
    elif kind == 2:
        r = P.u(0.45, 1.0)
        outer, cavity = S.cylinder(r, 1.0), S.cylinder(r - t, 1.0 - t)
        room = min((r - t - clear) / (float(pts[:, [0, 2]].norm(dim=-1).max()) + pad),
                   (1.0 - t - clear) / (float(pts[:, 1].abs().max()) + pad))
    else:  # an open hemisphere shell on a plate; together they close the cavity
        upper = S.box([1.0, 0.5, 1.0]).translate([0, 0.5, 0])
        outer = S.intersection(S.sphere(1.0), upper)
        cavity = S.intersection(S.sphere(1.0 - t), upper.translate([0, -0.01, 0]))
        bh = P.u(0.06, 0.15)
        base = S.cylinder(P.u(1.02, 1.15), bh / 2).translate([0, 0.005 - bh / 2, 0])
        # standing on y = 0, the shape must stay within R − t − clear of the centre of the base
        up = pts - torch.tensor([0.0, float(pts[:, 1].min()), 0.0])
        room = (1.0 - t - clear) / (float(up.norm(dim=-1).max()) + pad)
    q = max(0.05, P.u(0.7, 1.0) * room)
    inner.size = 2.0 * q
    # centre the shape's box on the origin, or stand its lowest point on the plate (sunk by 0.005)
    inner.t = torch.zeros(3) if base is None else torch.tensor([0.0, -float(pts[:, 1].min()) * q - 0.005, 0.0])
    parts = _finish(P, [inner], extent=2.0)
    P.glass.append(len(parts))
    parts.append((S.subtract(outer, cavity), (0.88, 0.92, 0.95)))
    if base is not None:
        parts.append((base, P.c(1)))
    return parts


FAMILIES: dict[str, Callable[[_P], list[Part]]] = {
    "assembly_union": assembly_union, "assembly_mixed": assembly_mixed, "glass_shell": glass_shell,
}

