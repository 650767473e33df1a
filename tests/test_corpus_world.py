"""The organic and assembly families of the shape world, and tools/sweep_corpus.py.

tests/test_corpus.py checks every family's SDF, mesh, bounds and sign at one seed; this file checks
what is particular to these families: thin features stay resolvable, assemblies combine several
families with each op doing what it says, glass shells enclose their shape, and a frozen pool.
"""

from __future__ import annotations

import importlib.util
import random
import re
from pathlib import Path

import pytest
import torch

from rpg_cli.corpus import CATEGORIES, FAMILY_GROUP, make_parts, make_shape, registry
from rpg_cli.corpus import families_assemblies as A
from rpg_cli.corpus import families_organic as O
from rpg_cli.corpus import sdf as S
from rpg_cli.corpus.shapes import _P

ORGANIC = tuple(O.FAMILIES)
ASSEMBLY = tuple(A.FAMILIES)
ROOT = Path(__file__).resolve().parents[1]


def _union(parts, p):
    return torch.stack([s(p) for s, _ in parts]).max(0).values


def _grid(n: int, lo: float = -1.0, hi: float = 1.0) -> torch.Tensor:
    ax = torch.linspace(lo, hi, n)
    return torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)


def test_families_registered():
    assert len(ORGANIC) >= 10 and len(ASSEMBLY) >= 3
    for fam in ORGANIC + ASSEMBLY:
        assert fam in CATEGORIES and re.fullmatch(r"[a-z][a-z0-9_]*", fam) and fam != "spaceship"
    assert {FAMILY_GROUP[f] for f in ORGANIC} == {"organic"} and {FAMILY_GROUP[f] for f in ASSEMBLY} == {"assemblies"}


@pytest.mark.parametrize("family", ORGANIC + ASSEMBLY)
def test_deterministic_by_seed(family):
    p = torch.rand(3000, 3, generator=torch.Generator().manual_seed(0)) * 3 - 1.5
    a, b = _union(make_parts(family, 7), p), _union(make_parts(family, 7), p)
    assert torch.equal(a, b)
    assert not torch.equal(a, _union(make_parts(family, 8), p))


@pytest.mark.parametrize("family", ORGANIC)
def test_organic_thin_features_resolvable(family):
    """THIN (fins, leaves, legs, stems) is ≥ 0.015 after normalisation as long as the raw extent is at
    most 2·0.9999·THIN/0.015; the parts' conservative boxes bound the extent from above."""
    limit = 2 * 0.9999 * O.THIN / 0.015
    for seed in range(24):
        parts = make_parts(family, seed)
        lo = torch.stack([s.lo for s, _ in parts]).min(0).values
        hi = torch.stack([s.hi for s, _ in parts]).max(0).values
        assert float((hi - lo).max()) <= limit, (seed, (hi - lo).tolist())


def test_round_cone_and_lens_are_exact():
    g = torch.Generator().manual_seed(1)
    p = torch.rand(4000, 3, generator=g) * 2 - 1
    a, b, ra, rb = torch.tensor([0.1, 0.2, 0.3]), torch.tensor([0.5, -0.4, 0.9]), 0.25, 0.05
    t = torch.linspace(0, 1, 3001)
    centres, radii = a + t[:, None] * (b - a), ra + t * (rb - ra)
    ref = (radii - (p[:, None] - centres).norm(dim=-1)).max(1).values  # union of balls: exact outside
    got = O._cone(a.tolist(), b.tolist(), ra, rb)(p)
    assert float((got - ref).abs().max()) < 1e-4
    ell = O._ellipsoid([0.5, 0.2, 0.8])  # sdf.ellipsoid's sign, but positive at its centre (0/0 there)
    assert torch.equal(ell(p) > 0, S.ellipsoid([0.5, 0.2, 0.8])(p) > 0) and float(ell(torch.zeros(1, 3))[0]) > 0.19
    lens = O._lens(0.4, 0.1, 0.03)  # flat leaf, 0.06 thick everywhere, tips on ±z
    q = torch.tensor([[0, 0, 0], [0, 0.03, 0], [0.1, 0, 0], [0.13, 0, 0], [0, 0, 0.43], [0, 0.5, 0.4]])
    assert torch.allclose(lens(q), torch.tensor([0.03, 0.0, 0.03, 0.0, 0.0, -0.47]), atol=1e-5)


