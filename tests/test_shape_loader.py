"""Shape-model loader (official layout), key inventory, CFG velocity, multi-view conditioner, preprocessing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from rpg_cli.errors import InputError, WeightsError
from rpg_cli.models.hunyuan import loader
from rpg_cli.models.hunyuan.conditioner import (
    MultiViewConditioner,
    crop_intrinsics,
    foreground_crop_box,
    preprocess_image,
)
from rpg_cli.models.hunyuan.dit import ShapeDiT
from rpg_cli.models.hunyuan.velocity import make_velocity


def _shared() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.is_dir() else Path("/work/shared")


REF = _shared() / "reference"
GOLDEN = REF / "golden"
DIT_TINY = json.loads((GOLDEN / "dit_tiny.json").read_text())
DINO_TINY = json.loads((GOLDEN / "dino_tiny.json").read_text())
VAE_TINY = json.loads((GOLDEN / "vae_tiny.json").read_text())

try:
    from rpg_cli.models.hunyuan.vae import ShapeVAE  # noqa: F401

    HAVE_VAE = True
except ImportError:  # pragma: no cover - the VAE is another engineer's file
    HAVE_VAE = False
needs_vae = pytest.mark.skipif(not HAVE_VAE, reason="rpg_cli.models.hunyuan.vae not available")


def _keys_file() -> dict[str, tuple[int, ...]]:
    out = {}
    for line in (REF / "hunyuan3d21_keys.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, shape = line.split("\t")
        out[name] = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
    return out


def test_full_size_key_inventory_matches_reference():
    expected = _keys_file()
    assert len(expected) == 1601
    cfg = loader.hunyuan21_config() if HAVE_VAE else loader.make_config(loader.HUNYUAN21_DIT, {}, loader.HUNYUAN21_DINO)
    dit, cond, vae = loader.build_modules(cfg, multiview=False, device="meta", with_vae=HAVE_VAE)
    got = {}
    for part, m in (("model", dit), ("conditioner", cond), ("vae", vae)):
        if m is not None:
            got.update({f"{part}.{k}": tuple(v.shape) for k, v in m.state_dict().items()})
    if not HAVE_VAE:
        expected = {k: v for k, v in expected.items() if not k.startswith("vae.")}
    assert got == expected
    assert sum(p.numel() for p in dit.parameters()) == 3_050_758_720
    assert sum(p.numel() for p in cond.parameters()) == 304_368_640
    assert [i for i, b in enumerate(dit.blocks) if b.use_moe] == list(range(15, 21))
    assert [i for i, b in enumerate(dit.blocks) if b.skip_linear is not None] == list(range(11, 21))


# ------------------------------------------------------------------------------------ tiny bundle


def _tiny_modules(multiview: bool, seed: int = 0):
    torch.manual_seed(seed)
    dit = ShapeDiT(**DIT_TINY).eval()
    cond = MultiViewConditioner(DINO_TINY, multiview=multiview).eval()
    vae = ShapeVAE(**VAE_TINY).eval() if HAVE_VAE else None
    return {"model": dit, "conditioner": cond, "vae": vae}


def _config(rpg=None):
    return loader.make_config(DIT_TINY, VAE_TINY, DINO_TINY, rpg=rpg, image_size=56)


def _same(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == torch.float32
        assert torch.equal(sa[k], sb[k]), k


@needs_vae
@pytest.mark.parametrize("fmt", ["safetensors", "ckpt"])
def test_save_load_roundtrip_strict(tmp_path, fmt):
    mods = _tiny_modules(multiview=False)
    sub = loader.save_pretrained(mods, tmp_path, _config(), fmt=fmt)
    assert sub == tmp_path / "hunyuan3d-dit-v2-1"
    names = sorted(p.name for p in sub.iterdir())
    assert names == ["config.yaml", "model.safetensors" if fmt == "safetensors" else "model.ckpt"]
    if fmt == "ckpt":
        raw = torch.load(sub / "model.ckpt", weights_only=True)
        assert set(raw) == {"model", "vae", "conditioner"}
        assert "blocks.0.attn1.to_q.weight" in raw["model"]
    else:
        raw = load_file(str(sub / "model.safetensors"))
        assert "conditioner.main_image_encoder.model.embeddings.cls_token" in raw
    bundle = loader.from_pretrained(tmp_path)
    _same(bundle.dit, mods["model"])
    _same(bundle.conditioner, mods["conditioner"])
    _same(bundle.vae, mods["vae"])
    assert not bundle.multiview and bundle.max_views == 1 and bundle.conditioner.multiview is False
    assert bundle.scale_factor == VAE_TINY["scale_factor"]
    assert len(bundle.weights_id) == 64
    assert not bundle.dit.training
    counts = bundle.param_counts()
    assert counts["dit"] == sum(p.numel() for p in mods["model"].parameters())
    # the DiT subfolder itself is accepted too, and gives the same identity
    assert loader.from_pretrained(sub).weights_id == bundle.weights_id


@needs_vae
def test_multiview_checkpoint_and_rpg_block(tmp_path):
    mods = _tiny_modules(multiview=True)
    loader.save_pretrained(mods, tmp_path, _config(rpg={"max_views": 4, "kind": "rpg-tiny", "note": "x"}))
    bundle = loader.from_pretrained(tmp_path)
    assert bundle.multiview and bundle.conditioner.multiview
    assert bundle.max_views == 4 and bundle.rpg["kind"] == "rpg-tiny"
    _same(bundle.conditioner, mods["conditioner"])
    report = loader.inspect_pretrained(tmp_path)
    assert report["ok"] and report["multiview"]
    assert report["parts"]["conditioner"]["params"] == sum(p.numel() for p in mods["conditioner"].parameters())
    # different weights -> different identity
    other = tmp_path / "other"
    loader.save_pretrained(_tiny_modules(multiview=True, seed=1), other, _config(rpg={"max_views": 4}))
    assert loader.from_pretrained(other).weights_id != bundle.weights_id


@needs_vae
def test_vae_from_its_own_folder(tmp_path):
    mods = _tiny_modules(multiview=False)
    loader.save_pretrained(mods, tmp_path, _config(), vae_folder=True, vae_in_dit=False)
    assert not any(k.startswith("vae.") for k in load_file(str(tmp_path / "hunyuan3d-dit-v2-1" / "model.safetensors")))
    bundle = loader.from_pretrained(tmp_path)
    _same(bundle.vae, mods["vae"])
    (tmp_path / "hunyuan3d-vae-v2-1" / "model.safetensors").unlink()
    with pytest.raises(WeightsError, match="hunyuan3d-vae-v2-1"):
        loader.from_pretrained(tmp_path)


@needs_vae
def test_transformers5_dino_names_accepted(tmp_path):
    mods = _tiny_modules(multiview=False)
    sub = loader.save_pretrained(mods, tmp_path, _config())
    flat = load_file(str(sub / "model.safetensors"))
    flat = {k.replace("attention.attention.query", "attention.q_proj").replace("attention.output.dense", "attention.o_proj"): v
            for k, v in flat.items()}
    save_file(flat, str(sub / "model.safetensors"))
    _same(loader.from_pretrained(tmp_path).conditioner, mods["conditioner"])


# ------------------------------------------------------------------------------------ errors


@needs_vae
def test_weights_errors(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        loader.from_pretrained(tmp_path / "nope")
    with pytest.raises(WeightsError, match="hunyuan3d-dit-v2-1"):
        loader.from_pretrained(tmp_path)  # empty folder
    mods = _tiny_modules(multiview=False)
    sub = loader.save_pretrained(mods, tmp_path, _config())
    ckpt = sub / "model.safetensors"
    good = load_file(str(ckpt))

    ckpt.unlink()
    with pytest.raises(WeightsError, match="no checkpoint file"):
        loader.from_pretrained(tmp_path)

    bad = dict(good)
    bad["model.x_embedder.weight"] = torch.zeros(32, 17)
    save_file(bad, str(ckpt))
    with pytest.raises(WeightsError, match=r"model\.safetensors.*x_embedder\.weight.*\[32, 17\]"):
        loader.from_pretrained(tmp_path)

    bad = {k: v for k, v in good.items() if k != "model.final_layer.linear.bias"}
    bad["model.extra.weight"] = torch.zeros(3)
    save_file(bad, str(ckpt))
    with pytest.raises(WeightsError, match="1 missing.*final_layer.linear.bias.*1 unexpected.*extra.weight"):
        loader.from_pretrained(tmp_path)

    bad = dict(good)
    bad["model.x_embedder.bias"] = torch.zeros(32, dtype=torch.int64)
    save_file(bad, str(ckpt))
    with pytest.raises(WeightsError, match="int64"):
        loader.from_pretrained(tmp_path)

    bad = dict(good)
    bad["stray.weight"] = torch.zeros(1)
    save_file(bad, str(ckpt))
    with pytest.raises(WeightsError, match="top-level"):
        loader.from_pretrained(tmp_path)
    ckpt.unlink()

    pt = sub / "model.ckpt"
    torch.save([torch.zeros(2)], pt)
    with pytest.raises(WeightsError, match="not a state dict"):
        loader.from_pretrained(tmp_path)
    torch.save({"model": {"a": 3}}, pt)
    with pytest.raises(WeightsError, match="not a tensor"):
        loader.from_pretrained(tmp_path)
    torch.save({"model": loader.Path("x")}, pt)  # an arbitrary object: refused by weights_only
    with pytest.raises(WeightsError, match="weights-only"):
        loader.from_pretrained(tmp_path)
    pt.write_bytes(b"garbage")
    with pytest.raises(WeightsError, match="model.ckpt"):
        loader.from_pretrained(tmp_path)


# ------------------------------------------------------------------------------------ CFG velocity


class _Probe(torch.nn.Module):
    """A real tiny DiT that records each forward's batch size."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.dit = ShapeDiT(**DIT_TINY).eval()
        self.batches = []

    def forward(self, x, t, c):
        self.batches.append(x.shape[0])
        return self.dit(x, t, c)


