"""Procedural corpus: SDF sign and surface consistency, canonical bounds, determinism, structure variety."""

from __future__ import annotations

import functools

import pytest
import torch
import trimesh

from rpg_cli.corpus import CATEGORIES, HALF_EXTENT, make_shape, split_of, split_seeds
from rpg_cli.errors import InputError

RES = 64
H = 2 * 1.02 / RES  # grid spacing of a RES mesh


@functools.lru_cache(maxsize=None)
def _shape_and_mesh(category: str, seed: int):
    s = make_shape(category, seed)
    v, f = s.mesh(RES)
    return s, v, f


def test_at_least_12_categories():
    assert len(CATEGORIES) >= 12 and len(set(CATEGORIES)) == len(CATEGORIES)


@pytest.mark.parametrize("category", CATEGORIES)
def test_shape_sdf_mesh_bounds(category):
    s, v, f = _shape_and_mesh(category, 200_000)
    assert s.category == category and s.seed == 200_000
    # surface consistency: every mesh vertex lies on the zero level set within a grid spacing
    d = s.sdf(v)
    assert float(d.abs().max()) < H, float(d.abs().max())
    # canonical bounds: centred, longest side spans ±0.9999
    lo, hi = v.min(0).values, v.max(0).values
    assert abs(float((hi - lo).max()) - 2 * HALF_EXTENT) < H
    assert float(((lo + hi) / 2).abs().max()) < H
    # closed, outward-wound mesh
    m = trimesh.Trimesh(v.numpy(), f.numpy(), process=False)
    assert m.is_watertight and m.volume > 0
    # sign: positive inside. The SDF gradient at surface samples points inward (against the outward
    # mesh normal), and a small step inward is inside / outward is outside for most samples (MC at
    # this coarse resolution cuts sharp edges and shifts sub-voxel plates, hence not all).
    p, n = _samples(v, f)
    e = torch.eye(3) * 1e-3
    g = torch.stack([(s.sdf(p + e[k]) - s.sdf(p - e[k])) / 2e-3 for k in range(3)], -1)
    assert float(((g * n).sum(-1) < 0).float().mean()) > 0.95
    inside = s.sdf(p - 0.006 * n) > 0
    outside = s.sdf(p + 0.006 * n) < 0
    assert float(inside.float().mean()) > 0.8 and float(outside.float().mean()) > 0.8
    assert float(s.sdf(torch.tensor([[1.5, 1.5, 1.5]]))[0]) < 0
    # part colours: one per part, per-vertex colour lookup works
    c = s.vertex_colors(v[:100])
    assert c.shape == (100, 3) and s.part_colors.shape == (len(s.parts), 3)


def _samples(v, f):
    from rpg_cli.corpus import sample_mesh_surface

    return sample_mesh_surface(v, f, 2000, seed=1)


def test_sample_surface_area_uniform_outward():
    from rpg_cli.corpus import sample_mesh_surface

    s, v, f = _shape_and_mesh("table", 200_000)
    p, n = s.sample_surface(4000, seed=3, resolution=32)
    assert p.shape == (4000, 3) and n.shape == (4000, 3)
    p, n = sample_mesh_surface(v, f, 4000, seed=3)
    assert torch.allclose(n.norm(dim=-1), torch.ones(4000), atol=1e-4)
    assert float(s.sdf(p).abs().max()) < H
    assert float((s.sdf(p + 0.01 * n) < s.sdf(p - 0.01 * n)).float().mean()) > 0.97
    assert torch.equal(p, sample_mesh_surface(v, f, 4000, seed=3)[0])
    assert not torch.equal(p, sample_mesh_surface(v, f, 4000, seed=4)[0])
    # area-uniform: two halves of a unit square get samples in proportion to area
    v = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [3, 0, 0], [3, 0, 2], [3, 1, 2.0]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6]])  # areas 0.5, 0.5, 1

    q, _ = sample_mesh_surface(v, f, 20000, seed=0)
    frac = float((q[:, 0] > 2).float().mean())
    assert abs(frac - 0.5) < 0.02


def test_determinism_and_seed_variation():
    pts = torch.rand(5000, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    for cat in ("chair", "mug"):
        a, b = make_shape(cat, 11), make_shape(cat, 11)
        assert torch.equal(a.sdf(pts), b.sdf(pts))
        c = make_shape(cat, 12)
        assert float((a.sdf(pts) - c.sdf(pts)).abs().max()) > 0.05


@pytest.mark.parametrize("category", CATEGORIES)
def test_structure_varies_across_seeds(category):
    from rpg_cli.corpus.families_solids import SINGLE_PRIMITIVE

    if category in SINGLE_PRIMITIVE:
        pytest.skip("one primitive by design: its proportions are tested in test_corpus_families.py")
    counts = {len(_parts(category, s)) for s in range(16)}
    assert len(counts) >= 2, counts


def _parts(category, seed):
    from rpg_cli.corpus import make_parts

    return make_parts(category, seed)


def test_splits_disjoint_and_errors():
    tr, va, te = split_seeds("train"), split_seeds("val"), split_seeds("test")
    assert len(tr) == 100_000 and not set(va) & set(tr) and not set(te) & set(tr) and not set(te) & set(va)
    assert split_of(200_001) == "test" and split_of(5) == "train" and split_of(150_000) is None
    with pytest.raises(InputError):
        split_seeds("dev")
    with pytest.raises(InputError):
        make_shape("spaceship", 0)
