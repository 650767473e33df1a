"""Hunyuan3D-2.1 ShapeVAE: point-cloud encoder, KL bottleneck, latent transformer, SDF geometry decoder.

Matches Tencent-Hunyuan/Hunyuan3D-2.1/hy3dshape/hy3dshape/models/autoencoders/model.py@5e3ec6def57591d22ff44722cfe9bea1266084b0

Written from `shared/reference/hunyuan3d21.md` §1. `ShapeVAE(**params)` takes the upstream `config.yaml`
`params` keys unchanged and its state-dict keys are the upstream ones (the `vae.*` entries of the DiT
checkpoint, without the prefix), so `load_state_dict(official, strict=True)` works.

Latent scale: `encode` returns **unscaled** latents and `decode` takes unscaled latents. The pipeline
multiplies by `vae.scale_factor` once after encoding (into DiT space) and divides by it once before decoding;
neither happens inside this module.

Field convention: `query_sdf` returns logits that are positive inside, negative outside, surface at 0.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.models.hunyuan.attention_blocks import (
    CrossAttentionDecoder,
    FourierEmbedder,
    PointCrossAttentionEncoder,
    Transformer,
)

LOGVAR_RANGE = (-30.0, 20.0)
"""The posterior log-variance is clamped to this range (upstream `DiagonalGaussianDistribution`)."""


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """ShapeVAE hyper-parameters: the upstream constructor keys, with the upstream defaults.

    The released 2.1 VAE uses num_latents 4096, embed_dim 64, width 1024, heads 16, 8 encoder and 16 decoder
    layers, point_feats 4, pc_size 81920, pc_sharpedge_size 0, include_pi false, qkv_bias false,
    qk_norm true, scale_factor 1.0039506158752403 (see `HUNYUAN21_VAE`).
    """

    num_latents: int
    """number of latent tokens the upstream (FPS) encoder produces"""
    embed_dim: int
    """latent channels"""
    width: int
    """transformer width"""
    heads: int
    """attention heads (head dim = width // heads)"""
    num_decoder_layers: int
    """self-attention blocks of the latent transformer (`transformer.resblocks`)"""
    num_encoder_layers: int = 8
    """self-attention blocks of the encoder (`encoder.self_attn.resblocks`)"""
    pc_size: int = 5120
    """uniform surface samples expected by the upstream encoder"""
    pc_sharpedge_size: int = 5120
    """sharp-edge surface samples expected after the uniform ones"""
    point_feats: int = 3
    """feature channels after xyz (normal 3 + sharp flag 1 in 2.1)"""
    downsample_ratio: int = 20
    """surface points per latent token kept as encoder data"""
    geo_decoder_downsample_ratio: int = 1
    """geometry decoder width = width // this (with a `latents_proj` when != 1)"""
    geo_decoder_mlp_expand_ratio: int = 4
    """MLP expansion of the geometry decoder's cross-attention block"""
    geo_decoder_ln_post: bool = True
    """geometry decoder `ln_post` (off also disables its qk-norm, as upstream)"""
    num_freqs: int = 8
    """Fourier frequencies 2^0 .. 2^(num_freqs-1)"""
    include_pi: bool = True
    """multiply the Fourier frequencies by pi"""
    qkv_bias: bool = True
    """bias on c_qkv / c_q / c_kv"""
    qk_norm: bool = False
    """per-head LayerNorm on q and k"""
    label_type: str = "binary"
    """stored, unused by the forward pass"""
    drop_path_rate: float = 0.0
    """training only; inference ignores it"""
    scale_factor: float = 1.0
    """latent scale applied by the pipeline (not by encode/decode)"""
    use_ln_post: bool = True
    """encoder `ln_post`"""
    ckpt_path: str | None = None
    """upstream loads a checkpoint in the constructor when set; rpg does not (must be None)"""

    @classmethod
    def from_dict(cls, params: Mapping[str, Any], source: str = "config") -> VAEConfig:
        """Build from a `config.yaml` `params` mapping; unknown keys or missing required keys raise `InputError`."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(params) - names)
        if unknown:
            raise InputError(f"{source}: unknown ShapeVAE parameter(s) {unknown}; known: {sorted(names)}")
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        missing = [n for n in required if n not in params]
        if missing:
            raise InputError(f"{source}: missing required ShapeVAE parameter(s) {missing}")
        cfg = cls(**dict(params))
        if cfg.ckpt_path is not None:
            raise InputError(f"{source}: ckpt_path is not supported; load weights with from_pretrained")
        if cfg.heads <= 0 or cfg.width % cfg.heads:
            raise InputError(f"{source}: width {cfg.width} must be divisible by heads {cfg.heads}")
        return cfg


HUNYUAN21_VAE: dict[str, Any] = dict(
    num_latents=4096, embed_dim=64, width=1024, heads=16, num_decoder_layers=16, num_encoder_layers=8,
    pc_size=81920, pc_sharpedge_size=0, point_feats=4, downsample_ratio=20, geo_decoder_downsample_ratio=1,
    geo_decoder_mlp_expand_ratio=4, geo_decoder_ln_post=True, num_freqs=8, include_pi=False, qkv_bias=False,
    qk_norm=True, label_type="binary", drop_path_rate=0.0, scale_factor=1.0039506158752403, use_ln_post=True,
)
"""The released Hunyuan3D-2.1 VAE `params` (reference §1.1)."""


def farthest_point_indices(points: Tensor, k: int, start: int) -> Tensor:
    """Farthest point sampling. `points [N, 3]` -> indices `[k]` int64, first index `start`.

    Greedy: each next point maximises the squared distance to the chosen set (first maximum on ties),
    as `torch_cluster.fps`. Deterministic given `start`.
    """
    n = points.shape[0]
    k = min(k, n)
    idx = torch.empty(k, dtype=torch.long, device=points.device)
    dist = torch.full((n,), float("inf"), dtype=torch.float32, device=points.device)
    pts = points.float()
    cur = torch.tensor([start], dtype=torch.long, device=points.device)
    for i in range(k):  # index_select / copy_: tensor[idx] is far slower on the CPU build
        idx[i:i + 1].copy_(cur)
        torch.minimum(dist, (pts - pts.index_select(0, cur)).square().sum(-1), out=dist)
        cur = torch.argmax(dist).view(1)
    return idx


class ShapeVAE(nn.Module):
    """Hunyuan3D-2.1 ShapeVAE. Construct with the upstream `params`: `ShapeVAE(**params)`.

    Submodules (= state-dict prefixes): `encoder`, `pre_kl`, `post_kl`, `transformer`, `geo_decoder`
    (the Fourier frequencies are a non-persistent buffer). Surfaces are rows `[xyz, feats]`,
    `C = 3 + point_feats` values, coordinates in the canonical cube [-1, 1]^3.
    """

    def __init__(self, **params: Any) -> None:
        super().__init__()
        cfg = VAEConfig.from_dict(params, source="ShapeVAE")
        self.config = cfg
        self.scale_factor = cfg.scale_factor
        self.latent_shape = (cfg.num_latents, cfg.embed_dim)
        self.fourier_embedder = FourierEmbedder(num_freqs=cfg.num_freqs, include_pi=cfg.include_pi)
        self.encoder = PointCrossAttentionEncoder(
            fourier_embedder=self.fourier_embedder, point_feats=cfg.point_feats, width=cfg.width,
            heads=cfg.heads, layers=cfg.num_encoder_layers, qkv_bias=cfg.qkv_bias,
            use_ln_post=cfg.use_ln_post, qk_norm=cfg.qk_norm)
        self.pre_kl = nn.Linear(cfg.width, cfg.embed_dim * 2)
        self.post_kl = nn.Linear(cfg.embed_dim, cfg.width)
        self.transformer = Transformer(width=cfg.width, layers=cfg.num_decoder_layers, heads=cfg.heads,
                                       qkv_bias=cfg.qkv_bias, qk_norm=cfg.qk_norm)
        r = cfg.geo_decoder_downsample_ratio
        self.geo_decoder = CrossAttentionDecoder(
            fourier_embedder=self.fourier_embedder, out_channels=1, width=cfg.width // r,
            heads=cfg.heads // r, mlp_expand_ratio=cfg.geo_decoder_mlp_expand_ratio, downsample_ratio=r,
            enable_ln_post=cfg.geo_decoder_ln_post, qkv_bias=cfg.qkv_bias, qk_norm=cfg.qk_norm)

    @classmethod
    def from_config(cls, config: VAEConfig) -> ShapeVAE:
        return cls(**dataclasses.asdict(config))

    # ------------------------------------------------------------------ encoding

    @property
    def _channels(self) -> int:
        return 3 + self.config.point_feats

    def sample_queries(self, surface: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Upstream query selection. `surface [B, N, C]` -> `(query_rows [B, Q, C], data_rows [B, N', C])`.

        As upstream `sample_points_and_latents`: the first `pc_size` rows are uniform samples, the next
        `pc_sharpedge_size` sharp-edge samples (N must equal their sum). Each part is shuffled by one random
        permutation (shared by the batch) and cut to `share * num_latents * downsample_ratio` rows (the
        data), then farthest point sampling with a random start per batch element picks that share of the
        `num_latents` queries (Q = num_latents in the usual configurations). Seeded by `generator`
        (default: a CPU generator seeded 0), so the result is deterministic.
        """
        cfg = self.config
        check_shape(surface, f"[B, N, {self._channels}]", "surface")
        n = surface.shape[1]
        if n != cfg.pc_size + cfg.pc_sharpedge_size:
            raise InputError(f"surface: the FPS encoder needs pc_size + pc_sharpedge_size = "
                             f"{cfg.pc_size + cfg.pc_sharpedge_size} rows, got {n} (or pass queries)")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        num_random_q = cfg.pc_size / (cfg.pc_size + cfg.pc_sharpedge_size) * cfg.num_latents
        parts = [(surface[:, :cfg.pc_size], num_random_q),
                 (surface[:, cfg.pc_size:], cfg.num_latents - num_random_q)]
        queries, data = [], []
        for rows, num_q in parts:
            size = min(int(num_q * cfg.downsample_ratio), rows.shape[1])
            if size == 0:
                continue
            perm = torch.randperm(rows.shape[1], generator=gen)[:size].to(surface.device)
            kept = rows.index_select(1, perm)
            # torch_cluster.fps takes ceil(size * ratio) points, the product in float32
            k = int(torch.ceil(torch.tensor(float(size)) * torch.tensor(num_q / size)).item())
            starts = torch.randint(size, (kept.shape[0],), generator=gen).tolist()
            idx = torch.stack([farthest_point_indices(kept[b, :, :3], k, starts[b]) for b in range(kept.shape[0])])
            queries.append(torch.gather(kept, 1, idx[..., None].expand(-1, -1, kept.shape[-1])))
            data.append(kept)
        return torch.cat(queries, dim=1), torch.cat(data, dim=1)

    def encode_pre_kl(self, surface: Tensor, queries: Tensor | None = None,
                      generator: torch.Generator | None = None,
                      debug: dict[str, Tensor] | None = None) -> Tensor:
        """Encoder output before `pre_kl`. `surface [B, N, C]`, `queries [B, Q, C]` -> `[B, Q, width]`.

        With `queries` (the paper's Encoder(S, q)), the queries attend to all N surface rows and any Q works.
        Without, queries and data come from `sample_queries(surface, generator)` (upstream mode).
        `debug` receives `after_cross_attn [B, Q, width]`.
        """
        c = self._channels
        check_shape(surface, f"[B, N, {c}]", "surface")
        if queries is None:
            queries, data = self.sample_queries(surface, generator)
        else:
            check_shape(queries, f"[{surface.shape[0]}, Q, {c}]", "queries")
            data = surface
        return self.encoder(queries, data, debug=debug)

    def encode_moments(self, surface: Tensor, queries: Tensor | None = None,
                       generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Posterior moments. `surface [B, N, C]` -> `(mean, logvar)` `[B, Q, embed_dim]` each.

        logvar is clamped to [-30, 20]. Arguments as `encode_pre_kl`.
        """
        moments = self.pre_kl(self.encode_pre_kl(surface, queries, generator))
        mean, logvar = moments.chunk(2, dim=-1)
        return mean, logvar.clamp(*LOGVAR_RANGE)

    def encode(self, surface: Tensor, queries: Tensor | None = None, sample_posterior: bool = False,
               generator: torch.Generator | None = None) -> Tensor:
        """`surface [B, N, 3 + point_feats]` -> latents `[B, Q, embed_dim]`, **unscaled**.

        `queries [B, Q, C]`: explicit query rows (any Q); None: upstream FPS selection of `num_latents`
        queries seeded by `generator` (see `sample_queries`). `sample_posterior=False` (default) returns the
        posterior mean; True returns mean + exp(logvar / 2) * eps with eps drawn from `generator`
        (default seed 0). The pipeline multiplies the result by `scale_factor`.
        """
        mean, logvar = self.encode_moments(surface, queries, generator)
        if not sample_posterior:
            return mean
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        eps = torch.randn(mean.shape, generator=gen, dtype=mean.dtype, device=gen.device).to(mean.device)
        return mean + torch.exp(0.5 * logvar) * eps

    # ------------------------------------------------------------------ decoding

    def decode(self, z: Tensor) -> Tensor:
        """Unscaled latents `z [B, T, embed_dim]` -> trunk tokens `[B, T, width]` (`post_kl` + transformer).

        Any T works (no positional embedding). Divide DiT-space latents by `scale_factor` first.
        """
        check_shape(z, f"[B, T, {self.config.embed_dim}]", "z")
        return self.transformer(self.post_kl(z))

    def forward(self, z: Tensor) -> Tensor:
        """Same as `decode` (upstream `forward`)."""
        return self.decode(z)

    def query_sdf(self, xyz: Tensor, tokens: Tensor, chunk_size: int | None = None) -> Tensor:
        """Geometry decoder. `xyz [B, M, 3]`, `tokens [B, T, width]` -> logits `[B, M]`, positive inside.

        The token keys/values are computed once; the points go through in chunks of `chunk_size`
        (None: all at once). Chunking is exact, points never interact. `xyz` enters the Fourier features
        in float32 (then the features are cast to the weights' dtype).
        """
        check_shape(tokens, f"[B, T, {self.config.width}]", "tokens")
        check_shape(xyz, f"[{tokens.shape[0]}, M, 3]", "xyz")
        kv = self.geo_decoder.keys_values(tokens)
        xyz = xyz.float()
        step = xyz.shape[1] if chunk_size is None else max(int(chunk_size), 1)
        outs = [self.geo_decoder(xyz[:, s:s + step], kv=kv)[..., 0] for s in range(0, xyz.shape[1], step)]
        return torch.cat(outs, dim=1) if outs else xyz.new_zeros(xyz.shape[:2])

    def sdf_fn(self, tokens: Tensor) -> Callable[[Tensor], Tensor]:
        """Bind one token set for `rpg_cli.mesh.volume`: `tokens [1, T, W]` or `[T, W]` -> `f(xyz [M, 3]) -> [M]`.

        The returned callable runs without gradients, computes the keys/values once, takes the points in
        float32 whatever the weights' dtype (Fourier features of bf16 coordinates would be far off) and
        returns float32.
        """
        if tokens.dim() == 2:
            tokens = tokens[None]
        check_shape(tokens, f"[1, T, {self.config.width}]", "tokens")
        with torch.no_grad():
            kv = self.geo_decoder.keys_values(tokens)

        def fn(xyz: Tensor) -> Tensor:
            with torch.no_grad():
                q = xyz.to(device=tokens.device, dtype=torch.float32)[None]
                return self.geo_decoder(q, kv=kv)[0, :, 0].float()

        return fn
