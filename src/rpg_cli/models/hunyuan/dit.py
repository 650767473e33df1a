"""Matches Tencent-Hunyuan/Hunyuan3D-2.1/hy3dshape/hy3dshape/models/denoisers/hunyuandit.py@5e3ec6def57591d22ff44722cfe9bea1266084b0
(and .../denoisers/moe_layers.py@5e3ec6d for the MoE blocks).

`ShapeDiT` = HunYuanDiTPlain, the Hunyuan3D-2.1 shape denoiser, re-implemented from
`reference/hunyuan3d21.md` §3. Parameter names equal the `model.*` entries of the released
checkpoint without the `model.` prefix, so `ShapeDiT(**config["model"]["params"])` loads them strictly.

Time convention (reference §5.1, §5.4): the network takes the raw flow time t ∈ [0, 1], t = 0 noise,
t = 1 data, with **no ×1000**, and returns the velocity v = data − noise. (The upstream pipeline rounds
t to fp16 before the call; that rounding is the caller's choice, not done here.)
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Union

import torch
import torch.nn.functional as F
from torch import nn

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError


def timestep_features(t: torch.Tensor, channels: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal time features `[B] -> [B, channels]`: [sin(t·ω_i), cos(t·ω_i)], sin first.

    ω_i = exp(−ln(max_period)·i/half) for i = 0..half−1, half = channels // 2; an odd width is padded
    with one zero column. `t` is used raw (flow time in [0, 1], no ×1000).
    """
    half = channels // 2
    exponent = -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half
    args = t.float()[:, None] * torch.exp(exponent)[None, :]
    emb = torch.cat([torch.sin(args), torch.cos(args)], dim=-1)
    if channels % 2 == 1:
        emb = F.pad(emb, (0, 1))
    return emb


class TimestepEmbedder(nn.Module):
    """t `[B]` -> time token `[B, 1, hidden]`: sinusoid(hidden) → Linear(hidden → 4·hidden) → GELU → Linear."""

    def __init__(self, hidden_size: int, frequency_embedding_size: int) -> None:
        super().__init__()
        self.hidden_size = hidden_size
        self.mlp = nn.Sequential(
            nn.Linear(hidden_size, frequency_embedding_size, bias=True),
            nn.GELU(),
            nn.Linear(frequency_embedding_size, hidden_size, bias=True),
        )

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        feats = timestep_features(t, self.hidden_size).to(self.mlp[0].weight.dtype)
        return self.mlp(feats).unsqueeze(1)


class MLP(nn.Module):
    """Dense FFN `[.., W] -> [.., W]`: fc1 (W → 4W), exact GELU, fc2 (4W → W)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(width, width * 4)
        self.fc2 = nn.Linear(width * 4, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _GELUProj(nn.Module):
    """diffusers `GELU` activation module: `proj` Linear then exact GELU."""

    def __init__(self, dim_in: int, dim_out: int) -> None:
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.proj(x))


class FeedForward(nn.Module):
    """diffusers `FeedForward(dim, activation_fn="gelu", inner_dim, bias=True)` layout: `net.0.proj`, `net.2`.

    `net.1` is the (weightless) dropout, identity at inference.
    """

    def __init__(self, dim: int, inner_dim: int) -> None:
        super().__init__()
        self.net = nn.ModuleList([_GELUProj(dim, inner_dim), nn.Dropout(0.0), nn.Linear(inner_dim, dim, bias=True)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.net:
            x = layer(x)
        return x


class MoEGate(nn.Module):
    """Router: scores = softmax(x·Wᵀ) over experts; top-k (unsorted), **no renormalisation**."""

    def __init__(self, dim: int, num_experts: int, top_k: int) -> None:
        super().__init__()
        self.top_k = top_k
        self.weight = nn.Parameter(torch.empty(num_experts, dim))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x `[N, W]` -> (topk_idx `[N, k]` int64, topk_weight `[N, k]` softmax scores)."""
        scores = F.linear(x, self.weight).softmax(dim=-1)
        weight, idx = torch.topk(scores, k=self.top_k, dim=-1, sorted=False)
        return idx, weight


