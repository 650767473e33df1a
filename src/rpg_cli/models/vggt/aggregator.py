"""Matches facebookresearch/vggt/vggt/models/aggregator.py@e569633 (keys `camera_token`, `register_token`,
`patch_embed.*`, `frame_blocks.{i}.*`, `global_blocks.{i}.*`; the ImageNet mean/std buffers are
non-persistent).

VGGT aggregator: DINOv2 patch tokens + camera/register tokens, alternating frame and global attention.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from rpg_cli.models.vggt.dinov2 import VIT_VARIANTS, DinoVisionTransformer, build_vit
from rpg_cli.models.vggt.layers.block import Block
from rpg_cli.models.vggt.layers.patch_embed import PatchEmbed
from rpg_cli.models.vggt.layers.rope import PositionGetter, RotaryPositionEmbedding2D

_RESNET_MEAN = (0.485, 0.456, 0.406)
_RESNET_STD = (0.229, 0.224, 0.225)


def slice_expand_and_flatten(token: torch.Tensor, batch: int, frames: int) -> torch.Tensor:
    """`[1, 2, X, C] -> [B*S, X, C]`: slot 0 for frame 0 of every scene, slot 1 for frames 1..S-1."""
    first = token[:, 0:1].expand(batch, 1, *token.shape[2:])
    others = token[:, 1:2].expand(batch, frames - 1, *token.shape[2:])
    return torch.cat([first, others], dim=1).reshape(batch * frames, *token.shape[2:])


class Aggregator(nn.Module):
    """Alternating-attention trunk.

    `patch_embed` is `"conv"` (bare patchify conv), one of the named DINOv2 register ViTs
    (`dinov2_vitl14_reg` for VGGT-1B, `dinov2_vit{s,b}14_reg`, `dinov2_vitg2_reg`), or `"dinov2"` with
    `patch_embed_kwargs` = the `DinoVisionTransformer` keyword arguments (a custom-size ViT, as the tiny
    golden model). The other arguments are the upstream ones.
    """

    def __init__(self, img_size: int = 518, patch_size: int = 14, embed_dim: int = 1024, depth: int = 24,
                 num_heads: int = 16, mlp_ratio: float = 4.0, num_register_tokens: int = 4,
                 qkv_bias: bool = True, proj_bias: bool = True, ffn_bias: bool = True,
                 patch_embed: str = "dinov2_vitl14_reg", aa_order: Sequence[str] = ("frame", "global"),
                 aa_block_size: int = 1, qk_norm: bool = True, rope_freq: float = 100,
                 init_values: float = 0.01, patch_embed_kwargs: dict | None = None) -> None:
        super().__init__()
        if depth % aa_block_size != 0:
            raise ValueError(f"depth ({depth}) must be divisible by aa_block_size ({aa_block_size})")
        if sorted(set(aa_order)) != ["frame", "global"] or len(aa_order) != 2:
            raise ValueError(f"aa_order must hold 'frame' and 'global' once each, got {list(aa_order)}")
        self.patch_size = patch_size
        self.depth = depth
        self.aa_order = tuple(aa_order)
        self.aa_block_size = aa_block_size
        self.patch_embed_kind = patch_embed
        self._build_patch_embed(patch_embed, img_size, patch_size, num_register_tokens, embed_dim,
                                patch_embed_kwargs)
        self.rope = RotaryPositionEmbedding2D(frequency=rope_freq) if rope_freq > 0 else None
        self.position_getter = PositionGetter() if self.rope is not None else None

        def make_blocks() -> nn.ModuleList:
            return nn.ModuleList([
                Block(embed_dim, num_heads, mlp_ratio=mlp_ratio, qkv_bias=qkv_bias, proj_bias=proj_bias,
                      ffn_bias=ffn_bias, init_values=init_values, qk_norm=qk_norm, rope=self.rope)
                for _ in range(depth)])

        self.frame_blocks = make_blocks()
        self.global_blocks = make_blocks()
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, embed_dim))
        self.register_token = nn.Parameter(torch.zeros(1, 2, num_register_tokens, embed_dim))
        if not self.camera_token.is_meta:  # a meta build (from_pretrained) has nothing to draw; there the
            # first random op on meta tensors costs seconds of torch's lazy decomposition set-up
            nn.init.normal_(self.camera_token, std=1e-6)  # as upstream; loaded checkpoints overwrite both
            nn.init.normal_(self.register_token, std=1e-6)
        self.patch_start_idx = 1 + num_register_tokens
        self.reset_buffers()

    def reset_buffers(self, device: torch.device | str | None = None) -> None:
        """(Re)create the non-persistent ImageNet mean/std buffers `[1, 1, 3, 1, 1]` (e.g. after a meta-device build)."""
        self.register_buffer("_resnet_mean", torch.tensor(_RESNET_MEAN, device=device).view(1, 1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(_RESNET_STD, device=device).view(1, 1, 3, 1, 1),
                             persistent=False)

    def _build_patch_embed(self, kind: str, img_size: int, patch_size: int, num_register_tokens: int,
                           embed_dim: int, kwargs: dict | None) -> None:
        if kind == "conv":
            self.patch_embed = PatchEmbed(img_size=img_size, patch_size=patch_size, in_chans=3, embed_dim=embed_dim)
            return
        if kind == "dinov2":
            if not kwargs:
                raise ValueError("patch_embed='dinov2' needs patch_embed_kwargs (DinoVisionTransformer arguments)")
            width = int(kwargs.get("embed_dim", 768))
        elif kind in VIT_VARIANTS:
            width = VIT_VARIANTS[kind]["embed_dim"]
        else:
            raise ValueError(f"Unknown patch_embed: {kind} (expected 'conv', 'dinov2' or one of {sorted(VIT_VARIANTS)})")
        if width != embed_dim:
            raise ValueError(f"patch_embed {kind!r} width {width} != aggregator embed_dim {embed_dim}")
        if kind == "dinov2":
            self.patch_embed = DinoVisionTransformer(**kwargs)
        else:
            self.patch_embed = build_vit(kind, img_size, patch_size, num_register_tokens, **(kwargs or {}))

    def embed_patches(self, images: torch.Tensor) -> torch.Tensor:
        """`[B*S, 3, H, W]` ImageNet-normalised -> patch tokens `[B*S, (H/p)(W/p), C]`."""
        out = self.patch_embed(images)
        return out["x_norm_patchtokens"] if isinstance(out, dict) else out

    def forward(self, images: torch.Tensor, keep_layers: Sequence[int] | None = None
                ) -> tuple[list[torch.Tensor | None], int]:
        """images `[B, S, 3, H, W]` RGB in [0, 1] (H, W multiples of the patch size).

        Returns `(tokens, patch_start_idx)`: `tokens` is a list of `depth` tensors `[B, S, P, 2C]`, element k =
        concat(frame block k output, global block k output), P = patch_start_idx + (H/p)(W/p); per-frame
        token order [camera, registers, patches]. With `keep_layers`, other entries are None (saves memory).
        """
        b, s, c_in, h, w = images.shape
        if c_in != 3:
            raise ValueError(f"Expected 3 input channels, got {c_in}")
        # normalised in float32, then in the weights' dtype (bf16 / fp16 models)
        images = ((images.float() - self._resnet_mean) / self._resnet_std).to(self.camera_token.dtype)
        patch_tokens = self.embed_patches(images.reshape(b * s, c_in, h, w))
        _, n_patch, c = patch_tokens.shape
        camera = slice_expand_and_flatten(self.camera_token, b, s)
        register = slice_expand_and_flatten(self.register_token, b, s)
        tokens = torch.cat([camera, register, patch_tokens], dim=1)
        p = tokens.shape[1]

        pos = None
        if self.rope is not None:
            pos = self.position_getter(b * s, h // self.patch_size, w // self.patch_size, images.device) + 1
            special = torch.zeros(b * s, self.patch_start_idx, 2, device=images.device, dtype=pos.dtype)
            pos = torch.cat([special, pos], dim=1)

        keep = None if keep_layers is None else {k % self.depth for k in keep_layers}
        outputs: list[torch.Tensor | None] = []
        frame_idx = global_idx = 0
        for _ in range(self.depth // self.aa_block_size):
            inter: dict[str, list[torch.Tensor]] = {}
            for kind in self.aa_order:
                blocks = self.frame_blocks if kind == "frame" else self.global_blocks
                start = frame_idx if kind == "frame" else global_idx
                if kind == "frame":
                    tokens = tokens.reshape(b * s, p, c)
                    pos_k = None if pos is None else pos.reshape(b * s, p, 2)
                else:
                    tokens = tokens.reshape(b, s * p, c)
                    pos_k = None if pos is None else pos.reshape(b, s * p, 2)
                inter[kind] = []
                for i in range(start, start + self.aa_block_size):
                    tokens = blocks[i](tokens, pos=pos_k)
                    inter[kind].append(tokens.reshape(b, s, p, c))
                if kind == "frame":
                    frame_idx += self.aa_block_size
                else:
                    global_idx += self.aa_block_size
            for j in range(self.aa_block_size):
                layer = len(outputs)
                if keep is None or layer in keep:
                    outputs.append(torch.cat([inter["frame"][j], inter["global"][j]], dim=-1))
                else:
                    outputs.append(None)
        return outputs, self.patch_start_idx
