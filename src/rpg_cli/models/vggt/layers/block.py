"""Matches facebookresearch/vggt/vggt/layers/block.py@e569633 (keys `norm1`, `attn.*`, `ls1.gamma`, `norm2`,
`mlp.*`, `ls2.gamma`).

Pre-norm transformer block with LayerScale (DINOv2 style), used by the ViT, the aggregator and the camera head.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from rpg_cli.models.vggt.layers.attention import Attention
from rpg_cli.models.vggt.layers.layer_scale import LayerScale
from rpg_cli.models.vggt.layers.mlp import Mlp
from rpg_cli.models.vggt.layers.rope import RotaryPositionEmbedding2D


class Block(nn.Module):
    """`[B, N, C] -> [B, N, C]`: x + ls1(attn(norm1(x), pos)), then x + ls2(mlp(norm2(x))).

    `norm_layer` defaults to `nn.LayerNorm` (eps 1e-5); the DINOv2 ViT passes eps 1e-6. With
    `init_values` falsy the LayerScales are identities (no keys).
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, qkv_bias: bool = True,
                 proj_bias: bool = True, ffn_bias: bool = True, init_values: float | None = None,
                 norm_layer: Callable[[int], nn.Module] = nn.LayerNorm,
                 ffn_layer: Callable[..., nn.Module] = Mlp, qk_norm: bool = False,
                 rope: RotaryPositionEmbedding2D | None = None) -> None:
        super().__init__()
        self.norm1 = norm_layer(dim)
        self.attn = Attention(dim, num_heads=num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias,
                              qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = norm_layer(dim)
        self.mlp = ffn_layer(in_features=dim, hidden_features=int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos))
        return x + self.ls2(self.mlp(self.norm2(x)))
