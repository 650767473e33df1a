"""Classifier-free-guided velocity callable over `ShapeDiT` for the solvers in `flow/`.

Time convention as Hunyuan3D-2.1 (reference §5): t = 0 noise, t = 1 data, v = data − noise; the DiT
takes t raw. Latent scaling (× scale_factor) is NOT done here: x is already in DiT space.
"""

from __future__ import annotations

from typing import Optional, Union

import torch
from torch import nn

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError


class GuidedVelocity:
    """v(x, t) = v_u + w·(v_c − v_u), with v_u the DiT at an all-zero context (reference §4.3, §5.4).

    `w == 1` evaluates only the conditional branch; otherwise cond and uncond run batched in one forward,
    rows ordered [cond ; uncond] as upstream. `nfe` counts DiT forward calls, `rows` the batch rows run.
    """

    def __init__(self, dit: nn.Module, context: torch.Tensor, guidance: float = 5.0) -> None:
        if context.ndim == 2:
            context = context.unsqueeze(0)
        check_shape(context, "[B, L, D]", "context")
        self.dit = dit
        self.context = context
        self.guidance = float(guidance)
        self.nfe = 0
        self.rows = 0

    @torch.no_grad()
    def __call__(
        self, x: torch.Tensor, t: Union[float, torch.Tensor], cond: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """x `[B, T, C]` or `[T, C]`, t a float (or 0-d / `[B]` tensor) in [0, 1] -> velocity, same shape and dtype.

        `cond` optionally replaces the stored context for this call (`[B, L, D]` or `[L, D]`).
        """
        squeeze = x.ndim == 2
        xb = x.unsqueeze(0) if squeeze else x
        check_shape(xb, "[B, T, C]", "x")
        b = xb.shape[0]
        ctx = self.context if cond is None else (cond.unsqueeze(0) if cond.ndim == 2 else cond)
        if ctx.shape[0] == 1 and b > 1:
            ctx = ctx.expand(b, -1, -1)
        if ctx.shape[0] != b:
            raise InputError(f"context: batch {ctx.shape[0]} does not match x batch {b}")
        tt = torch.as_tensor(t, dtype=torch.float32, device=xb.device)
        tt = tt.expand(b) if tt.ndim == 0 else tt
        check_shape(tt, f"[{b}]", "t")
        ctx = ctx.to(xb.device)
        if self.guidance == 1.0:
            v = self.dit(xb, tt, ctx)
            self.nfe += 1
            self.rows += b
        else:
            out = self.dit(torch.cat([xb, xb]), torch.cat([tt, tt]), torch.cat([ctx, torch.zeros_like(ctx)]))
            self.nfe += 1
            self.rows += 2 * b
            v_c, v_u = out[:b].float(), out[b:].float()  # the guidance combination in float32
            v = v_u + self.guidance * (v_c - v_u)
        v = v.to(x.dtype)
        return v[0] if squeeze else v


def make_velocity(dit: nn.Module, context: torch.Tensor, guidance: float = 5.0) -> GuidedVelocity:
    """`v(x [B, T, C] or [T, C], t float) -> same shape`, CFG weight `guidance` (1 = conditional only)."""
    return GuidedVelocity(dit, context, guidance)
