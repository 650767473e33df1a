"""Matches facebookresearch/vggt/vggt/layers/mlp.py@e569633 and vggt/layers/swiglu_ffn.py@e569633.

Feed-forward layers: plain GELU `Mlp` (fc1, fc2) and DINOv2's `SwiGLUFFNFused` (w12, w3).
"""

from __future__ import annotations

import torch
from torch import nn


class Mlp(nn.Module):
    """`[..., in] -> [..., out]`: fc1, exact GELU, fc2."""

    def __init__(self, in_features: int, hidden_features: int | None = None, out_features: int | None = None,
                 bias: bool = True) -> None:
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class SwiGLUFFNFused(nn.Module):
    """`[..., in] -> [..., out]`: SwiGLU with the hidden width rounded as DINOv2's fused variant (2/3, multiple of 8)."""

    def __init__(self, in_features: int, hidden_features: int | None = None, out_features: int | None = None,
                 bias: bool = True) -> None:
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        hidden_features = (int(hidden_features * 2 / 3) + 7) // 8 * 8
        self.w12 = nn.Linear(in_features, 2 * hidden_features, bias=bias)
        self.w3 = nn.Linear(hidden_features, out_features, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(nn.functional.silu(a) * b)
