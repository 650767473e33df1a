"""Matches facebookresearch/vggt/vggt/layers/attention.py@e569633 (keys `qkv`, `proj`, `q_norm`, `k_norm`).

Multi-head self-attention with optional per-head q/k LayerNorm and 2D RoPE.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from rpg_cli.models.vggt.layers.rope import RotaryPositionEmbedding2D


class Attention(nn.Module):
    """`[B, N, C] -> [B, N, C]`; `pos [B, N, 2]` integer (row, col) when RoPE is on."""

    def __init__(self, dim: int, num_heads: int = 8, qkv_bias: bool = True, proj_bias: bool = True,
                 norm_layer: type[nn.Module] = nn.LayerNorm, qk_norm: bool = False,
                 rope: RotaryPositionEmbedding2D | None = None) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q = self.rope(q, pos)
            k = self.rope(k, pos)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, c))
