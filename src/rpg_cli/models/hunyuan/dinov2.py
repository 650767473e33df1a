"""Matches huggingface/transformers/src/transformers/models/dinov2/modeling_dinov2.py (transformers 4.x, the
`Dinov2Model` wrapped by Tencent-Hunyuan/Hunyuan3D-2.1/hy3dshape/hy3dshape/models/conditioner.py@5e3ec6def57591d22ff44722cfe9bea1266084b0).

DINOv2 ViT image encoder re-implemented from `reference/hunyuan3d21.md` §4 and `golden/README.md`
(`dino_tiny`). Parameter names are the transformers 4.x ones (`attention.attention.{query,key,value}`,
`attention.output.dense`), as stored in the Hunyuan3D-2.1 checkpoint under
`conditioner.main_image_encoder.model.*`; state dicts with the transformers 5.x names
(`attention.{q,k,v,o}_proj`) are renamed on load, so both load strictly.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError

# transformers 5.x name (inside a layer's `attention.`) -> transformers 4.x name used here.
_NEW_TO_OLD = {
    "q_proj.": "attention.query.",
    "k_proj.": "attention.key.",
    "v_proj.": "attention.value.",
    "o_proj.": "output.dense.",
}


@dataclass(frozen=True)
class Dinov2Config:
    """The `Dinov2Config` fields rpg uses (defaults = DINOv2-L/14 as in Hunyuan3D-2.1).

    Extra keys of an HF config dict (`model_type`, `initializer_range`, `torch_dtype`, ...) are ignored
    by `from_dict`. SwiGLU FFNs and register tokens are not supported (not used by Hunyuan3D-2.1).
    """

    hidden_size: int = 1024
    num_hidden_layers: int = 24
    num_attention_heads: int = 16
    mlp_ratio: float = 4.0
    patch_size: int = 14
    image_size: int = 518
    num_channels: int = 3
    hidden_act: str = "gelu"
    layer_norm_eps: float = 1e-6
    layerscale_value: float = 1.0
    use_swiglu_ffn: bool = False
    qkv_bias: bool = True
    hidden_dropout_prob: float = 0.0
    attention_probs_dropout_prob: float = 0.0
    drop_path_rate: float = 0.0

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Dinov2Config":
        names = {f.name for f in fields(cls)}
        cfg = cls(**{k: v for k, v in d.items() if k in names})
        if cfg.use_swiglu_ffn:
            raise InputError("conditioner config: use_swiglu_ffn true is not supported (DINOv2-L uses GELU)")
        if cfg.hidden_act != "gelu":
            raise InputError(f"conditioner config: hidden_act {cfg.hidden_act!r} is not supported (only 'gelu')")
        if cfg.hidden_size % cfg.num_attention_heads != 0:
            raise InputError("conditioner config: hidden_size is not divisible by num_attention_heads")
        return cfg


class Dinov2PatchEmbeddings(nn.Module):
    """`[B, 3, H, W] -> [B, (H/p)·(W/p), D]` by a stride-p convolution, row-major patch order."""

    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        self.projection = nn.Conv2d(cfg.num_channels, cfg.hidden_size, cfg.patch_size, stride=cfg.patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.projection(x).flatten(2).transpose(1, 2)


class Dinov2Embeddings(nn.Module):
    """Patch tokens with CLS prepended and position embeddings added: `[B, 3, H, W] -> [B, 1+P, D]`.

    Position embeddings are stored for `image_size`; other sizes interpolate the patch part bicubically
    in float32 (align_corners=False, no antialias), exactly as HF `interpolate_pos_encoding`.
    `mask_token` is stored (checkpoint layout) but unused.
    """

    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        n = (cfg.image_size // cfg.patch_size) ** 2
        self.patch_size = cfg.patch_size
        self.cls_token = nn.Parameter(torch.normal(0.0, 0.02, size=(1, 1, cfg.hidden_size)))  # a factory: no
        # arithmetic on a meta build (that would import torch._dynamo, seconds of a cold run)
        self.mask_token = nn.Parameter(torch.zeros(1, cfg.hidden_size))
        self.patch_embeddings = Dinov2PatchEmbeddings(cfg)
        self.position_embeddings = nn.Parameter(torch.normal(0.0, 0.02, size=(1, n + 1, cfg.hidden_size)))

    def interpolate_pos_encoding(self, num_patches: int, height: int, width: int) -> torch.Tensor:
        pos = self.position_embeddings
        num_positions = pos.shape[1] - 1
        if num_patches == num_positions and height == width:
            return pos
        dim = pos.shape[-1]
        side = int(num_positions**0.5)
        grid = pos[:, 1:].reshape(1, side, side, dim).permute(0, 3, 1, 2)
        grid = F.interpolate(
            grid.float(), size=(height // self.patch_size, width // self.patch_size), mode="bicubic", align_corners=False
        ).to(pos.dtype)
        return torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, -1, dim)], dim=1)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        b, _, h, w = pixel_values.shape
        x = self.patch_embeddings(pixel_values.to(self.patch_embeddings.projection.weight.dtype))
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
        return x + self.interpolate_pos_encoding(x.shape[1] - 1, h, w)


class _SelfAttention(nn.Module):
    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        d = cfg.hidden_size
        self.num_heads = cfg.num_attention_heads
        self.query = nn.Linear(d, d, bias=cfg.qkv_bias)
        self.key = nn.Linear(d, d, bias=cfg.qkv_bias)
        self.value = nn.Linear(d, d, bias=cfg.qkv_bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        h = self.num_heads
        q, k, v = (p(x).view(b, n, h, d // h).transpose(1, 2) for p in (self.query, self.key, self.value))
        return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)


class _SelfOutput(nn.Module):
    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        self.dense = nn.Linear(cfg.hidden_size, cfg.hidden_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dense(x)


class Dinov2Attention(nn.Module):
    """`attention.attention.{query,key,value}` + `attention.output.dense`; accepts the 5.x names on load."""

    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        self.attention = _SelfAttention(cfg)
        self.output = _SelfOutput(cfg)
        self.register_load_state_dict_pre_hook(_rename_new_attention_keys)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.output(self.attention(x))


def _rename_new_attention_keys(module: nn.Module, state_dict: dict, prefix: str, *args: Any) -> None:
    for key in [k for k in state_dict if k.startswith(prefix)]:
        rest = key[len(prefix):]
        for new, old in _NEW_TO_OLD.items():
            if rest.startswith(new):
                state_dict[prefix + old + rest[len(new):]] = state_dict.pop(key)
                break


def canonical_dinov2_keys(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename transformers 5.x attention keys (`attention.q_proj.*` ...) to the 4.x names used here."""
    out: dict[str, torch.Tensor] = {}
    for key, value in state_dict.items():
        for new, old in _NEW_TO_OLD.items():
            marker = ".attention." + new
            if marker in key:
                key = key.replace(marker, ".attention." + old, 1)
                break
        out[key] = value
    return out