def test_assemblies_combine_families_and_vary_counts():
    counts = set()
    for seed in range(40):
        fams = A.component_families("assembly_union", seed)
        assert 2 <= len(fams) <= 8 and len(set(fams)) >= 2
        assert set(fams) <= set(A.POOL)
        counts.add(len(fams))
    assert len(counts) >= 5, counts
    ops = {op for seed in range(12) for op in A.recipe(A._rng("assembly_mixed", seed), "assembly_mixed")[1][1:]}
    assert ops == {"union", "smooth", "cut"}


def test_pool_is_explicit_and_frozen(monkeypatch):
    assert isinstance(A.POOL, tuple) and len(set(A.POOL)) == len(A.POOL)
    assert set(A.POOL) <= set(registry.BUILDERS) and not set(A.POOL) & set(ASSEMBLY)
    # the draw of a given seed (pinned) depends on POOL only, not on what else is registered
    pinned = {0: ["curved_plate", "tripod", "ellipsoid", "mushroom"], 1: ["pole", "mug", "chair", "gear", "plush", "box"]}
    monkeypatch.setitem(registry.BUILDERS, "zz_extra", registry.BUILDERS["fruit"])
    for seed, fams in pinned.items():
        assert A.component_families("assembly_union", seed) == fams


def test_assembly_matches_its_description_and_ignores_new_families(monkeypatch):
    seed = 3
    desc = A.describe("assembly_mixed", seed)
    parts = make_parts("assembly_mixed", seed)
    p = _grid(9, -1.5, 1.5)
    before = _union(parts, p)
    monkeypatch.setitem(registry.BUILDERS, "zz_extra", registry.BUILDERS["fruit"])
    assert torch.equal(before, _union(make_parts("assembly_mixed", seed), p))
    comps = A.plan(A._rng("assembly_mixed", seed), "assembly_mixed")
    assert [(c.family, c.op) for c in comps] == desc
    assert len(parts) == sum(len(c.parts) for c in comps if c.op != "cut" or c is comps[0])


def _comps_with(op: str, family: str = "assembly_mixed", seeds=range(40)):
    for seed in seeds:
        if op in [o for _, o in A.describe(family, seed)]:
            comps = A.plan(A._rng(family, seed), family)
            A._finish(_P(random.Random(0)), comps)
            return seed, comps
    raise AssertionError(f"no seed with a {op}")


