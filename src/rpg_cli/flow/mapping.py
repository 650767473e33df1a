"""Confidence -> interpolation weight α mappings (method.md §3, "Mapping functions").

Every mapping takes the per-query-token confidences c [Q] of ONE sample and returns α [Q] in [0, 1]
(α = 1 keeps the inverted noise, α = 0 replaces it by random noise).
"""

from __future__ import annotations

from typing import Callable

import torch

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError


def _check_c(c: torch.Tensor) -> torch.Tensor:
    check_shape(c, "[Q]", "confidence")
    c = torch.as_tensor(c).to(torch.float32)
    if not bool(torch.isfinite(c).all()):
        raise InputError("confidence: contains NaN or infinite values")
    return c


def linear_alpha(c: torch.Tensor, c_min: float = 0.5, c_max: float = 1.0) -> torch.Tensor:
    """[Q] -> [Q]: α = c̃·(c_max − c_min) + c_min, c̃ = (c − min c)/(max c − min c) over this sample.

    c̃ = 1 for every token when max c == min c (so a cloud without confidence gives α = c_max).
    """
    c = _check_c(c)
    if not 0.0 <= c_min <= c_max <= 1.0:
        raise InputError(f"--c-min: need 0 <= c_min <= c_max <= 1, got c_min={c_min}, c_max={c_max}")
    if c.numel() == 0:
        return c.clone()
    lo, hi = c.min(), c.max()
    if float(hi - lo) <= 0.0:
        ct = torch.ones_like(c)
    else:
        ct = (c - lo) / (hi - lo)
    return (ct * (c_max - c_min) + c_min).clamp_(0.0, 1.0)


def sigmoid_alpha(c: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """[Q] -> [Q]: zero-anchored sigmoid α = 2σ(s·c) − 1 = tanh(s·c/2), clipped to [0, 1]."""
    c = _check_c(c)
    if not scale > 0:
        raise InputError(f"--scale: must be > 0, got {scale}")
    return torch.tanh(scale * c / 2.0).clamp_(0.0, 1.0)


def exp_alpha(c: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """[Q] -> [Q]: α = 1 − exp(−s·c), clipped to [0, 1]."""
    c = _check_c(c)
    if not scale > 0:
        raise InputError(f"--scale: must be > 0, got {scale}")
    return (1.0 - torch.exp(-scale * c)).clamp_(0.0, 1.0)


MAPPINGS: dict[str, Callable[..., torch.Tensor]] = {
    "linear": linear_alpha,
    "sigmoid": sigmoid_alpha,
    "exp": exp_alpha,
}


def map_confidence(
    c: torch.Tensor, mapping: str = "linear", c_min: float = 0.5, scale: float = 1.0
) -> torch.Tensor:
    """[Q] -> α [Q] with the named mapping (`linear` uses `c_min`, the others `scale`)."""
    if mapping not in MAPPINGS:
        raise InputError(f"--mapping: unknown mapping {mapping!r}, choose from {sorted(MAPPINGS)}")
    if mapping == "linear":
        return linear_alpha(c, c_min=c_min)
    return MAPPINGS[mapping](c, scale=scale)
