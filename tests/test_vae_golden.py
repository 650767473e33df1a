"""ShapeVAE against the upstream golden tensors (shared/reference/golden/vae_tiny.*) and the checkpoint layout."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from rpg_cli.errors import InputError
from rpg_cli.models.hunyuan.vae import HUNYUAN21_VAE, ShapeVAE, VAEConfig, farthest_point_indices


def _shared() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.exists() else Path("/work/shared")


REF = _shared() / "reference"
GOLDEN = REF / "golden"


@pytest.fixture(scope="module")
def golden() -> dict[str, torch.Tensor]:
    return load_file(str(GOLDEN / "vae_tiny.safetensors"))


@pytest.fixture(scope="module")
def tiny_cfg() -> dict:
    return json.loads((GOLDEN / "vae_tiny.json").read_text())


@pytest.fixture(scope="module")
def vae(golden, tiny_cfg) -> ShapeVAE:
    model = ShapeVAE(**tiny_cfg).eval()
    weights = {k[len("weights."):]: v for k, v in golden.items() if k.startswith("weights.")}
    model.load_state_dict(weights, strict=True)
    return model


def assert_close(mine: torch.Tensor, ref: torch.Tensor) -> None:
    assert mine.shape == ref.shape
    err = (mine - ref).abs().max().item()
    assert err <= 1e-5 * ref.abs().max().item(), f"max abs err {err:.3g} vs max |golden| {ref.abs().max():.3g}"


@torch.no_grad()
def test_case_a_encode_with_explicit_queries(vae, golden):
    surface, queries = golden["inputs.enc_surface"], golden["inputs.enc_query_rows"]
    assert torch.equal(queries, surface[:, golden["inputs.enc_query_idx"]])
    debug: dict[str, torch.Tensor] = {}
    latents = vae.encode_pre_kl(surface, queries, debug=debug)
    assert_close(debug["after_cross_attn"], golden["debug.enc_after_cross_attn"])
    assert_close(latents, golden["outputs.enc_latents"])
    mean, logvar = vae.encode_moments(surface, queries)
    assert_close(mean, golden["outputs.enc_mean"])
    assert_close(logvar, golden["outputs.enc_logvar"])
    assert_close(vae.encode(surface, queries), golden["outputs.enc_mean"])
    # the data order does not matter (upstream shuffles it)
    perm = torch.randperm(surface.shape[1], generator=torch.Generator().manual_seed(3))
    assert_close(vae.encode(surface[:, perm], queries), golden["outputs.enc_mean"])


@torch.no_grad()
def test_case_b_decode_and_geometry_decoder(vae, golden):
    z = golden["inputs.dec_z"]
    assert_close(vae.post_kl(z), golden["debug.dec_post_kl"])
    tokens = vae.decode(z)
    assert_close(tokens, golden["outputs.dec_tokens"])
    assert_close(vae(z), golden["outputs.dec_tokens"])
    ref = golden["outputs.geo_logits"][..., 0]
    xyz = golden["inputs.geo_xyz"]
    assert_close(vae.query_sdf(xyz, golden["outputs.dec_tokens"]), ref)
    assert_close(vae.query_sdf(xyz, golden["outputs.dec_tokens"], chunk_size=77), ref)
    # the volume-decoding callable for one token set
    fn = vae.sdf_fn(golden["outputs.dec_tokens"][1:2])
    assert_close(fn(xyz[1]), ref[1])


def test_case_c_fourier_embed(vae, golden):
    out = vae.fourier_embedder(golden["inputs.fourier_points"])
    assert_close(out, golden["outputs.fourier_embed"])
    assert "fourier_embedder.frequencies" not in vae.state_dict()


@torch.no_grad()
def test_query_count_and_token_count_are_free(vae, golden):
    surface = golden["inputs.enc_surface"]
    for q in (1, 7, 45):
        queries = surface[:, :q]
        z = vae.encode(surface, queries)
        assert z.shape == (1, q, 16)
        mean, logvar = vae.encode_moments(surface, queries)
        assert mean.shape == logvar.shape == (1, q, 16)
    # with fewer data rows than pc_size too (explicit queries need no FPS)
    assert vae.encode(surface[:, :100], surface[:, :9]).shape == (1, 9, 16)
    z = torch.randn(3, 5, 16, generator=torch.Generator().manual_seed(0))
    tokens = vae.decode(z)
    assert tokens.shape == (3, 5, 64)
    assert vae.query_sdf(torch.rand(3, 11, 3), tokens, chunk_size=4).shape == (3, 11)
    # no positional embedding: permuting the queries permutes the latents
    perm = torch.tensor([4, 0, 6, 2, 1, 5, 3])
    assert_close(vae.encode(surface, surface[:, perm]), vae.encode(surface, surface[:, :7])[:, perm])


@torch.no_grad()
def test_upstream_fps_mode_is_seeded(vae, golden):
    surface = golden["inputs.enc_surface"]
    q1, d1 = vae.sample_queries(surface, torch.Generator().manual_seed(5))
    q2, _ = vae.sample_queries(surface, torch.Generator().manual_seed(5))
    q3, _ = vae.sample_queries(surface, torch.Generator().manual_seed(6))
    assert q1.shape == (1, 32, 7) and d1.shape == (1, 640, 7)
    assert torch.equal(q1, q2) and not torch.equal(q1, q3)
    # the queries are FPS of rows of the (shuffled) surface
    rows = {tuple(r) for r in surface[0].tolist()}
    assert all(tuple(r) in rows for r in q1[0].tolist())
    assert sorted(map(tuple, d1[0].tolist())) == sorted(rows)
    idx = farthest_point_indices(d1[0, :, :3], 32, int((d1[0, :, :3] == q1[0, 0, :3]).all(-1).nonzero()[0]))
    assert torch.equal(d1[0, idx], q1[0])
    z = vae.encode(surface)
    assert z.shape == (1, 32, 16) and torch.equal(z, vae.encode(surface))
    assert_close(vae.encode(surface, generator=torch.Generator().manual_seed(5)), vae.encode(surface, q1))
    with pytest.raises(InputError, match="pc_size"):
        vae.encode(surface[:, :600])
    with pytest.raises(InputError, match="surface"):
        vae.encode(surface[..., :6])


def test_farthest_point_indices_is_greedy_fps():
    pts = torch.randn(300, 3, generator=torch.Generator().manual_seed(0))
    idx = farthest_point_indices(pts, 20, start=4)
    assert idx[0] == 4 and len(set(idx.tolist())) == 20
    for i in range(1, 20):  # each pick maximises the distance to the picks before it
        d = torch.cdist(pts, pts[idx[:i]]).min(dim=1).values
        assert d[idx[i]] == d.max()


@torch.no_grad()
def test_posterior_sampling(vae, golden):
    surface, queries = golden["inputs.enc_surface"], golden["inputs.enc_query_rows"]
    mean, logvar = vae.encode_moments(surface, queries)
    a = vae.encode(surface, queries, sample_posterior=True, generator=torch.Generator().manual_seed(1))
    b = vae.encode(surface, queries, sample_posterior=True, generator=torch.Generator().manual_seed(1))
    eps = torch.randn(mean.shape, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    assert_close(a, mean + torch.exp(0.5 * logvar) * eps)


def _keys_file() -> dict[str, tuple[int, ...]]:
    out = {}
    for line in (REF / "hunyuan3d21_keys.txt").read_text().splitlines():
        if line.startswith("vae."):
            name, shape = line.split("\t")
            out[name[len("vae."):]] = tuple(int(s) for s in re.findall(r"\d+", shape))
    return out


def test_full_size_layout_matches_checkpoint_keys():
    expected = _keys_file()
    with torch.device("meta"):
        model = ShapeVAE(**HUNYUAN21_VAE)
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == expected
    assert sum(v.numel() for v in model.parameters()) == 327_746_177
    assert model.scale_factor == pytest.approx(1.0039506158752403)
    assert model.latent_shape == (4096, 64)


def test_strict_load_of_a_saved_state_dict(tmp_path, golden):
    cfg = dict(HUNYUAN21_VAE, num_latents=16, embed_dim=8, width=32, heads=2, num_decoder_layers=2,
               num_encoder_layers=1, pc_size=320, downsample_ratio=20)
    torch.manual_seed(0)
    a = ShapeVAE(**cfg).eval()
    with torch.no_grad():
        for p in a.parameters():
            p.copy_(torch.randn_like(p) * 0.1)
    # the saved names are the checkpoint's (the vae.* key names with the block counts of this config)
    names = {re.sub(r"resblocks\.\d+", "resblocks.N", k) for k in a.state_dict()}
    assert names == {re.sub(r"resblocks\.\d+", "resblocks.N", k) for k in _keys_file()}
    save_file(a.state_dict(), str(tmp_path / "model.safetensors"))
    b = ShapeVAE(**cfg).eval()
    b.load_state_dict(load_file(str(tmp_path / "model.safetensors")), strict=True)
    surface = golden["inputs.enc_surface"][:, :320]
    with torch.no_grad():
        assert torch.equal(a.encode(surface), b.encode(surface))
        z = torch.randn(1, 16, 8)
        xyz = torch.rand(1, 50, 3) * 2 - 1
        assert torch.equal(a.query_sdf(xyz, a.decode(z)), b.query_sdf(xyz, b.decode(z)))
    with pytest.raises(RuntimeError):
        b.load_state_dict({k: v for k, v in a.state_dict().items() if "ln_post" not in k}, strict=True)


def test_config_validation(tiny_cfg):
    cfg = VAEConfig.from_dict(tiny_cfg)
    assert cfg.include_pi is False and cfg.qk_norm is True
    defaults = VAEConfig.from_dict({k: tiny_cfg[k] for k in
                                    ("num_latents", "embed_dim", "width", "heads", "num_decoder_layers")})
    assert (defaults.num_encoder_layers, defaults.pc_sharpedge_size, defaults.include_pi, defaults.qkv_bias,
            defaults.qk_norm, defaults.point_feats) == (8, 5120, True, True, False, 3)
    with pytest.raises(InputError, match="unknown"):
        ShapeVAE(**tiny_cfg, num_heads=4)
    with pytest.raises(InputError, match="missing"):
        VAEConfig.from_dict({"width": 64})
    with pytest.raises(InputError, match="divisible"):
        ShapeVAE(**dict(tiny_cfg, heads=3))
    assert ShapeVAE.from_config(cfg).config == cfg