class Dinov2LayerScale(nn.Module):
    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        self.lambda1 = nn.Parameter(torch.full((cfg.hidden_size,), float(cfg.layerscale_value)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.lambda1


class Dinov2MLP(nn.Module):
    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        hidden = int(cfg.hidden_size * cfg.mlp_ratio)
        self.fc1 = nn.Linear(cfg.hidden_size, hidden)
        self.fc2 = nn.Linear(hidden, cfg.hidden_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Dinov2Layer(nn.Module):
    """Pre-norm block: x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x)))."""

    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.attention = Dinov2Attention(cfg)
        self.layer_scale1 = Dinov2LayerScale(cfg)
        self.norm2 = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.mlp = Dinov2MLP(cfg)
        self.layer_scale2 = Dinov2LayerScale(cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.layer_scale1(self.attention(self.norm1(x)))
        return x + self.layer_scale2(self.mlp(self.norm2(x)))


class Dinov2Encoder(nn.Module):
    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        self.layer = nn.ModuleList([Dinov2Layer(cfg) for _ in range(cfg.num_hidden_layers)])


class Dinov2Model(nn.Module):
    """DINOv2 ViT: `pixel_values [B, 3, H, W]` (ImageNet-normalised) -> last_hidden_state `[B, 1+P, D]`.

    P = (H/patch)·(W/patch); token 0 is CLS, then the patches row-major. The output is taken after the
    final `layernorm` (what Hunyuan3D-2.1 feeds the DiT).
    """

    def __init__(self, config: Dinov2Config | Mapping[str, Any]) -> None:
        super().__init__()
        cfg = config if isinstance(config, Dinov2Config) else Dinov2Config.from_dict(config)
        self.config = cfg
        self.embeddings = Dinov2Embeddings(cfg)
        self.encoder = Dinov2Encoder(cfg)
        self.layernorm = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)

    def forward(self, pixel_values: torch.Tensor, return_hidden: bool = False):
        """`[B, 3, H, W] -> [B, 1+P, D]`; with `return_hidden`, also [embeddings, layer outputs...]."""
        check_shape(pixel_values, f"[B, {self.config.num_channels}, H, W]", "pixel_values")
        p = self.config.patch_size
        if pixel_values.shape[-1] % p or pixel_values.shape[-2] % p:
            raise InputError(f"pixel_values: height and width must be multiples of the patch size {p}")
        x = self.embeddings(pixel_values)
        hidden = [x]
        for layer in self.encoder.layer:
            x = layer(x)
            hidden.append(x)
        out = self.layernorm(x)
        return (out, hidden) if return_hidden else out
