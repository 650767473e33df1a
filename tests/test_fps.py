"""Exact farthest point sampling: identical indices to a plain brute-force torch loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rpg_cli.errors import InputError
from rpg_cli.geometry.fps import farthest_point_sample, farthest_point_sample_bruteforce


def brute_force_torch(points: torch.Tensor, k: int, start: int = 0) -> torch.Tensor:
    """The textbook loop: running min squared distance, argmax per step (ties -> lowest index)."""
    p = points.to(torch.float32)
    d = torch.full((p.shape[0],), float("inf"))
    out = [start]
    for _ in range(k - 1):
        c = p[out[-1]]
        dist = ((p[:, 0] - c[0]) ** 2 + (p[:, 1] - c[1]) ** 2) + (p[:, 2] - c[2]) ** 2
        d = torch.minimum(d, dist)
        out.append(int(torch.argmax(d)))
    return torch.tensor(out)


def _sphere(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)


@pytest.mark.parametrize("start", [0, 17, 11999])
def test_matches_brute_force_on_surface(start: int) -> None:
    p = _sphere(12000, 0) * torch.tensor([1.0, 0.5, 0.25]) + 0.1
    ref = brute_force_torch(p, 300, start)
    got = farthest_point_sample(p, 300, start, block=128)
    assert got.dtype == torch.long and got.shape == (300,)
    assert torch.equal(got, ref)
    assert torch.equal(farthest_point_sample_bruteforce(p, 300, start), ref)
    assert torch.equal(farthest_point_sample(p, 300, start), ref)  # automatic choice


def test_matches_on_gaussian_cloud_all_block_sizes() -> None:
    g = torch.Generator().manual_seed(1)
    p = torch.randn(9000, 3, generator=g)
    ref = brute_force_torch(p, 400)
    for block in (16, 64, 256, 1000):
        assert torch.equal(farthest_point_sample(p, 400, block=block), ref)


def test_ties_broken_by_lowest_index() -> None:
    # a lattice (massive distance ties) with every point duplicated, shuffled
    g = torch.Generator().manual_seed(2)
    ax = torch.arange(14, dtype=torch.float32)
    lat = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    p = torch.cat([lat, lat])[torch.randperm(2 * len(lat), generator=g)]
    ref = brute_force_torch(p, 500)
    got = farthest_point_sample(p, 500, block=32)
    assert torch.equal(got, ref)
    # once every distinct location is chosen all distances are 0 and argmax returns index 0
    small = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]])
    idx = farthest_point_sample(small, 4)
    assert idx.tolist() == brute_force_torch(small, 4).tolist() == [0, 1, 2, 0]


def test_matches_fpsample_vanilla() -> None:
    fpsample = pytest.importorskip("fpsample")
    p = _sphere(8000, 3)
    ref = fpsample.fps_sampling(p.numpy(), 256, start_idx=0)
    assert np.array_equal(farthest_point_sample(p, 256, block=64).numpy(), ref.astype(np.int64))


def test_properties_and_determinism() -> None:
    p = _sphere(5000, 4).double()
    a, b = farthest_point_sample(p, 200, 3, block=100), farthest_point_sample(p, 200, 3, block=100)
    assert torch.equal(a, b) and a[0] == 3 and len(set(a.tolist())) == 200
    # farthest-first: the selection's covering radius shrinks monotonically
    q = p.float()
    d = torch.cdist(q[a[1:]].unsqueeze(0), q[a].unsqueeze(0))[0]
    mins = torch.stack([d[i, : i + 1].min() for i in range(len(d))])
    assert bool((mins[1:] <= mins[:-1] + 1e-6).all())


def test_errors() -> None:
    p = torch.rand(10, 3)
    with pytest.raises(InputError, match="k"):
        farthest_point_sample(p, 11)
    with pytest.raises(InputError, match="start"):
        farthest_point_sample(p, 2, start=10)
    with pytest.raises(InputError, match="shape"):
        farthest_point_sample(torch.rand(10, 2), 2)
    bad = p.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(InputError, match="NaN"):
        farthest_point_sample(bad, 2)
    with pytest.raises(InputError, match="block"):
        farthest_point_sample(p, 2, block=0)


def test_large_cloud_default_path() -> None:
    """Above the brute-force threshold the default (pruned) path still equals the plain loop."""
    p = _sphere(40000, 5)
    assert torch.equal(farthest_point_sample(p, 64), brute_force_torch(p, 64))
