"""Matches facebookresearch/vggt/vggt/heads/dpt_head.py@e569633 (keys `norm`, `projects.{0..3}`,
`resize_layers.{0,1,3}`, `scratch.layer{1..4}_rn`, `scratch.refinenet{1..4}.*`, `scratch.output_conv1`,
`scratch.output_conv2.{0,2}`). The design follows Depth-Anything-V2's DPT.

DPT head: dense prediction (depth or point map + confidence) from four aggregator layers.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from rpg_cli.models.vggt.heads.head_act import activate_head
from rpg_cli.models.vggt.heads.utils import create_uv_grid, position_grid_to_embed


class ResidualConvUnit(nn.Module):
    """r = relu(x); r + conv2(relu(conv1(r))). Upstream's in-place ReLU makes the skip add ReLU(x)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, stride=1, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, stride=1, padding=1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        r = F.relu(x)
        return r + self.conv2(F.relu(self.conv1(r)))


class FeatureFusionBlock(nn.Module):
    """out = x0 (+ RCU1(x1)); RCU2; bilinear resize (align_corners, to `size` or ×2); 1×1 out_conv."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.has_residual = has_residual
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, kernel_size=1, stride=1, padding=0, bias=True)

    def forward(self, x0: torch.Tensor, x1: torch.Tensor | None = None,
                size: Sequence[int] | None = None) -> torch.Tensor:
        out = x0
        if self.has_residual and x1 is not None:
            out = out + self.resConfUnit1(x1)
        out = self.resConfUnit2(out)
        if size is None:
            out = F.interpolate(out, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            out = F.interpolate(out, size=tuple(int(v) for v in size), mode="bilinear", align_corners=True)
        return self.out_conv(out)


class DPTHead(nn.Module):
    """`forward(tokens, images [B, S, 3, H, W], patch_start_idx)` -> (pred `[B, S, H, W, output_dim-1]`,
    conf `[B, S, H, W]`); with `feature_only`, features `[B, S, features, H/down, W/down]`.

    Only the image shape is read. Frames are processed independently (chunks of `frames_chunk_size`).
    """

    def __init__(self, dim_in: int, patch_size: int = 14, output_dim: int = 4, activation: str = "inv_log",
                 conf_activation: str = "expp1", features: int = 256,
                 out_channels: Sequence[int] = (256, 512, 1024, 1024),
                 intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23), pos_embed: bool = True,
                 feature_only: bool = False, down_ratio: int = 1) -> None:
        super().__init__()
        if len(out_channels) != 4 or len(intermediate_layer_idx) != 4:
            raise ValueError("DPTHead needs four out_channels and four intermediate_layer_idx")
        self.patch_size = patch_size
        self.activation = activation
        self.conf_activation = conf_activation
        self.pos_embed = pos_embed
        self.feature_only = feature_only
        self.down_ratio = down_ratio
        self.intermediate_layer_idx = tuple(int(i) for i in intermediate_layer_idx)
        oc = [int(c) for c in out_channels]
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList([nn.Conv2d(dim_in, c, kernel_size=1, stride=1, padding=0) for c in oc])
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4, padding=0),
            nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2, padding=0),
            nn.Identity(),
            nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
        ])
        scratch = nn.Module()
        for i, c in enumerate(oc, start=1):
            setattr(scratch, f"layer{i}_rn", nn.Conv2d(c, features, kernel_size=3, stride=1, padding=1, bias=False))
        scratch.refinenet1 = FeatureFusionBlock(features)
        scratch.refinenet2 = FeatureFusionBlock(features)
        scratch.refinenet3 = FeatureFusionBlock(features)
        scratch.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        if feature_only:
            scratch.output_conv1 = nn.Conv2d(features, features, kernel_size=3, stride=1, padding=1)
        else:
            scratch.output_conv1 = nn.Conv2d(features, features // 2, kernel_size=3, stride=1, padding=1)
            scratch.output_conv2 = nn.Sequential(
                nn.Conv2d(features // 2, 32, kernel_size=3, stride=1, padding=1),
                nn.ReLU(),
                nn.Conv2d(32, output_dim, kernel_size=1, stride=1, padding=0),
            )
        self.scratch = scratch

    def _apply_pos_embed(self, x: torch.Tensor, width: int, height: int, ratio: float = 0.1) -> torch.Tensor:
        grid = create_uv_grid(x.shape[-1], x.shape[-2], aspect_ratio=width / height, dtype=x.dtype, device=x.device)
        emb = position_grid_to_embed(grid, x.shape[1]) * ratio
        return x + emb.permute(2, 0, 1)[None].to(x.dtype)

    def _fuse(self, feats: list[torch.Tensor]) -> torch.Tensor:
        l1, l2, l3, l4 = (getattr(self.scratch, f"layer{i}_rn")(f) for i, f in enumerate(feats, start=1))
        out = self.scratch.refinenet4(l4, size=l3.shape[2:])
        out = self.scratch.refinenet3(out, l3, size=l2.shape[2:])
        out = self.scratch.refinenet2(out, l2, size=l1.shape[2:])
        out = self.scratch.refinenet1(out, l1)
        return self.scratch.output_conv1(out)

    def _forward_frames(self, tokens: list[torch.Tensor], height: int, width: int, patch_start_idx: int,
                        f0: int, f1: int):
        ph, pw = height // self.patch_size, width // self.patch_size
        feats = []
        for i, layer in enumerate(self.intermediate_layer_idx):
            x = tokens[layer][:, f0:f1, patch_start_idx:]
            b, s = x.shape[:2]
            x = self.norm(x.reshape(b * s, -1, x.shape[-1]))
            x = x.permute(0, 2, 1).reshape(b * s, x.shape[-1], ph, pw)
            x = self.projects[i](x)
            if self.pos_embed:
                x = self._apply_pos_embed(x, width, height)
            feats.append(self.resize_layers[i](x))
        out = self._fuse(feats)
        size = (int(ph * self.patch_size / self.down_ratio), int(pw * self.patch_size / self.down_ratio))
        out = F.interpolate(out, size=size, mode="bilinear", align_corners=True)
        if self.pos_embed:
            out = self._apply_pos_embed(out, width, height)
        if self.feature_only:
            return out.reshape(b, s, *out.shape[1:])
        pred, conf = activate_head(self.scratch.output_conv2(out), self.activation, self.conf_activation)
        return pred.reshape(b, s, *pred.shape[1:]), conf.reshape(b, s, *conf.shape[1:])

    def forward(self, aggregated_tokens_list: list[torch.Tensor], images: torch.Tensor, patch_start_idx: int,
                frames_chunk_size: int | None = 8):
        _, s, _, h, w = images.shape
        if frames_chunk_size is None or frames_chunk_size >= s:
            return self._forward_frames(aggregated_tokens_list, h, w, patch_start_idx, 0, s)
        parts = [self._forward_frames(aggregated_tokens_list, h, w, patch_start_idx, f, min(f + frames_chunk_size, s))
                 for f in range(0, s, frames_chunk_size)]
        if self.feature_only:
            return torch.cat(parts, dim=1)
        return torch.cat([p[0] for p in parts], dim=1), torch.cat([p[1] for p in parts], dim=1)
