"""kNN confidence, confidence -> α mappings, the seeded noise draw and the four noise initialisations."""

from __future__ import annotations

import math

import pytest
import torch

from rpg_cli.errors import InputError
from rpg_cli.flow.mapping import MAPPINGS, exp_alpha, linear_alpha, map_confidence, sigmoid_alpha
from rpg_cli.flow.noise_init import INITS, draw_noise, modulate, query_token_count
from rpg_cli.geometry.knn import knn_indices, knn_mean_confidence


def test_knn_mean_confidence_against_brute_force() -> None:
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(500, 3, generator=g)
    conf = torch.rand(500, generator=g) * 3 + 1
    q = torch.rand(40, 3, generator=g)
    got = knn_mean_confidence(q, pts, conf, k=15)
    d = torch.cdist(q.double(), pts.double())
    ref = conf[d.argsort(dim=1)[:, :15]].mean(1)
    assert got.shape == (40,) and got.dtype == torch.float32
    assert torch.allclose(got, ref, atol=1e-6)
    idx = knn_indices(q, pts, 4)
    assert idx.shape == (40, 4) and torch.equal(idx, d.argsort(dim=1)[:, :4])


def test_knn_clips_k_and_validates() -> None:
    pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]])
    conf = torch.tensor([1.0, 2.0, 6.0])
    got = knn_mean_confidence(torch.tensor([[0.1, 0, 0]]), pts, conf, k=15)
    assert torch.allclose(got, torch.tensor([3.0]))
    assert torch.allclose(knn_mean_confidence(torch.tensor([[4.0, 0, 0]]), pts, conf, k=1), torch.tensor([6.0]))
    with pytest.raises(InputError, match="conf"):
        knn_mean_confidence(torch.zeros(1, 3), pts, conf[:2])
    with pytest.raises(InputError, match="queries"):
        knn_mean_confidence(torch.zeros(1, 2), pts, conf)
    with pytest.raises(InputError, match="k"):
        knn_indices(torch.zeros(1, 3), pts, 0)


def test_linear_alpha() -> None:
    c = torch.tensor([1.0, 2.0, 3.0, 5.0])
    a = linear_alpha(c, c_min=0.5)
    assert torch.allclose(a, torch.tensor([0.5, 0.625, 0.75, 1.0]))
    assert torch.allclose(linear_alpha(c, c_min=0.2), 0.2 + 0.8 * (c - 1) / 4)
    # constant confidence (or a cloud without confidence) gives c̃ = 1 -> α = c_max = 1
    assert torch.equal(linear_alpha(torch.full((6,), 2.0)), torch.ones(6))
    # per-sample normalisation: invariant to affine changes of c
    assert torch.allclose(linear_alpha(3 * c + 7), a)
    with pytest.raises(InputError):
        linear_alpha(c, c_min=1.5)


def test_sigmoid_and_exp_alpha() -> None:
    c = torch.tensor([0.0, 0.5, 1.0, 4.0])
    for s in (0.1, 1.0, 10.0):
        sig = sigmoid_alpha(c, scale=s)
        assert torch.allclose(sig, 2 * torch.sigmoid(s * c) - 1, atol=1e-6)
        ex = exp_alpha(c, scale=s)
        assert torch.allclose(ex, 1 - torch.exp(-s * c), atol=1e-6)
        assert float(sig.min()) >= 0 and float(sig.max()) <= 1 and float(ex.max()) <= 1
    assert abs(float(sigmoid_alpha(torch.tensor([1.0]))) - math.tanh(0.5)) < 1e-6
    # clipped: negative confidence gives 0, not a negative weight
    assert float(sigmoid_alpha(torch.tensor([-3.0]))) == 0.0
    assert float(exp_alpha(torch.tensor([-3.0]))) == 0.0


def test_map_confidence_registry() -> None:
    c = torch.tensor([1.0, 2.0, 4.0])
    assert set(MAPPINGS) == {"linear", "sigmoid", "exp"}
    assert torch.equal(map_confidence(c, "linear", c_min=0.3), linear_alpha(c, c_min=0.3))
    assert torch.equal(map_confidence(c, "sigmoid", scale=2.0), sigmoid_alpha(c, scale=2.0))
    assert torch.equal(map_confidence(c, "exp", scale=0.1), exp_alpha(c, scale=0.1))
    with pytest.raises(InputError, match="mapping"):
        map_confidence(c, "cubic")
    with pytest.raises(InputError, match="NaN"):
        map_confidence(torch.tensor([float("nan")]), "linear")


