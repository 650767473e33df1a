"""Flow solvers on analytic flows: exactness, convergence orders 1/2/3, inversion round trips, NFE, CFG."""

from __future__ import annotations

import math

import pytest
import torch

from rpg_cli.errors import InputError
from rpg_cli.flow.guidance import cfg_velocity, combine_guidance
from rpg_cli.flow.solvers import SolveResult, euler_step, invert, sample, taylor_step, uniform_grid


def cos_flow(x: torch.Tensor, t: float) -> torch.Tensor:
    """dx/dt = x·cos(t): exact x(t1) = x(t0)·exp(sin t1 − sin t0)."""
    return x * math.cos(t)


MU, S1 = 0.7, 0.3


def gauss_flow(x: torch.Tensor, t: float) -> torch.Tensor:
    """Marginal flow-matching velocity from N(0, 1) (t = 0) to N(μ, σ1²) (t = 1), independent coupling.

    x_t ~ N(t·μ, s(t)²), s(t) = sqrt((1 − t)² + t²·σ1²); v = μ + (s'/s)·(x − t·μ). The ODE path is the
    curved x(t) = t·μ + s(t)·ε, so x(1) = μ + σ1·x(0) exactly.
    """
    s2 = (1 - t) ** 2 + (t * S1) ** 2
    return MU + ((t * S1 * S1 - (1 - t)) / s2) * (x - t * MU)


def _slopes(errors: list[float]) -> list[float]:
    return [math.log2(a / b) for a, b in zip(errors[:-1], errors[1:])]


def test_uniform_grid() -> None:
    ts = uniform_grid(4)
    assert ts.dtype == torch.float32
    assert torch.equal(ts, torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0]))
    with pytest.raises(InputError):
        uniform_grid(0)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_straight_flow_is_exact(order: int) -> None:
    """v = data − noise for a fixed pair: straight path, every order is exact even with one step."""
    g = torch.Generator().manual_seed(0)
    noise, data = torch.randn(5, 4, generator=g), torch.randn(5, 4, generator=g)

    def vel(x: torch.Tensor, t: float) -> torch.Tensor:
        return data - noise

    for n in (1, 3):
        out = sample(vel, noise, uniform_grid(n), order=order)
        assert torch.allclose(out, data, atol=1e-5)
        back = invert(vel, data, uniform_grid(n), order=order)
        assert torch.allclose(back, noise, atol=1e-5)


@pytest.mark.parametrize("order,ns", [(1, (8, 16, 32, 64)), (2, (8, 16, 32, 64)), (3, (4, 8, 16, 32))])
def test_convergence_order_nonlinear(order: int, ns: tuple[int, ...]) -> None:
    x0 = torch.tensor([1.0, -0.5, 2.0])
    exact = x0 * math.exp(math.sin(1.0))
    errs = [float((sample(cos_flow, x0, uniform_grid(n), order=order) - exact).abs().max()) for n in ns]
    slopes = _slopes(errs)
    assert all(abs(s - order) < 0.3 for s in slopes), (errs, slopes)


@pytest.mark.parametrize("order,ns", [(1, (8, 16, 32, 64)), (2, (8, 16, 32, 64)), (3, (4, 8, 16, 32))])
def test_convergence_order_gaussian_flow(order: int, ns: tuple[int, ...]) -> None:
    """Gaussian-to-Gaussian flow, both directions: sampling reaches μ + σ1·ε, inversion ε."""
    eps = torch.linspace(-2.0, 2.0, 9)
    x_noise, x_data = eps, MU + S1 * eps
    e_s = [float((sample(gauss_flow, x_noise, uniform_grid(n), order=order) - x_data).abs().max()) for n in ns]
    e_i = [float((invert(gauss_flow, x_data, uniform_grid(n), order=order) - x_noise).abs().max()) for n in ns]
    # at least the nominal order (midpoint happens to reach ~3 on this flow, linear in x)
    for errs in (e_s, e_i):
        assert all(s > order - 0.35 for s in _slopes(errs)), (errs, _slopes(errs))
        assert errs[-1] < [0.1, 1e-4, 1e-3][order - 1]