class MoEBlock(nn.Module):
    """y = Σ_{e ∈ top-k(x)} score_e · expert_e(x) + shared_experts(x), per token `[B, N, W] -> [B, N, W]`.

    The eval routing: tokens are grouped per expert and each expert runs once on its tokens.
    Set `record_routing = True` to keep the last call's `(topk_idx [B·N, k], topk_weight [B·N, k])`
    in `last_routing` (rows batch-major), for tests.
    """

    def __init__(self, dim: int, num_experts: int, top_k: int, inner_dim: int) -> None:
        super().__init__()
        self.top_k = top_k
        self.experts = nn.ModuleList([FeedForward(dim, inner_dim) for _ in range(num_experts)])
        self.gate = MoEGate(dim, num_experts, top_k)
        self.shared_experts = FeedForward(dim, inner_dim)
        self.record_routing = False
        self.last_routing: Optional[tuple[torch.Tensor, torch.Tensor]] = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        flat = x.reshape(-1, shape[-1])
        idx, weight = self.gate(flat)
        if self.record_routing:
            self.last_routing = (idx.detach().clone(), weight.detach().clone())
        out = torch.zeros_like(flat)
        for e, expert in enumerate(self.experts):
            rows, slot = torch.nonzero(idx == e, as_tuple=True)
            if rows.numel() == 0:
                continue
            # a token picks an expert at most once, so `rows` is unique: a plain indexed add is exact
            out[rows] += (expert(flat[rows]) * weight[rows, slot].unsqueeze(-1)).to(out.dtype)
        return out.reshape(shape) + self.shared_experts(x)


def _qk_norm(kind: str, head_dim: int) -> nn.Module:
    if kind == "rms":
        return nn.RMSNorm(head_dim, eps=1e-6, elementwise_affine=True)
    return nn.LayerNorm(head_dim, eps=1e-6, elementwise_affine=True)


