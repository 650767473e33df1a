"""Matches facebookresearch/vggt/vggt/layers/rope.py@e569633 (module has no state-dict keys).

2D rotary position embedding of the aggregator's attention (no parameters).

Positions are integer (row, col) pairs; the first half of each head's channels is rotated by the
row, the second half by the column, each in "rotate-half" layout with base frequency `frequency`.
"""

from __future__ import annotations

import torch
from torch import nn


class PositionGetter:
    """Integer patch positions `[B, h*w, 2]` as (row, col), row-major, cached per grid size."""

    def __init__(self) -> None:
        self._cache: dict[tuple[int, int, str], torch.Tensor] = {}

    def __call__(self, batch_size: int, height: int, width: int, device: torch.device) -> torch.Tensor:
        key = (height, width, str(device))
        if key not in self._cache:
            rows = torch.arange(height, device=device)
            cols = torch.arange(width, device=device)
            self._cache[key] = torch.cartesian_prod(rows, cols)
        return self._cache[key].view(1, height * width, 2).expand(batch_size, -1, -1).clone()


class RotaryPositionEmbedding2D(nn.Module):
    """Apply 2D RoPE to q or k `[B, heads, N, D]` given positions `[B, N, 2]` (row, col)."""

    def __init__(self, frequency: float = 100.0, scaling_factor: float = 1.0) -> None:
        super().__init__()
        self.base_frequency = frequency
        self.scaling_factor = scaling_factor

    def _tables(self, dim: int, length: int, device: torch.device, dtype: torch.dtype):
        inv_freq = 1.0 / (self.base_frequency ** (torch.arange(0, dim, 2, device=device).float() / dim))
        # angles, cos and sin in float32; only the tables are cast (bf16 angles would be off by ~0.1 rad)
        angles = torch.outer(torch.arange(length, device=device, dtype=inv_freq.dtype), inv_freq)
        angles = torch.cat((angles, angles), dim=-1)
        return angles.cos().to(dtype), angles.sin().to(dtype)

    @staticmethod
    def _rotate_half(x: torch.Tensor) -> torch.Tensor:
        d = x.shape[-1] // 2
        return torch.cat((-x[..., d:], x[..., :d]), dim=-1)

    def _rope_1d(self, x: torch.Tensor, pos: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        c = nn.functional.embedding(pos, cos)[:, None]
        s = nn.functional.embedding(pos, sin)[:, None]
        return x * c + self._rotate_half(x) * s

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        half = tokens.shape[-1] // 2
        length = int(positions.max()) + 1
        cos, sin = self._tables(half, length, tokens.device, tokens.dtype)
        rows, cols = tokens.chunk(2, dim=-1)
        rows = self._rope_1d(rows, positions[..., 0], cos, sin)
        cols = self._rope_1d(cols, positions[..., 1], cos, sin)
        return torch.cat((rows, cols), dim=-1)
