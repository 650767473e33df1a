"""Classifier-free guidance as a velocity wrapper (model-agnostic: flow/ never imports models/).

Hunyuan3D-2.1's formula: v̂ = v_u + w·(v_c − v_u). With w == 1 this is v_c, and only the
conditional branch is evaluated (one network evaluation instead of two).
"""

from __future__ import annotations

from typing import Callable

import torch

from rpg_cli.errors import InputError

Velocity = Callable[[torch.Tensor, "float | torch.Tensor"], torch.Tensor]


def combine_guidance(v_cond: torch.Tensor, v_uncond: torch.Tensor, guidance: float) -> torch.Tensor:
    """[...], [...] -> [...]: v_u + w·(v_c − v_u)."""
    if v_cond.shape != v_uncond.shape:
        raise InputError(f"guidance: cond/uncond shapes differ {list(v_cond.shape)} vs {list(v_uncond.shape)}")
    return v_uncond + float(guidance) * (v_cond - v_uncond)


def cfg_velocity(
    velocity_cond: Velocity,
    guidance: float,
    velocity_uncond: Velocity | None = None,
    velocity_both: Callable[..., tuple[torch.Tensor, torch.Tensor]] | None = None,
) -> Velocity:
    """-> velocity(x, t) = v_u + w·(v_c − v_u), for the solvers of `rpg_cli.flow.solvers`.

    `velocity_cond(x, t)` is the conditional branch. For w != 1 give either `velocity_uncond(x, t)`
    (two calls) or `velocity_both(x, t) -> (v_cond, v_uncond)` (one batched model call, preferred).
    w == 1 returns `velocity_cond` itself: the unconditional branch is never evaluated.
    """
    w = float(guidance)
    if not w == w or w in (float("inf"), float("-inf")):
        raise InputError(f"--guidance: must be finite, got {guidance}")
    if w == 1.0:
        return velocity_cond
    if velocity_both is not None:
        def guided_both(x: torch.Tensor, t: float | torch.Tensor) -> torch.Tensor:
            v_c, v_u = velocity_both(x, t)
            return combine_guidance(v_c, v_u, w)
        return guided_both
    if velocity_uncond is None:
        raise InputError(f"--guidance: {w} != 1 needs an unconditional velocity")

    def guided(x: torch.Tensor, t: float | torch.Tensor) -> torch.Tensor:
        return combine_guidance(velocity_cond(x, t), velocity_uncond(x, t), w)
    return guided
