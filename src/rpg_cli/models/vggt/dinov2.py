"""Matches facebookresearch/vggt/vggt/layers/vision_transformer.py@e569633 (keys `cls_token`, `pos_embed`,
`register_tokens`, `mask_token`, `patch_embed.proj.*`, `blocks.{i}.*` (block_chunks = 0), `norm.*`).

DINOv2 vision transformer with register tokens: the aggregator's patch embedding.

Input: images `[N, 3, H, W]`, already ImageNet-normalised, H and W multiples of `patch_size`.
Token order: cls, registers, patches (row-major). LayerNorm eps 1e-6 throughout.
"""

from __future__ import annotations

import math
from functools import partial

import torch
from torch import nn
from torch.nn import functional as F

from rpg_cli.models.vggt.layers.block import Block
from rpg_cli.models.vggt.layers.mlp import Mlp, SwiGLUFFNFused
from rpg_cli.models.vggt.layers.patch_embed import PatchEmbed

_FFN = {"mlp": Mlp, "swiglu": SwiGLUFFNFused, "swiglufused": SwiGLUFFNFused}

# The aggregator's named ViTs (upstream vit_small/base/large/giant2 factories).
VIT_VARIANTS: dict[str, dict] = {
    "dinov2_vits14_reg": dict(embed_dim=384, depth=12, num_heads=6, mlp_ratio=4),
    "dinov2_vitb14_reg": dict(embed_dim=768, depth=12, num_heads=12, mlp_ratio=4),
    "dinov2_vitl14_reg": dict(embed_dim=1024, depth=24, num_heads=16, mlp_ratio=4),
    "dinov2_vitg2_reg": dict(embed_dim=1536, depth=40, num_heads=24, mlp_ratio=4, ffn_layer="swiglufused"),
}


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT (features mode). `forward(x [N, 3, H, W]) -> dict` with `x_norm_patchtokens [N, n, C]`,
    `x_norm_clstoken [N, C]`, `x_norm_regtokens [N, R, C]`, `x_prenorm [N, 1 + R + n, C]`.

    Constructor arguments are the upstream keyword arguments; dropout/drop-path ones are accepted and
    ignored (inference only). Only `block_chunks = 0` (flat `blocks.{i}`) is supported.
    """

    def __init__(self, img_size: int = 224, patch_size: int = 16, in_chans: int = 3, embed_dim: int = 768,
                 depth: int = 12, num_heads: int = 12, mlp_ratio: float = 4.0, qkv_bias: bool = True,
                 ffn_bias: bool = True, proj_bias: bool = True, drop_path_rate: float = 0.0,
                 drop_path_uniform: bool = False, init_values: float | None = None, ffn_layer: str = "mlp",
                 block_chunks: int = 1, num_register_tokens: int = 0, interpolate_antialias: bool = False,
                 interpolate_offset: float = 0.1, qk_norm: bool = False) -> None:
        super().__init__()
        if block_chunks not in (0, 1):
            raise ValueError(f"block_chunks={block_chunks}: only flat blocks (0 or 1 chunk) are supported")
        if ffn_layer not in _FFN:
            raise ValueError(f"Unknown ffn_layer: {ffn_layer}")
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        self.interpolate_antialias = interpolate_antialias
        self.interpolate_offset = interpolate_offset
        self.patch_embed = PatchEmbed(img_size, patch_size, in_chans, embed_dim)
        num_patches = (img_size // patch_size) ** 2
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, num_patches + 1, embed_dim))
        self.register_tokens = (nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
                                if num_register_tokens else None)
        norm = partial(nn.LayerNorm, eps=1e-6)
        self.blocks = nn.ModuleList([
            Block(embed_dim, num_heads, mlp_ratio=mlp_ratio, qkv_bias=qkv_bias, proj_bias=proj_bias,
                  ffn_bias=ffn_bias, init_values=init_values, norm_layer=norm, ffn_layer=_FFN[ffn_layer],
                  qk_norm=qk_norm)
            for _ in range(depth)])
        self.norm = norm(embed_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim), requires_grad=False)

    def interpolate_pos_encoding(self, num_patches: int, height: int, width: int, dtype: torch.dtype) -> torch.Tensor:
        """Position table `[1, 1 + n, C]` for an `height x width` pixel input (rows = H/p, cols = W/p)."""
        stored = self.pos_embed.shape[1] - 1
        if num_patches == stored and height == width:
            return self.pos_embed
        table = self.pos_embed.float()
        cls_pos, patch_pos = table[:, :1], table[:, 1:]
        dim = table.shape[-1]
        m = int(math.sqrt(stored))
        if m * m != stored:
            raise ValueError(f"pos_embed holds {stored} patches, not a square grid")
        rows, cols = height // self.patch_size, width // self.patch_size
        grid = patch_pos.reshape(1, m, m, dim).permute(0, 3, 1, 2)
        if self.interpolate_offset:
            scale = ((rows + self.interpolate_offset) / m, (cols + self.interpolate_offset) / m)
            grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", antialias=self.interpolate_antialias)
        else:
            grid = F.interpolate(grid, size=(rows, cols), mode="bicubic", antialias=self.interpolate_antialias)
        if tuple(grid.shape[-2:]) != (rows, cols):
            raise ValueError(f"position table resized to {tuple(grid.shape[-2:])}, expected {(rows, cols)}")
        patch_pos = grid.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat((cls_pos, patch_pos), dim=1).to(dtype)

    def prepare_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """`[N, 3, H, W] -> [N, 1 + R + n, C]`: patchify, cls, + position table, registers after cls."""
        n, _, h, w = x.shape
        tokens = self.patch_embed(x)
        tokens = torch.cat((self.cls_token.expand(n, -1, -1), tokens), dim=1)
        tokens = tokens + self.interpolate_pos_encoding(tokens.shape[1] - 1, h, w, tokens.dtype)
        if self.register_tokens is not None:
            tokens = torch.cat((tokens[:, :1], self.register_tokens.expand(n, -1, -1), tokens[:, 1:]), dim=1)
        return tokens

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        tokens = self.prepare_tokens(x)
        for blk in self.blocks:
            tokens = blk(tokens)
        normed = self.norm(tokens)
        r = self.num_register_tokens
        return {
            "x_norm_clstoken": normed[:, 0],
            "x_norm_regtokens": normed[:, 1:r + 1],
            "x_norm_patchtokens": normed[:, r + 1:],
            "x_prenorm": tokens,
        }


def build_vit(name: str, img_size: int, patch_size: int, num_register_tokens: int,
              interpolate_antialias: bool = True, interpolate_offset: float = 0.0, block_chunks: int = 0,
              init_values: float = 1.0) -> DinoVisionTransformer:
    """The aggregator's named ViT (`dinov2_vit{s,b,l}14_reg`, `dinov2_vitg2_reg`)."""
    if name not in VIT_VARIANTS:
        raise ValueError(f"Unknown patch_embed: {name} (expected 'conv' or one of {sorted(VIT_VARIANTS)})")
    return DinoVisionTransformer(img_size=img_size, patch_size=patch_size, num_register_tokens=num_register_tokens,
                                 interpolate_antialias=interpolate_antialias, interpolate_offset=interpolate_offset,
                                 block_chunks=block_chunks, init_values=init_values, **VIT_VARIANTS[name])