class Attention(nn.Module):
    """Self-attention `[B, N, W] -> [B, N, W]` with the upstream per-head re-split.

    cat(to_q(x), to_k(x), to_v(x)) `[B, N, 3W]` is viewed `[B, N, H, 3d]` and split along the last
    axis, so head h takes q from columns [h·3d, h·3d+d), k from [h·3d+d, h·3d+2d), v from the rest.
    qk-norm per head, then SDPA with scale 1/√d.
    """

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool, qk_norm: bool, qk_norm_type: str) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.to_q = nn.Linear(dim, dim, bias=qkv_bias)
        self.to_k = nn.Linear(dim, dim, bias=qkv_bias)
        self.to_v = nn.Linear(dim, dim, bias=qkv_bias)
        self.q_norm = _qk_norm(qk_norm_type, self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = _qk_norm(qk_norm_type, self.head_dim) if qk_norm else nn.Identity()
        self.out_proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        h, d = self.num_heads, self.head_dim
        qkv = torch.cat([self.to_q(x), self.to_k(x), self.to_v(x)], dim=-1).view(b, n, h, 3 * d)
        q, k, v = (t.transpose(1, 2) for t in torch.split(qkv, d, dim=-1))  # [B, H, N, d]
        out = F.scaled_dot_product_attention(self.q_norm(q), self.k_norm(k), v)
        return self.out_proj(out.transpose(1, 2).reshape(b, n, h * d))


class CrossAttention(nn.Module):
    """Cross-attention x `[B, N, W]`, context `[B, L, C]` -> `[B, N, W]`.

    q = to_q(x) split plainly per head; cat(to_k(y), to_v(y)) `[B, L, 2W]` viewed `[B, L, H, 2d]`
    and split, so head h takes k from columns [h·2d, h·2d+d) and v from [h·2d+d, (h+1)·2d).
    """

    def __init__(
        self, dim: int, context_dim: int, num_heads: int, qkv_bias: bool, qk_norm: bool, qk_norm_type: str
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.to_q = nn.Linear(dim, dim, bias=qkv_bias)
        self.to_k = nn.Linear(context_dim, dim, bias=qkv_bias)
        self.to_v = nn.Linear(context_dim, dim, bias=qkv_bias)
        self.q_norm = _qk_norm(qk_norm_type, self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = _qk_norm(qk_norm_type, self.head_dim) if qk_norm else nn.Identity()
        self.out_proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        s = y.shape[1]
        h, d = self.num_heads, self.head_dim
        q = self.to_q(x).view(b, n, h, d).transpose(1, 2)
        kv = torch.cat([self.to_k(y), self.to_v(y)], dim=-1).view(b, s, h, 2 * d)
        k, v = (t.transpose(1, 2) for t in torch.split(kv, d, dim=-1))
        out = F.scaled_dot_product_attention(self.q_norm(q), self.k_norm(k), v)
        return self.out_proj(out.transpose(1, 2).reshape(b, n, h * d))


class HunYuanDiTBlock(nn.Module):
    """One block `[B, 1+T, W] -> [B, 1+T, W]`:

    (skip blocks) x = skip_norm(skip_linear(cat[skip, x])); x += attn1(norm1(x));
    x += attn2(norm2(x), context); x += ffn(norm3(x)) with ffn the dense `mlp` or the `moe`.
    """

    def __init__(
        self,
        hidden_size: int,
        context_dim: int,
        num_heads: int,
        qkv_bias: bool,
        qk_norm: bool,
        qk_norm_type: str,
        norm_type: str,
        skip_connection: bool,
        use_moe: bool,
        num_experts: int,
        moe_top_k: int,
    ) -> None:
        super().__init__()

        def norm() -> nn.Module:
            if norm_type == "layer":
                return nn.LayerNorm(hidden_size, eps=1e-6, elementwise_affine=True)
            return nn.RMSNorm(hidden_size, eps=1e-6, elementwise_affine=True)

        self.norm1 = norm()
        self.attn1 = Attention(hidden_size, num_heads, qkv_bias, qk_norm, qk_norm_type)
        self.norm2 = norm()
        self.attn2 = CrossAttention(hidden_size, context_dim, num_heads, qkv_bias, qk_norm, qk_norm_type)
        self.norm3 = norm()
        if skip_connection:
            self.skip_norm = norm()
            self.skip_linear: Optional[nn.Linear] = nn.Linear(2 * hidden_size, hidden_size)
        else:
            self.skip_linear = None
        self.use_moe = use_moe
        if use_moe:
            self.moe = MoEBlock(hidden_size, num_experts, moe_top_k, hidden_size * 4)
        else:
            self.mlp = MLP(hidden_size)

    def forward(self, x: torch.Tensor, context: torch.Tensor, skip: Optional[torch.Tensor] = None) -> torch.Tensor:
        if self.skip_linear is not None:
            x = self.skip_norm(self.skip_linear(torch.cat([skip, x], dim=-1)))
        x = x + self.attn1(self.norm1(x))
        x = x + self.attn2(self.norm2(x), context)
        ffn = self.moe if self.use_moe else self.mlp
        return x + ffn(self.norm3(x))


class FinalLayer(nn.Module):
    """`[B, 1+T, W] -> [B, T, C]`: LayerNorm, drop the time token (position 0), Linear W → C."""

    def __init__(self, hidden_size: int, out_channels: int) -> None:
        super().__init__()
        self.norm_final = nn.LayerNorm(hidden_size, eps=1e-6, elementwise_affine=True)
        self.linear = nn.Linear(hidden_size, out_channels, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(self.norm_final(x)[:, 1:])


_UNSUPPORTED = ("use_pos_emb", "use_attention_pooling", "with_decoupled_ca")


class ShapeDiT(nn.Module):
    """HunYuanDiTPlain: velocity network of Hunyuan3D-2.1 over the VAE latent set.

    Constructor takes the upstream denoiser `params` (e.g. `hunyuan3d-dit-v2-1/config.yaml`
    `model.params`, or `golden/dit_tiny.json`). Keys the released model leaves off/unused
    (`input_size`, `text_len`, `mlp_ratio` — the MLP is always 4× —, `guidance_cond_proj_dim=None`)
    are accepted and ignored; turning on positional embeddings, attention pooling or decoupled
    cross-attention raises `InputError` (not part of the 2.1 release).

    Layout: time token (sinusoid → MLP) prepended to `x_embedder(x)`; `depth` blocks with U-ViT long
    skips (blocks < depth//2 push, block depth//2 neither, blocks > depth//2 pop LIFO); blocks with
    depth − index ≤ num_moe_layers use the MoE FFN; final layer drops the time token.
    No positional embedding: any token count T and context length L work.
    """

    def __init__(
        self,
        input_size: int = 4096,
        in_channels: int = 64,
        hidden_size: int = 2048,
        context_dim: int = 1024,
        depth: int = 21,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        norm_type: str = "layer",
        qk_norm_type: str = "rms",
        qk_norm: bool = True,
        text_len: int = 1370,
        qkv_bias: bool = False,
        num_moe_layers: int = 6,
        num_experts: int = 8,
        moe_top_k: int = 2,
        guidance_cond_proj_dim: Optional[int] = None,
        **kwargs: Any,
    ) -> None:
        super().__init__()
        for key in _UNSUPPORTED:
            if kwargs.get(key):
                raise InputError(f"model.params.{key}: true is not supported (Hunyuan3D-2.1 sets it false)")
        if guidance_cond_proj_dim is not None:
            raise InputError("model.params.guidance_cond_proj_dim: only null is supported (Hunyuan3D-2.1)")
        if hidden_size % num_heads != 0:
            raise InputError(f"model.params: hidden_size {hidden_size} is not divisible by num_heads {num_heads}")
        self.in_channels = in_channels
        self.out_channels = in_channels
        self.hidden_size = hidden_size
        self.context_dim = context_dim
        self.depth = depth
        self.num_heads = num_heads
        self.x_embedder = nn.Linear(in_channels, hidden_size, bias=True)
        self.t_embedder = TimestepEmbedder(hidden_size, hidden_size * 4)
        self.blocks = nn.ModuleList(
            [
                HunYuanDiTBlock(
                    hidden_size=hidden_size,
                    context_dim=context_dim,
                    num_heads=num_heads,
                    qkv_bias=qkv_bias,
                    qk_norm=qk_norm,
                    qk_norm_type=qk_norm_type,
                    norm_type=norm_type,
                    skip_connection=layer > depth // 2,
                    use_moe=depth - layer <= num_moe_layers,
                    num_experts=num_experts,
                    moe_top_k=moe_top_k,
                )
                for layer in range(depth)
            ]
        )
        self.final_layer = FinalLayer(hidden_size, in_channels)

    def forward(
        self,
        x: torch.Tensor,
        t: Union[torch.Tensor, float],
        context: Union[torch.Tensor, Mapping[str, torch.Tensor]],
        return_hidden: bool = False,
    ) -> Union[torch.Tensor, tuple[torch.Tensor, list[torch.Tensor]]]:
        """Velocity of the latent set.

        Args:
            x: `[B, T, C]` latents in DiT space (VAE latents × scale_factor), any T.
            t: `[B]` (or a scalar, broadcast) raw flow time in [0, 1]: 0 = noise, 1 = data; no ×1000.
            context: `[B, L, context_dim]` condition tokens (DINO tokens, any L), or the upstream
                mapping `{"main": tensor}`. Zeros = the unconditional branch.
            return_hidden: also return the full sequence `[B, 1+T, W]` after each block (time token at 0).

        Returns:
            velocity `[B, T, C]` (v = data − noise), in the dtype of the weights.
        """
        if isinstance(context, Mapping):
            context = context["main"]
        check_shape(x, f"[B, T, {self.in_channels}]", "x")
        check_shape(context, f"[B, L, {self.context_dim}]", "context")
        if context.shape[0] != x.shape[0]:
            raise InputError(f"context: batch {context.shape[0]} does not match x batch {x.shape[0]}")
        b = x.shape[0]
        t = torch.as_tensor(t, device=x.device)
        if t.ndim == 0:
            t = t.expand(b)
        check_shape(t, f"[{b}]", "t")
        dtype = self.x_embedder.weight.dtype
        x = x.to(dtype)
        context = context.to(dtype)
        h = torch.cat([self.t_embedder(t), self.x_embedder(x)], dim=1)
        skips: list[torch.Tensor] = []
        hidden: list[torch.Tensor] = []
        half = self.depth // 2
        for layer, block in enumerate(self.blocks):
            h = block(h, context, skips.pop() if layer > half else None)
            if layer < half:
                skips.append(h)
            if return_hidden:
                hidden.append(h)
        out = self.final_layer(h)
        return (out, hidden) if return_hidden else out
