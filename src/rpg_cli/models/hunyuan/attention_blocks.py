"""ShapeVAE building blocks: Fourier embedder, MLP, (cross-)attention blocks, encoder, geometry decoder.

Matches Tencent-Hunyuan/Hunyuan3D-2.1/hy3dshape/hy3dshape/models/autoencoders/attention_blocks.py@5e3ec6def57591d22ff44722cfe9bea1266084b0

Written from `shared/reference/hunyuan3d21.md` §1.3-§1.8. Module and parameter names equal the upstream
state-dict keys, so an official checkpoint loads with `strict=True`. Conventions that matter for exactness:

- fused projections are split **per head**: `c_qkv` output `[.., W*3]` is viewed `[.., H, 3d]` and split into
  q, k, v along the last axis (head h owns rows `[h*3d, (h+1)*3d)`); `c_kv` likewise `[.., H, 2d]` -> k, v;
- qk-norm is `LayerNorm(head_dim, eps=1e-6)` with weight and bias, applied per head before attention;
- every block LayerNorm uses eps 1e-6; the two `ln_post` use the PyTorch default 1e-5;
- GELU is the exact (erf) one; attention is plain softmax(q k^T / sqrt(d)) v, no mask, no positions.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

BLOCK_EPS = 1e-6
"""LayerNorm eps inside the attention blocks and for qk-norm."""


class FourierEmbedder(nn.Module):
    """Fourier features of points: `[..., 3] -> [..., 3 * (2 * num_freqs + 1)]`.

    Output layout (upstream): `[x, sin(E), cos(E)]` where `E[..., c * num_freqs + k] = x[..., c] * f_k`,
    `f_k = 2**k` (times pi when `include_pi`). The frequencies are a non-persistent buffer (not in the
    state dict); they are cast to the input dtype, as upstream's `.to(fp16)` would do.
    """

    def __init__(self, num_freqs: int = 6, include_pi: bool = True, input_dim: int = 3,
                 include_input: bool = True) -> None:
        super().__init__()
        # from Python floats (2^k·π rounds to float32 exactly as the float32 product does): a factory, so a
        # meta-device build does no arithmetic (which would import torch._dynamo, seconds of a cold run)
        freqs = torch.tensor([2.0**k * (math.pi if include_pi else 1.0) for k in range(num_freqs)], dtype=torch.float32)
        self.register_buffer("frequencies", freqs, persistent=False)
        self.num_freqs = num_freqs
        self.include_input = include_input or num_freqs == 0
        self.out_dim = input_dim * (2 * num_freqs + (1 if self.include_input else 0))

    def forward(self, x: Tensor) -> Tensor:
        """`x [..., D]` -> `[..., D * (2F + 1)]` (see class docstring for the layout)."""
        if self.num_freqs == 0:
            return x
        freqs = self.frequencies.to(device=x.device, dtype=x.dtype)
        embed = (x[..., None] * freqs).reshape(*x.shape[:-1], -1)
        parts = [x, embed.sin(), embed.cos()] if self.include_input else [embed.sin(), embed.cos()]
        return torch.cat(parts, dim=-1)


class MLP(nn.Module):
    """`c_fc` (W -> eW) -> exact GELU -> `c_proj` (eW -> W); both with bias. `[B, N, W] -> [B, N, W]`."""

    def __init__(self, *, width: int, expand_ratio: int = 4) -> None:
        super().__init__()
        self.c_fc = nn.Linear(width, width * expand_ratio)
        self.c_proj = nn.Linear(width * expand_ratio, width)

    def forward(self, x: Tensor) -> Tensor:
        return self.c_proj(F.gelu(self.c_fc(x)))


def _qk_norm(dim: int, enabled: bool) -> nn.Module:
    return nn.LayerNorm(dim, eps=BLOCK_EPS, elementwise_affine=True) if enabled else nn.Identity()


class QKVMultiheadAttention(nn.Module):
    """Holds the qk-norms of a self-attention (`attn.attention.{q_norm,k_norm}`) and runs the attention.

    `qkv [B, N, 3W]` (per-head interleaved) -> `[B, N, W]` (heads concatenated in order).
    """

    def __init__(self, *, heads: int, width: int, qk_norm: bool = False) -> None:
        super().__init__()
        self.heads = heads
        self.q_norm = _qk_norm(width // heads, qk_norm)
        self.k_norm = _qk_norm(width // heads, qk_norm)

    def forward(self, qkv: Tensor) -> Tensor:
        b, n, w3 = qkv.shape
        d = w3 // self.heads // 3
        q, k, v = qkv.view(b, n, self.heads, 3 * d).split(d, dim=-1)
        q, k = self.q_norm(q), self.k_norm(k)
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        return out.transpose(1, 2).reshape(b, n, self.heads * d)


class QKVMultiheadCrossAttention(nn.Module):
    """Cross-attention core: `q [B, Nq, W]`, `kv [B, Nd, 2W]` (per-head interleaved) -> `[B, Nq, W]`."""

    def __init__(self, *, heads: int, width: int, qk_norm: bool = False) -> None:
        super().__init__()
        self.heads = heads
        self.q_norm = _qk_norm(width // heads, qk_norm)
        self.k_norm = _qk_norm(width // heads, qk_norm)

    def split_kv(self, kv: Tensor) -> tuple[Tensor, Tensor]:
        """`kv [B, Nd, 2W]` -> normalised keys and values `[B, H, Nd, d]` each (computable once per tokens)."""
        b, n, w2 = kv.shape
        d = w2 // self.heads // 2
        k, v = kv.view(b, n, self.heads, 2 * d).split(d, dim=-1)
        return self.k_norm(k).transpose(1, 2), v.transpose(1, 2)

    def attend(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """`q [B, Nq, W]`, `k, v [B, H, Nd, d]` (from `split_kv`) -> `[B, Nq, W]`."""
        b, n, w = q.shape
        qh = self.q_norm(q.view(b, n, self.heads, w // self.heads)).transpose(1, 2)
        if k.shape[0] != b:  # one token set shared by a batch of query sets
            k, v = k.expand(b, -1, -1, -1), v.expand(b, -1, -1, -1)
        out = F.scaled_dot_product_attention(qh, k, v)
        return out.transpose(1, 2).reshape(b, n, w)

    def forward(self, q: Tensor, kv: Tensor) -> Tensor:
        return self.attend(q, *self.split_kv(kv))


class MultiheadAttention(nn.Module):
    """`c_qkv` (W -> 3W, bias = qkv_bias) -> attention -> `c_proj` (W -> W, bias)."""

    def __init__(self, *, width: int, heads: int, qkv_bias: bool, qk_norm: bool = False) -> None:
        super().__init__()
        self.c_qkv = nn.Linear(width, width * 3, bias=qkv_bias)
        self.c_proj = nn.Linear(width, width)
        self.attention = QKVMultiheadAttention(heads=heads, width=width, qk_norm=qk_norm)

    def forward(self, x: Tensor) -> Tensor:
        return self.c_proj(self.attention(self.c_qkv(x)))


class MultiheadCrossAttention(nn.Module):
    """`c_q` (W -> W), `c_kv` (W_data -> 2W), both bias = qkv_bias; attention; `c_proj` (W -> W, bias)."""

    def __init__(self, *, width: int, heads: int, qkv_bias: bool = True, data_width: int | None = None,
                 qk_norm: bool = False) -> None:
        super().__init__()
        data_width = width if data_width is None else data_width
        self.c_q = nn.Linear(width, width, bias=qkv_bias)
        self.c_kv = nn.Linear(data_width, width * 2, bias=qkv_bias)
        self.c_proj = nn.Linear(width, width)
        self.attention = QKVMultiheadCrossAttention(heads=heads, width=width, qk_norm=qk_norm)

    def keys_values(self, data: Tensor) -> tuple[Tensor, Tensor]:
        """Already-normalised `data [B, Nd, W_data]` -> `(k, v)` `[B, H, Nd, d]` each."""
        return self.attention.split_kv(self.c_kv(data))

    def forward(self, x: Tensor, data: Tensor | None = None, kv: tuple[Tensor, Tensor] | None = None) -> Tensor:
        k, v = self.keys_values(data) if kv is None else kv
        return self.c_proj(self.attention.attend(self.c_q(x), k, v))


class ResidualCrossAttentionBlock(nn.Module):
    """`x += attn(ln_1(x), ln_2(data)); x += mlp(ln_3(x))`. `x [B, Nq, W]`, `data [B, Nd, W_data]`."""

    def __init__(self, *, width: int, heads: int, mlp_expand_ratio: int = 4, data_width: int | None = None,
                 qkv_bias: bool = True, qk_norm: bool = False) -> None:
        super().__init__()
        data_width = width if data_width is None else data_width
        self.attn = MultiheadCrossAttention(width=width, heads=heads, qkv_bias=qkv_bias,
                                            data_width=data_width, qk_norm=qk_norm)
        self.ln_1 = nn.LayerNorm(width, eps=BLOCK_EPS)
        self.ln_2 = nn.LayerNorm(data_width, eps=BLOCK_EPS)
        self.ln_3 = nn.LayerNorm(width, eps=BLOCK_EPS)
        self.mlp = MLP(width=width, expand_ratio=mlp_expand_ratio)

    def keys_values(self, data: Tensor) -> tuple[Tensor, Tensor]:
        """`data [B, Nd, W_data]` -> cached `(k, v)` for `forward(x, kv=...)`; exact, only avoids recompute."""
        return self.attn.keys_values(self.ln_2(data))

    def forward(self, x: Tensor, data: Tensor | None = None, kv: tuple[Tensor, Tensor] | None = None) -> Tensor:
        if kv is None:
            kv = self.keys_values(data)
        x = x + self.attn(self.ln_1(x), kv=kv)
        return x + self.mlp(self.ln_3(x))


class ResidualAttentionBlock(nn.Module):
    """`x += attn(ln_1(x)); x += mlp(ln_2(x))`. `[B, N, W] -> [B, N, W]`."""

    def __init__(self, *, width: int, heads: int, qkv_bias: bool = True, qk_norm: bool = False) -> None:
        super().__init__()
        self.attn = MultiheadAttention(width=width, heads=heads, qkv_bias=qkv_bias, qk_norm=qk_norm)
        self.ln_1 = nn.LayerNorm(width, eps=BLOCK_EPS)
        self.mlp = MLP(width=width)
        self.ln_2 = nn.LayerNorm(width, eps=BLOCK_EPS)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    """`resblocks`: a stack of `ResidualAttentionBlock`s. `[B, N, W] -> [B, N, W]`."""

    def __init__(self, *, width: int, layers: int, heads: int, qkv_bias: bool = True,
                 qk_norm: bool = False) -> None:
        super().__init__()
        self.resblocks = nn.ModuleList(
            ResidualAttentionBlock(width=width, heads=heads, qkv_bias=qkv_bias, qk_norm=qk_norm)
            for _ in range(layers)
        )

    def forward(self, x: Tensor) -> Tensor:
        for block in self.resblocks:
            x = block(x)
        return x


class PointCrossAttentionEncoder(nn.Module):
    """Query tokens attend to the surface tokens, then self-attention and `ln_post`.

    Both token sets are `[Fourier(xyz), feats]` rows (`3 * (2F + 1) + point_feats` values) through the same
    `input_proj`. Query selection lives in `ShapeVAE` (it is an input here, so any query count works).
    """

    def __init__(self, *, fourier_embedder: FourierEmbedder, point_feats: int, width: int, heads: int,
                 layers: int, qkv_bias: bool = True, use_ln_post: bool = True, qk_norm: bool = False) -> None:
        super().__init__()
        self.fourier_embedder = fourier_embedder
        self.point_feats = point_feats
        self.input_proj = nn.Linear(fourier_embedder.out_dim + point_feats, width)
        self.cross_attn = ResidualCrossAttentionBlock(width=width, heads=heads, qkv_bias=qkv_bias,
                                                      qk_norm=qk_norm)
        self.self_attn = (Transformer(width=width, layers=layers, heads=heads, qkv_bias=qkv_bias,
                                      qk_norm=qk_norm) if layers > 0 else None)
        self.ln_post = nn.LayerNorm(width) if use_ln_post else None

    def embed(self, rows: Tensor) -> Tensor:
        """`rows [B, N, 3 + point_feats]` (xyz, feats) -> tokens `[B, N, width]`."""
        feats = [self.fourier_embedder(rows[..., :3])]  # in the rows' dtype: pass float32 coordinates
        if self.point_feats:
            feats.append(rows[..., 3:3 + self.point_feats])
        return self.input_proj(torch.cat(feats, dim=-1).to(self.input_proj.weight.dtype))

    def forward(self, query_rows: Tensor, data_rows: Tensor,
                debug: dict[str, Tensor] | None = None) -> Tensor:
        """`query_rows [B, Q, C]`, `data_rows [B, N, C]` -> latents before `pre_kl` `[B, Q, width]`.

        `debug`, when given, receives `after_cross_attn [B, Q, width]`.
        """
        x = self.cross_attn(self.embed(query_rows), self.embed(data_rows))
        if debug is not None:
            debug["after_cross_attn"] = x
        if self.self_attn is not None:
            x = self.self_attn(x)
        if self.ln_post is not None:
            x = self.ln_post(x)
        return x


class CrossAttentionDecoder(nn.Module):
    """Geometry decoder: per query point, `output_proj(ln_post(cross_attn(query_proj(Fourier(p)), tokens)))`.

    Query points never interact, so any chunking of the points is exact. With `downsample_ratio != 1` the
    tokens first go through `latents_proj` (W*r -> W). Upstream turns qk-norm off when `ln_post` is off.
    """

    def __init__(self, *, fourier_embedder: FourierEmbedder, out_channels: int, width: int, heads: int,
                 mlp_expand_ratio: int = 4, downsample_ratio: int = 1, enable_ln_post: bool = True,
                 qkv_bias: bool = True, qk_norm: bool = False) -> None:
        super().__init__()
        self.fourier_embedder = fourier_embedder
        self.downsample_ratio = downsample_ratio
        self.query_proj = nn.Linear(fourier_embedder.out_dim, width)
        if downsample_ratio != 1:
            self.latents_proj = nn.Linear(width * downsample_ratio, width)
        self.cross_attn_decoder = ResidualCrossAttentionBlock(
            width=width, heads=heads, mlp_expand_ratio=mlp_expand_ratio, qkv_bias=qkv_bias,
            qk_norm=qk_norm and enable_ln_post)
        self.ln_post = nn.LayerNorm(width) if enable_ln_post else None
        self.output_proj = nn.Linear(width, out_channels)

    def keys_values(self, latents: Tensor) -> tuple[Tensor, Tensor]:
        """Trunk tokens `[B, T, W_trunk]` -> cached `(k, v)` `[B, H, T, d]` for `forward(..., kv=...)`."""
        if self.downsample_ratio != 1:
            latents = self.latents_proj(latents)
        return self.cross_attn_decoder.keys_values(latents)

    def forward(self, queries: Tensor, latents: Tensor | None = None,
                kv: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """`queries [B, M, 3]`, `latents [B, T, W]` (or a cached `kv`) -> `[B, M, out_channels]`."""
        if kv is None:
            kv = self.keys_values(latents)
        x = self.query_proj(self.fourier_embedder(queries).to(kv[0].dtype))
        x = self.cross_attn_decoder(x, kv=kv)
        if self.ln_post is not None:
            x = self.ln_post(x)
        return self.output_proj(x)
