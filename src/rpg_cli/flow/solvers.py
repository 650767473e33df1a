"""Stateless flow-ODE solvers: sampling (noise -> data) and its inversion (data -> noise).

Time convention (Hunyuan3D-2.1): t = 0 is noise, t = 1 is data, the velocity is v = data − noise, so
dx/dt = v(x, t). A grid `ts` is increasing, `uniform_grid(n) = linspace(0, 1, n + 1)`; `sample`
integrates ts[0] -> ts[-1] (noise to data), `invert` the same grid reversed (data to noise), i.e. the
step of signed length h = t_next − t is negative there. `velocity(x, t)` is any callable (the caller
binds the conditioning and guidance); it is called with `t` as a python float.

Orders (one step from t to t_next, h = t_next − t):
- 1, Euler: x + h·v(x, t). 1 evaluation.
- 2, RF-Solver (method.md §2, midpoint form): v₀ = v(x, t); x_mid = x + (h/2)·v₀;
  v_mid = v(x_mid, t + h/2); v′ = (v_mid − v₀)/(h/2); x + h·v₀ + (h²/2)·v′. 2 evaluations.
- 3, Kutta's third-order Runge-Kutta, nodes t, t + h/2, t + h:
  k₁ = v(x, t); k₂ = v(x + (h/2)·k₁, t + h/2); k₃ = v(x − h·k₁ + 2h·k₂, t + h);
  x + (h/6)·(k₁ + 4k₂ + k₃). 3 evaluations. Third order (verified in tests/test_solvers.py).
A solve over N intervals costs order·N network evaluations (NFE). Everything is float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from rpg_cli.errors import InputError

Velocity = Callable[[torch.Tensor, float], torch.Tensor]
ORDERS = (1, 2, 3)


@dataclass(frozen=True)
class SolveResult:
    """x: the end state (same shape as the start), nfe: number of velocity evaluations."""

    x: torch.Tensor
    nfe: int


def uniform_grid(n: int) -> torch.Tensor:
    """-> [n + 1] float32 linspace(0, 1, n + 1): n intervals from noise (0) to data (1)."""
    if int(n) < 1:
        raise InputError(f"--steps: must be >= 1, got {n}")
    return torch.linspace(0.0, 1.0, int(n) + 1, dtype=torch.float32)


def euler_step(x: torch.Tensor, v: torch.Tensor, t: float, t_next: float) -> torch.Tensor:
    """x [...], v [...] -> x + (t_next − t)·v."""
    return x + (float(t_next) - float(t)) * v


def _v(velocity: Velocity, x: torch.Tensor, t: float) -> torch.Tensor:
    out = velocity(x, t)
    if out.shape != x.shape:
        raise InputError(f"velocity: returned shape {list(out.shape)} for input {list(x.shape)}")
    return out.to(torch.float32)


def taylor_step(velocity: Velocity, x: torch.Tensor, t: float, t_next: float, order: int = 2) -> torch.Tensor:
    """x [...] at time t -> x [...] at t_next (either direction) with the scheme of `order` (1, 2, 3)."""
    t, t_next = float(t), float(t_next)
    h = t_next - t
    x = x.to(torch.float32)
    if order == 1:
        return euler_step(x, _v(velocity, x, t), t, t_next)
    if order == 2:
        v0 = _v(velocity, x, t)
        x_mid = x + (h / 2) * v0
        v_mid = _v(velocity, x_mid, t + h / 2)
        dv = (v_mid - v0) / (h / 2)
        return x + h * v0 + (h * h / 2) * dv
    if order == 3:
        k1 = _v(velocity, x, t)
        k2 = _v(velocity, x + (h / 2) * k1, t + h / 2)
        k3 = _v(velocity, x + h * (2 * k2 - k1), t_next)
        return x + (h / 6) * (k1 + 4 * k2 + k3)
    raise InputError(f"--order: must be one of {list(ORDERS)}, got {order}")


def _check_grid(ts: torch.Tensor) -> list[float]:
    ts = torch.as_tensor(ts, dtype=torch.float64).detach().cpu()
    if ts.dim() != 1 or ts.numel() < 2:
        raise InputError(f"ts: need a 1-D time grid of >= 2 entries, got shape {list(ts.shape)}")
    if not bool(torch.isfinite(ts).all()):
        raise InputError("ts: contains NaN or infinite values")
    if not bool((ts[1:] > ts[:-1]).all()):
        raise InputError("ts: must be strictly increasing (t = 0 noise -> t = 1 data)")
    return [float(t) for t in ts]


def solve(
    velocity: Velocity,
    x: torch.Tensor,
    times: list[float],
    order: int = 2,
    callback: Callable[[int, int], None] | None = None,
) -> SolveResult:
    """x [...] at times[0] -> SolveResult(x at times[-1], nfe), stepping through `times` in order."""
    if order not in ORDERS:
        raise InputError(f"--order: must be one of {list(ORDERS)}, got {order}")
    x = x.to(torch.float32)
    if not bool(torch.isfinite(x).all()):
        raise InputError("x: contains NaN or infinite values")
    n = len(times) - 1
    for i in range(n):
        x = taylor_step(velocity, x, times[i], times[i + 1], order)
        if callback is not None:
            callback(i + 1, n)
    return SolveResult(x=x, nfe=order * n)


def sample(
    velocity: Velocity,
    x_noise: torch.Tensor,
    ts: torch.Tensor,
    order: int = 2,
    callback: Callable[[int, int], None] | None = None,
    return_nfe: bool = False,
) -> torch.Tensor | SolveResult:
    """x_noise [...] at t = ts[0] -> x_data [...] at t = ts[-1] (increasing grid, noise to data).

    Returns the tensor, or `SolveResult(x_data, nfe)` when `return_nfe`; nfe = order·(len(ts) − 1).
    `callback(i, n)` is called after step i of n.
    """
    res = solve(velocity, x_noise, _check_grid(ts), order, callback)
    return res if return_nfe else res.x


def invert(
    velocity: Velocity,
    x_data: torch.Tensor,
    ts: torch.Tensor,
    order: int = 2,
    callback: Callable[[int, int], None] | None = None,
    return_nfe: bool = False,
) -> torch.Tensor | SolveResult:
    """x_data [...] at t = ts[-1] -> x_noise [...] at t = ts[0]: the same increasing grid, reversed.

    Returns the tensor, or `SolveResult(x_noise, nfe)` when `return_nfe`.
    """
    res = solve(velocity, x_data, _check_grid(ts)[::-1], order, callback)
    return res if return_nfe else res.x