def _box_points(comps, n=40):
    lo, hi = A._box_of(comps)
    axes = [torch.linspace(float(lo[i]), float(hi[i]), n) for i in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def test_difference_removes_volume():
    seed, comps = _comps_with("cut")
    p = _box_points(comps)
    with_cut = A._Assembly(comps).values(p).max(0).values > 0
    k = [i for i, c in enumerate(comps) if c.op == "cut"][0]
    kept = [c for c in comps if c.op != "cut"]
    without = A._Assembly(kept).values(p).max(0).values > 0
    assert not bool((with_cut & ~without).any())  # a cut adds nothing
    assert int(without.sum() - with_cut.sum()) > 0.01 * int(without.sum()), seed
    # what was placed before the cutter and lies inside it is gone, unless a later component (or its
    # fillet, within 0.2) fills it again
    cutter = comps[k].field(p) > 0
    before = A._Assembly(comps[:k]).values(p).max(0).values > 0
    later = [c for c in comps[k + 1:] if c.op != "cut"]
    free = torch.ones_like(cutter) if not later else torch.stack([c.field(p) for c in later]).max(0).values < -0.2
    assert bool((before & cutter & free).any())
    assert not bool((with_cut & cutter & before & free).any())


def test_smooth_union_adds_a_fillet_and_keeps_colours():
    seed, comps = _comps_with("smooth")
    p = _box_points(comps, 40)
    asm = A._Assembly(comps)
    vals = asm.values(p)
    plain = [A.Component(**{**c.__dict__, "op": "union" if c.op == "smooth" else c.op}) for c in comps]
    ref = A._Assembly(plain).values(p)
    gain = vals.max(0).values - ref.max(0).values
    k = min(c.k for c in comps if c.op == "smooth")
    assert float(gain.min()) >= -1e-6 and float(gain.max()) > 0.1 * k, seed  # a fillet, nothing removed
    assert vals.shape[0] == len(asm.parts()) and len({c for _, c in asm.parts()}) >= 2


def test_assembly_cache_follows_the_query():
    parts = make_parts("assembly_union", 2)
    p = torch.rand(500, 3, generator=torch.Generator().manual_seed(2)) * 2 - 1
    together = torch.stack([s(p) for s, _ in parts])
    alone = torch.stack([s(p.clone()) for s, _ in parts])  # a fresh tensor per call: no stale cache
    assert torch.equal(together, alone)
    q = p.clone()
    first = parts[0][0](q)
    q += 0.3  # in place: same object, new version
    assert torch.equal(parts[0][0](q), parts[0][0](p + 0.3)) and not torch.equal(first, parts[0][0](q))


@pytest.mark.parametrize("seed", range(200_000, 200_006))
def test_glass_shell_encloses_its_shape(seed):
    s = make_shape("glass_shell", seed)
    assert len(s.glass_parts) == 1
    g = s.glass_parts[0]
    inner = list(range(g))
    shell = list(range(g, len(s.parts)))  # the glass shell, and a base plate after it (which the shape may stand on)
    assert inner
    p = _grid(48, -1.0, 1.0)
    raw = p / s.scale + s.center
    vin = torch.stack([s.parts[i][0](raw) for i in inner]).max(0).values
    vglass = s.parts[g][0](raw)
    pin = p[vin > 0]
    assert pin.shape[0] > 20
    # apart from the glass (its field is a bound near the dome's rim: no clearance figure from it), and
    # walled in along ±x, ±y, ±z
    assert float(vglass[vin > 0].max()) < 0
    sub = pin[torch.randperm(pin.shape[0], generator=torch.Generator().manual_seed(0))[:40]]
    steps = torch.linspace(0.0, 2.0, 201)
    for d in torch.cat([torch.eye(3), -torch.eye(3)]):
        ray = (sub[:, None, :] + steps[None, :, None] * d).reshape(-1, 3)
        hit = (torch.stack([s.parts[i][0](ray / s.scale + s.center) for i in shell]).max(0).values > 0)
        assert bool(hit.reshape(sub.shape[0], -1).any(1).all()), d


def _load_sweep():
    spec = importlib.util.spec_from_file_location("sweep_corpus", ROOT / "tools" / "sweep_corpus.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sweep_passes_good_shapes_and_catches_bad_ones(monkeypatch, tmp_path, capsys):
    sweep = _load_sweep()
    ok = sweep.check_one("fruit", 200_000, 48, 0.02, 0.03, 1e-3)
    assert ok["fail"] == [] and ok["watertight"] and ok["thick_p1"] > 0.02
    monkeypatch.setitem(registry.BUILDERS, "zz_sheet", lambda P: [(S.box([1.0, 0.008, 1.0]), (1, 1, 1))])
    inverted = S.SDF(lambda p: -S.sphere(0.8)(p), [-1] * 3, [1] * 3)  # negative inside
    monkeypatch.setitem(registry.BUILDERS, "zz_inverted", lambda P: [(inverted, (1, 1, 1))])
    thin = sweep.check_one("zz_sheet", 0, 48, 0.02, 0.03, 1e-3)
    assert any(f.startswith("thin") for f in thin["fail"])
    bad = sweep.check_one("zz_inverted", 0, 48, 0.02, 0.03, 1e-3)
    assert bad["fail"]
    out = tmp_path / "s.json"
    assert sweep.main(["--families", "mushroom", "--seeds", "1", "--workers", "1", "--resolution", "48", "--json", str(out)]) == 0
    assert "mushroom" in capsys.readouterr().out and out.is_file()