@pytest.mark.parametrize("order,ns", [(1, (8, 16, 32)), (2, (8, 16, 32)), (3, (4, 8, 16))])
def test_round_trip_shrinks_at_order(order: int, ns: tuple[int, ...]) -> None:
    g = torch.Generator().manual_seed(1)
    x_data = torch.randn(64, generator=g)
    errs = []
    for n in ns:
        ts = uniform_grid(n)
        back = sample(cos_flow, invert(cos_flow, x_data, ts, order=order), ts, order=order)
        errs.append(float((back - x_data).abs().max()))
    # at least the nominal order (for order 2 the leading errors of the two passes partly cancel)
    assert all(s > order - 0.35 for s in _slopes(errs)), (errs, _slopes(errs))
    assert errs[-1] < [0.05, 2e-5, 5e-5][order - 1]


def test_rf_solver_2_equals_midpoint_and_known_values() -> None:
    x = torch.tensor([0.3, -1.2])
    h = -0.25
    mid = x + h * cos_flow(x + (h / 2) * cos_flow(x, 1.0), 1.0 + h / 2)
    assert torch.allclose(taylor_step(cos_flow, x, 1.0, 0.75, order=2), mid, atol=1e-7)
    # pinned reference values (x0 = 1, 4 steps 0 -> 1); exact = exp(sin 1) = 2.319777
    x1 = torch.ones(1)
    pinned = {1: 2.23982, 2: 2.32096, 3: 2.31923}  # float64 hand computation
    for order, val in pinned.items():
        assert abs(float(sample(cos_flow, x1, uniform_grid(4), order=order)) - val) < 2e-5


def test_nfe_callback_and_direction() -> None:
    calls: list[float] = []

    def vel(x: torch.Tensor, t: float) -> torch.Tensor:
        calls.append(t)
        return torch.ones_like(x)

    seen: list[tuple[int, int]] = []
    res = sample(vel, torch.zeros(3), uniform_grid(5), order=2, return_nfe=True, callback=lambda i, n: seen.append((i, n)))
    assert isinstance(res, SolveResult) and res.nfe == 10 == len(calls)
    assert seen == [(i, 5) for i in range(1, 6)]
    assert calls[0] == 0.0 and abs(calls[1] - 0.1) < 1e-6  # forward: noise (0) first, midpoint next
    assert torch.allclose(res.x, torch.ones(3))
    calls.clear()
    res = invert(vel, torch.ones(3), uniform_grid(4), order=3, return_nfe=True)
    assert res.nfe == 12 == len(calls) and calls[0] == 1.0  # inversion starts at data (t = 1)
    assert torch.allclose(res.x, torch.zeros(3), atol=1e-6)
    assert res.x.dtype == torch.float32
    assert torch.equal(euler_step(torch.zeros(2), torch.ones(2), 0.5, 0.25), torch.full((2,), -0.25))


def test_solver_errors() -> None:
    with pytest.raises(InputError, match="order"):
        sample(cos_flow, torch.ones(2), uniform_grid(2), order=4)
    with pytest.raises(InputError, match="increasing"):
        sample(cos_flow, torch.ones(2), torch.tensor([1.0, 0.0]))
    with pytest.raises(InputError, match="shape"):
        sample(lambda x, t: x[:1], torch.ones(2), uniform_grid(2))


def test_cfg_velocity() -> None:
    n_cond, n_unc = [0], [0]

    def vc(x: torch.Tensor, t: float) -> torch.Tensor:
        n_cond[0] += 1
        return x + 1.0

    def vu(x: torch.Tensor, t: float) -> torch.Tensor:
        n_unc[0] += 1
        return x - 1.0

    x = torch.zeros(3)
    v1 = cfg_velocity(vc, 1.0, velocity_uncond=vu)
    assert torch.equal(v1(x, 0.0), torch.ones(3)) and n_unc[0] == 0 and n_cond[0] == 1
    v5 = cfg_velocity(vc, 5.0, velocity_uncond=vu)
    assert torch.allclose(v5(x, 0.0), torch.full((3,), -1.0 + 5.0 * 2.0))
    vb = cfg_velocity(vc, 3.0, velocity_both=lambda x, t: (x + 1.0, x - 1.0))
    assert torch.allclose(vb(x, 0.0), torch.full((3,), 5.0))
    assert torch.allclose(combine_guidance(torch.ones(2), torch.zeros(2), 2.0), torch.full((2,), 2.0))
    with pytest.raises(InputError):
        cfg_velocity(vc, 2.0)
