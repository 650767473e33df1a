"""Matches facebookresearch/vggt/vggt/layers/layer_scale.py@e569633 (key `gamma`).

LayerScale: `x * gamma` with a learned per-channel `gamma [C]`.
"""

from __future__ import annotations

import torch
from torch import nn


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma
