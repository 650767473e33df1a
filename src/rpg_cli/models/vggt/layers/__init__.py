"""Generic VGGT building blocks (DINOv2-style block, attention with qk-norm and 2D RoPE, MLPs)."""

from rpg_cli.models.vggt.layers.attention import Attention
from rpg_cli.models.vggt.layers.block import Block
from rpg_cli.models.vggt.layers.layer_scale import LayerScale
from rpg_cli.models.vggt.layers.mlp import Mlp, SwiGLUFFNFused
from rpg_cli.models.vggt.layers.patch_embed import PatchEmbed
from rpg_cli.models.vggt.layers.rope import PositionGetter, RotaryPositionEmbedding2D

__all__ = ["Attention", "Block", "LayerScale", "Mlp", "SwiGLUFFNFused", "PatchEmbed", "PositionGetter",
           "RotaryPositionEmbedding2D"]
