"""Dense vs hierarchical volume decoding on analytic SDFs, and marching cubes / mesh clean-up."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from rpg_cli.errors import InputError
from rpg_cli.mesh.marching import (
    EmptySurfaceError,
    decimate,
    extract_mesh,
    remove_floaters,
    signed_volume,
)
from rpg_cli.mesh.volume import (
    decode_dense,
    decode_hierarchical,
    grid_axis,
    grid_points,
    near_surface_mask,
    resolution_ladder,
)


def sphere(center=(0.0, 0.0, 0.0), radius=0.5):
    c = torch.tensor(center)
    return lambda x: radius - (x - c).norm(dim=-1)


def box(center=(0.0, 0.0, 0.0), half=(0.4, 0.3, 0.5)):
    c, h = torch.tensor(center), torch.tensor(half)

    def fn(x):
        q = (x - c).abs() - h
        outside = q.clamp(min=0).norm(dim=-1) + q.max(dim=-1).values.clamp(max=0)
        return -outside

    return fn


def union(*fns):
    def fn(x):
        out = fns[0](x)
        for f in fns[1:]:
            out = torch.maximum(out, f(x))
        return out

    return fn


SHAPES = {
    "sphere": sphere(),
    "box": box(),
    "union": union(sphere((-0.35, 0.1, 0.0), 0.45), box((0.4, -0.2, 0.1), (0.3, 0.5, 0.25)),
                   sphere((0.2, 0.6, -0.4), 0.25)),
}


def chamfer(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.numpy().astype(np.float64), b.numpy().astype(np.float64)
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def test_grid_matches_upstream_linspace():
    for r in (64, 196, 256, 384):
        ref = np.linspace(-1.01, 1.01, r + 1, dtype=np.float32)
        assert np.array_equal(grid_axis(r).numpy(), ref)
    pts = grid_points(4, 1.01)
    a = grid_axis(4, 1.01)
    assert pts.shape == (125, 3)
    ref = torch.stack(torch.meshgrid(a, a, a, indexing="ij"), dim=-1).reshape(-1, 3)
    assert torch.equal(pts, ref)
    with pytest.raises(InputError):
        grid_axis(0)


def test_dense_grid_layout_and_batching():
    vol = decode_dense(lambda x: x[:, 0] + 10 * x[:, 1] + 100 * x[:, 2], resolution=12, batch_size=97)
    a = grid_axis(12)
    assert vol.grid.shape == (13, 13, 13) and vol.grid.dtype == torch.float32
    assert vol.num_queries == 13 ** 3 and vol.resolution == 12
    ref = a[:, None, None] + 10 * a[None, :, None] + 100 * a[None, None, :]
    assert torch.allclose(vol.grid, ref, atol=1e-5)
    other = decode_dense(lambda x: x[:, 0] + 10 * x[:, 1] + 100 * x[:, 2], resolution=12, batch_size=5000)
    assert torch.equal(vol.grid, other.grid)
    with pytest.raises(InputError, match="sdf_fn"):
        decode_dense(lambda x: x, resolution=4)


def test_resolution_ladder():
    assert resolution_ladder(256) == [64, 128, 256]
    assert resolution_ladder(384) == [96, 192, 384]
    assert resolution_ladder(196) == [98, 196]
    assert resolution_ladder(40) == [40]
    assert resolution_ladder(128, min_resolution=32) == [32, 64, 128]


def test_near_surface_mask():
    g = torch.full((5, 5, 5), -1.0)
    g[2, 2, 2] = 1.0
    m = near_surface_mask(g, band=None)
    assert m.sum() == 7 and m[2, 2, 2] and m[1, 2, 2] and m[2, 2, 3] and not m[1, 1, 2]
    assert near_surface_mask(g, band=1.5).all()


MIN_RATIO = {"sphere": 8, "box": 8, "union": 6}  # at R = 128; R = 256 gives > 8x for all (tools/bench_volume.py)


@pytest.mark.parametrize("name", list(SHAPES))
def test_hierarchical_matches_dense(name):
    fn, r = SHAPES[name], 128
    dense = decode_dense(fn, r)
    hier = decode_hierarchical(fn, r, band=None, min_resolution=32)
    assert hier.grid.shape == dense.grid.shape and torch.isfinite(hier.grid).all()
    # same sign everywhere, and exactly the dense values next to the surface
    assert torch.equal(hier.grid > 0, dense.grid > 0)
    near = near_surface_mask(dense.grid, band=None)
    assert torch.equal(hier.grid[near], dense.grid[near])
    assert dense.num_queries >= MIN_RATIO[name] * hier.num_queries, (dense.num_queries, hier.num_queries)
    vd, fd = extract_mesh(dense.grid)
    vh, fh = extract_mesh(hier.grid)
    assert chamfer(vd, vh) < 1e-3
    assert torch.equal(vd, vh) and torch.equal(fd, fh)  # in fact the same mesh


def test_hierarchical_band_and_default_ladder():
    fn = SHAPES["union"]
    hier = decode_hierarchical(fn, 64, band=0.1, min_resolution=32)
    dense = decode_dense(fn, 64)
    assert torch.equal(hier.grid > 0, dense.grid > 0)
    assert hier.num_queries < dense.num_queries


def test_marching_cubes_sphere_outward_and_exact():
    r, radius = 64, 0.6
    vol = decode_dense(sphere(radius=radius), r)
    v, f = extract_mesh(vol.grid, bounds=vol.bounds)
    assert v.dtype == torch.float32 and f.dtype == torch.int64 and v.shape[1] == 3 and f.shape[1] == 3
    h = 2.02 / r
    radii = v.norm(dim=-1)
    assert (radii - radius).abs().max() < 0.1 * h  # linear interpolation of an exact SDF
    vol_ref = 4 / 3 * math.pi * radius ** 3
    assert signed_volume(v, f) == pytest.approx(vol_ref, rel=0.01)
    # every face normal points away from the centre
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = torch.linalg.cross(b - a, c - a)
    assert ((n * (a + b + c)).sum(-1) > 0).all()


def test_marching_cubes_vertex_mapping_exact_vs_upstream():
    r, center = 64, (0.3, -0.2, 0.1)
    vol = decode_dense(sphere(center, 0.4), r)
    v, f = extract_mesh(vol.grid)
    c = torch.tensor(center)
    assert ((v - c).norm(dim=-1) - 0.4).abs().max() < 0.1 * 2.02 / r
    vu, fu = extract_mesh(vol.grid, upstream_scaling=True)
    assert torch.equal(f, fu)
    # upstream: idx / (R+1) * 2b - b, i.e. shrunk by R/(R+1) towards the (-b)^3 corner
    assert torch.allclose(vu, (v + 1.01) * r / (r + 1) - 1.01, atol=1e-6)
    assert vu.mean(0)[0] == pytest.approx((0.3 + 1.01) * r / (r + 1) - 1.01, abs=2e-3)


def test_marching_cubes_errors():
    with pytest.raises(EmptySurfaceError, match="no surface at level 0"):
        extract_mesh(torch.full((9, 9, 9), -1.0))
    with pytest.raises(EmptySurfaceError):
        extract_mesh(torch.ones(9, 9, 9))
    with pytest.raises(EmptySurfaceError):
        extract_mesh(torch.zeros(9, 9, 9) - 0.5, level=0.5)
    g = torch.randn(9, 9, 9)
    g[0, 0, 0] = float("nan")
    with pytest.raises(InputError, match="NaN"):
        extract_mesh(g)
    with pytest.raises(InputError, match="grid"):
        extract_mesh(torch.zeros(9, 9, 8))
    v, f = extract_mesh(np.asarray(decode_dense(sphere(), 16).grid))  # numpy grids work too
    assert f.shape[0] > 0


def test_remove_floaters():
    fn = union(sphere((-0.3, 0.0, 0.0), 0.5), sphere((0.7, 0.6, 0.6), 0.12))
    v, f = extract_mesh(decode_dense(fn, 48).grid)
    v1, f1 = remove_floaters(v, f)
    assert 0 < f1.shape[0] < f.shape[0]
    assert int(f1.max()) == v1.shape[0] - 1 and v1.shape[0] < v.shape[0]
    assert (v1[:, 0] < 0.3).all()  # only the big sphere survives
    assert signed_volume(v1, f1) > 0
    v2, f2 = remove_floaters(v, f, keep=0.005)  # the small sphere has more than 0.5 % of the faces
    assert f2.shape[0] == f.shape[0] and v2.shape[0] == v.shape[0]
    v3, f3 = remove_floaters(v, f, keep=0.2)
    assert torch.equal(f3, f1) and torch.equal(v3, v1)
    v4, f4 = remove_floaters(v, f)
    assert torch.equal(v4, v1) and torch.equal(f4, f1)  # deterministic
    with pytest.raises(InputError, match="keep"):
        remove_floaters(v, f, keep="all")


def test_decimate():
    v, f = extract_mesh(decode_dense(sphere(), 48).grid)
    same_v, same_f = decimate(v, f, max_faces=f.shape[0] + 10)
    assert same_f is f and same_v is v
    pytest.importorskip("fast_simplification")
    v2, f2 = decimate(v, f, max_faces=2000)
    assert 0 < f2.shape[0] <= 2000 and v2.dtype == torch.float32 and f2.dtype == torch.int64
    assert signed_volume(v2, f2) == pytest.approx(signed_volume(v, f), rel=0.05)