def test_draw_noise_seeded() -> None:
    a, b = draw_noise(64, 8, seed=3), draw_noise(64, 8, seed=3)
    assert a.shape == (64, 8) and a.dtype == torch.float32 and a.device.type == "cpu"
    assert torch.equal(a, b)
    assert not torch.equal(a, draw_noise(64, 8, seed=4))
    # pinned: same numbers as a CPU generator with that seed
    assert torch.equal(a, torch.randn(64, 8, generator=torch.Generator().manual_seed(3)))
    big = draw_noise(4096, 64, seed=0)
    assert abs(float(big.mean())) < 0.01 and abs(float(big.std()) - 1) < 0.01


def test_query_token_count() -> None:
    assert INITS == ("random", "inv", "pad", "interp")
    assert query_token_count("random", 4096) == 0
    assert query_token_count("inv", 4096) == 4096
    assert query_token_count("pad", 4096) == 2048
    assert query_token_count("interp", 4096, query_tokens=1000) == 1000
    assert query_token_count("interp", 4096, query_tokens=4096) == 4096
    with pytest.raises(InputError, match="query-tokens"):
        query_token_count("pad", 4096, query_tokens=4097)
    with pytest.raises(InputError, match="even"):
        query_token_count("pad", 7)
    with pytest.raises(InputError, match="init"):
        query_token_count("zeros", 8)


def test_modulate_table() -> None:
    t, c, q = 16, 4, 8
    r = draw_noise(t, c, seed=0)
    z = draw_noise(q, c, seed=1)
    zfull = draw_noise(t, c, seed=2)
    alpha = torch.linspace(0, 1, q)
    assert torch.equal(modulate(None, None, r, "random"), r)
    assert torch.equal(modulate(zfull, None, r, "inv"), zfull)
    pad = modulate(z, None, r, "pad")
    assert torch.equal(pad[:q], z) and torch.equal(pad[q:], r[q:])
    itp = modulate(z, alpha, r, "interp")
    expect = alpha.sqrt()[:, None] * z + (1 - alpha).sqrt()[:, None] * r[:q]
    assert torch.allclose(itp[:q], expect) and torch.equal(itp[q:], r[q:])
    # α = 1 is Noise-Pad, α = 0 is pure random noise (the same draw R)
    assert torch.allclose(modulate(z, torch.ones(q), r, "interp"), pad)
    assert torch.allclose(modulate(z, torch.zeros(q), r, "interp"), r)
    assert itp.shape == (t, c)


def test_modulate_keeps_unit_variance() -> None:
    r = draw_noise(4096, 64, seed=5)
    z = draw_noise(2048, 64, seed=6)
    alpha = torch.rand(2048, generator=torch.Generator().manual_seed(7))
    out = modulate(z, alpha, r, "interp")
    assert abs(float(out.std()) - 1.0) < 0.01


def test_modulate_errors() -> None:
    r = draw_noise(16, 4, seed=0)
    z = draw_noise(8, 4, seed=1)
    with pytest.raises(InputError, match="inv"):
        modulate(z, None, r, "inv")
    with pytest.raises(InputError, match="alpha"):
        modulate(z, None, r, "interp")
    with pytest.raises(InputError, match="alpha"):
        modulate(z, torch.full((8,), 1.5), r, "interp")
    with pytest.raises(InputError, match="alpha"):
        modulate(z, torch.ones(7), r, "interp")
    with pytest.raises(InputError, match="channels"):
        modulate(draw_noise(8, 3, seed=1), None, r, "pad")
    with pytest.raises(InputError, match="tokens"):
        modulate(draw_noise(17, 4, seed=1), None, r, "pad")
    with pytest.raises(InputError, match="NaN"):
        modulate(torch.full((8, 4), float("nan")), None, r, "pad")
    with pytest.raises(InputError, match="needs inverted"):
        modulate(None, None, r, "pad")