def test_cfg_wrapper():
    probe = _Probe()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 12, 16, generator=g)
    ctx = torch.randn(2, 9, 64, generator=g)
    with torch.no_grad():
        v_c = probe.dit(x, torch.full((2,), 0.3), ctx)
        v_u = probe.dit(x, torch.full((2,), 0.3), torch.zeros_like(ctx))
    assert not torch.allclose(v_c, v_u)

    v1 = make_velocity(probe, ctx, guidance=1.0)
    out = v1(x, 0.3)
    assert v1.nfe == 1 and probe.batches == [2]
    torch.testing.assert_close(out, v_c, rtol=0, atol=1e-6)

    probe.batches.clear()
    v5 = make_velocity(probe, ctx, guidance=5.0)
    out5 = v5(x, 0.3)
    assert v5.nfe == 1 and v5.rows == 4 and probe.batches == [4]  # cond + uncond in one forward
    torch.testing.assert_close(out5, v_u + 5.0 * (v_c - v_u), rtol=1e-5, atol=1e-5)

    # unbatched [T, C] input with a [L, D] context
    single = make_velocity(probe, ctx[0], guidance=5.0)(x[0], 0.3)
    assert single.shape == (12, 16)
    torch.testing.assert_close(single, out5[0], rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------ conditioner


def _rays(v: int, p: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(v, p, 3, generator=g), dim=-1)
    o = torch.randn(v, 1, 3, generator=g).expand(v, p, 3)
    return torch.cat([d, torch.cross(o, d, dim=-1)], dim=-1)


def test_multiview_context():
    torch.manual_seed(0)
    cond = MultiViewConditioner(DINO_TINY, multiview=True).eval()
    images = torch.randn(3, 3, 56, 56)
    rays = _rays(3, 16, 0)
    with torch.no_grad():
        ctx = cond(images, rays)
        ctx_b = cond(images.unsqueeze(0), rays.unsqueeze(0))
        dino = cond.main_image_encoder(images)
        rays2 = rays.clone()
        rays2[1] = _rays(1, 16, 5)[0]
        ctx2 = cond(images, rays2)
    assert ctx.shape == (1, 3 * 17, 64)
    torch.testing.assert_close(ctx, ctx_b)
    per_view = ctx.view(3, 17, 64)
    torch.testing.assert_close(per_view[:, 0], dino[:, 0])  # CLS: zero ray embedding
    torch.testing.assert_close(per_view[:, 1:], dino[:, 1:] + cond.ray_proj(rays))
    diff = (ctx2 - ctx).view(3, 17, 64).abs().amax(dim=(1, 2))
    assert diff[1] > 1e-3 and diff[0] == 0 and diff[2] == 0  # changing view 1's rays changes only view 1
    assert torch.equal(cond.unconditional(ctx), torch.zeros_like(ctx))
    with pytest.raises(InputError, match="rays"):
        cond(images, None)
    with pytest.raises(InputError, match="rays"):
        cond(images, rays[:, :5])


def test_single_view_fallback():
    torch.manual_seed(0)
    cond = MultiViewConditioner(DINO_TINY, multiview=False).eval()
    assert cond.multiview is False and cond.ray_proj is None
    assert not any(k.startswith("ray_proj") for k in cond.state_dict())
    images = torch.randn(3, 3, 56, 56)
    with torch.no_grad():
        ctx = cond(images, _rays(3, 16, 0))
        ctx2 = cond(images, view_index=2)
        dino = cond.main_image_encoder(images)
    assert ctx.shape == (1, 17, 64)
    torch.testing.assert_close(ctx[0], dino[0])
    torch.testing.assert_close(ctx2[0], dino[2])


def test_plucker_rays_through_geometry():
    pytest.importorskip("rpg_cli.geometry.plucker")
    torch.manual_seed(0)
    cond = MultiViewConditioner(DINO_TINY, multiview=True).eval()
    K = torch.tensor([[[50.0, 0, 28], [0, 50.0, 28], [0, 0, 1]]]).repeat(2, 1, 1)
    w2c = torch.eye(4).repeat(2, 1, 1)
    w2c[1, :3, 3] = torch.tensor([0.0, 0.0, 3.0])
    rays = cond.patch_rays(K, w2c, 56, 56)
    assert rays.shape == (2, 16, 6)
    with torch.no_grad():
        assert cond(torch.randn(2, 3, 56, 56), rays).shape == (1, 34, 64)


def test_preprocess_image_crop_box_and_mapping():
    h, w = 300, 400
    rgb = np.zeros((h, w, 3), np.uint8)
    mask = np.zeros((h, w), np.uint8)
    rgb[100:200, 150:190] = (255, 0, 0)  # a red block, 40 wide x 100 tall
    mask[100:200, 150:190] = 255
    img, box = preprocess_image(rgb, mask)
    assert img.shape == (3, 518, 518) and img.dtype == torch.float32
    x0, y0, x1, y1 = box
    assert x1 - x0 == y1 - y0 == 118  # ceil(100 / 0.85)
    assert (y0 + y1) / 2 == 150 and (x0 + x1) / 2 == 170  # object centred
    assert foreground_crop_box(mask) == box
    mean = torch.tensor([0.485, 0.456, 0.406])
    std = torch.tensor([0.229, 0.224, 0.225])
    rgb01 = img.permute(1, 2, 0) * std + mean
    s = 518 / (x1 - x0)
    centre = rgb01[int((150 - y0) * s), int((170 - x0) * s)]
    torch.testing.assert_close(centre, torch.tensor([1.0, 0.0, 0.0]), atol=0.02, rtol=0)
    torch.testing.assert_close(rgb01[5, 5], torch.ones(3), atol=1e-4, rtol=0)  # white background / padding
    # the block's left edge lands at (150 - x0) * s in the output
    row = rgb01[259, :, 1]  # green channel: 0 inside the block, 1 on white
    edge = int(torch.nonzero(row < 0.5)[0])
    assert abs(edge - (150 - x0) * s) <= 2
    # crop_intrinsics maps the same way
    K = torch.tensor([[300.0, 0, 200], [0, 300.0, 150], [0, 0, 1]])
    K2 = crop_intrinsics(K, box)
    torch.testing.assert_close(K2[0, 2], torch.tensor((200 - x0) * s))
    torch.testing.assert_close(K2[0, 0], torch.tensor(300 * s))
    with pytest.raises(InputError, match="mask"):
        preprocess_image(rgb, np.zeros((h, w), bool))
    with pytest.raises(InputError, match="mask"):
        preprocess_image(rgb, mask[:10])


def test_preprocess_pads_beyond_image():
    rgb = np.full((64, 64, 3), 0.2, np.float32)
    img, box = preprocess_image(rgb, np.ones((64, 64), bool))
    assert box[0] < 0 and box[2] > 64  # the box extends past the image: white padding
    rgb01 = img.permute(1, 2, 0) * torch.tensor([0.229, 0.224, 0.225]) + torch.tensor([0.485, 0.456, 0.406])
    torch.testing.assert_close(rgb01[2, 259], torch.ones(3), atol=1e-4, rtol=0)
    torch.testing.assert_close(rgb01[259, 259], torch.full((3,), 0.2), atol=1e-4, rtol=0)


# ------------------------------------------------------------------------------------ rpg info


@needs_vae
def test_rpg_info_json(tmp_path):
    from typer.testing import CliRunner

    from rpg_cli.cli.app import app

    loader.save_pretrained(_tiny_modules(multiview=True), tmp_path, _config(rpg={"max_views": 4}))
    res = CliRunner().invoke(app, ["info", "--weights", str(tmp_path), "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["ok"] and rep["multiview"] and rep["max_views"] == 4
    assert set(rep["parts"]) == {"vae", "dit", "conditioner"}
    assert rep["parts"]["dit"]["params"] == sum(p.numel() for p in ShapeDiT(**DIT_TINY).parameters())
    sub = tmp_path / "hunyuan3d-dit-v2-1"
    flat = load_file(str(sub / "model.safetensors"))
    del flat["model.final_layer.linear.bias"]
    save_file(flat, str(sub / "model.safetensors"))
    res = CliRunner().invoke(app, ["info", "--weights", str(tmp_path), "--json"])
    assert res.exit_code == 2
    assert json.loads(res.stdout)["parts"]["dit"]["missing"] == ["final_layer.linear.bias"]
