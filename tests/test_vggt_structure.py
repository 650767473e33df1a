"""VGGT checkpoint layout (full size on the meta device), loading/saving, errors, pose round trip, preprocessing."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from rpg_cli.errors import InputError, WeightsError
from rpg_cli.models.vggt import VGGT, from_pretrained, preprocess_images, save_pretrained, weights_identity
from rpg_cli.models.vggt.pose_enc import extri_intri_to_pose_encoding, mat_to_quat, pose_encoding_to_extri_intri


def _reference_dir() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared" / "reference"
    return p if p.is_dir() else Path("/work/shared/reference")


REF = _reference_dir()


def _official_keys() -> dict[str, list[int]]:
    keys = {}
    for line in (REF / "vggt_keys.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, shape = line.split("\t")
        if not name.startswith("track_head."):
            keys[name] = json.loads(shape)
    return keys


def test_full_size_state_dict_matches_official_layout():
    with torch.device("meta"):
        model = VGGT()
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    official = _official_keys()
    assert len(official) == 1403
    assert sorted(set(official) - set(ours)) == []
    assert sorted(set(ours) - set(official)) == []
    wrong = {k: (ours[k], official[k]) for k in official if ours[k] != official[k]}
    assert wrong == {}
    assert sum(math.prod(s) for s in ours.values()) == 1_190_596_120
    assert model.needed_layers() == {4, 11, 17, 23}


def test_from_config_empty_is_vggt_1b():
    with torch.device("meta"):
        model = VGGT.from_config({})
    assert model.aggregator.patch_embed.pos_embed.shape == (1, 1370, 1024)
    assert len(model.aggregator.frame_blocks) == 24 and len(model.camera_head.trunk) == 4
    assert model.kind == "vggt"


def _tiny_config() -> dict:
    cfg = json.loads((REF / "golden" / "vggt_tiny.json").read_text())
    cfg["rpg"] = {"kind": "ca-vggt", "max_views": 4, "image_size": 56}
    return cfg


def _tiny_weights() -> dict[str, torch.Tensor]:
    sd = load_file(str(REF / "golden" / "vggt_tiny.safetensors"))
    return {k: v for k, v in sd.items() if not k.startswith(("input.", "output."))}


@pytest.fixture(scope="module")
def tiny_model():
    model = VGGT.from_config(_tiny_config()).eval()
    model.load_state_dict(_tiny_weights(), strict=True)
    return model


@pytest.mark.parametrize("fmt", ["safetensors", "pt"])
def test_save_and_load_official_layout(tiny_model, tmp_path, fmt):
    path = save_pretrained(tiny_model, tmp_path, fmt=fmt)  # the config it was built from
    assert path.name == ("model.safetensors" if fmt == "safetensors" else "model.pt")
    # an official checkpoint also carries track_head.* tensors: they are ignored
    if fmt == "pt":
        sd = torch.load(path, weights_only=True)
        sd["track_head.tracker.query_ref_token"] = torch.zeros(1, 2, 388)
        torch.save(sd, path)
    assert from_pretrained(tmp_path, kind="vggt").kind == "vggt"  # the argument overrides rpg.kind
    loaded = from_pretrained(tmp_path)
    assert loaded.kind == "ca-vggt" and loaded.rpg_config["max_views"] == 4
    assert not loaded.training
    ref = tiny_model.state_dict()
    got = loaded.state_dict()
    assert set(got) == set(ref)
    assert all(torch.equal(got[k], ref[k]) for k in ref)
    assert loaded.weights_identity == hashlib.sha256(path.read_bytes()).hexdigest() == weights_identity(tmp_path)
    gold = load_file(str(REF / "golden" / "vggt_tiny.safetensors"))
    with torch.no_grad():
        out = loaded(gold["input.a.images"])
    err = (out["world_points"] - gold["output.a.world_points"]).abs().max()
    assert float(err) <= 1e-5 * float(gold["output.a.world_points"].abs().max())  # buffers rebuilt after meta load


def test_loading_errors(tiny_model, tmp_path):
    with pytest.raises(WeightsError, match="model.safetensors"):
        from_pretrained(tmp_path)  # empty folder
    with pytest.raises(WeightsError, match="not found"):
        from_pretrained(tmp_path / "nope")
    # wrong shapes: a tiny checkpoint under a config whose aggregator is wider
    cfg = _tiny_config()
    save_pretrained(tiny_model, tmp_path, cfg)
    bad = json.loads(json.dumps(cfg))
    bad["camera_head"]["kwargs"]["mlp_ratio"] = 4
    (tmp_path / "config.json").write_text(json.dumps(bad))
    with pytest.raises(WeightsError, match=r"model\.safetensors.*wrong shapes.*camera_head\.trunk\.0\.mlp\.fc1"):
        from_pretrained(tmp_path)
    # no config.json = full-size VGGT-1B, which the tiny tensors do not fit
    (tmp_path / "config.json").unlink()
    with pytest.raises(WeightsError, match="do not match"):
        from_pretrained(tmp_path)
    # missing key
    save_pretrained(tiny_model, tmp_path, cfg)
    sd = load_file(str(tmp_path / "model.safetensors"))
    sd.pop("camera_head.embed_pose.weight")
    save_file(sd, str(tmp_path / "model.safetensors"))
    with pytest.raises(WeightsError, match="missing.*camera_head.embed_pose.weight"):
        from_pretrained(tmp_path)
    # unknown kind and unreadable file
    with pytest.raises(WeightsError, match="kind"):
        from_pretrained(tmp_path, kind="dust3r")
    (tmp_path / "model.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="cannot be read"):
        from_pretrained(tmp_path)
    assert issubclass(WeightsError, InputError)
    with pytest.raises(InputError, match="multiple of the patch size"):
        tiny_model(torch.rand(1, 3, 50, 56))


def _random_rotations(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(n, 3, 3)


def test_pose_encoding_round_trip():
    h, w = 392, 518
    rot = _random_rotations(6, 1).float().reshape(2, 3, 3, 3)
    t = torch.randn(2, 3, 3, generator=torch.Generator().manual_seed(2))
    ext = torch.cat([rot, t[..., None]], dim=-1)
    intr = torch.zeros(2, 3, 3, 3)
    intr[..., 0, 0], intr[..., 1, 1] = 400.0, 350.0
    intr[..., 0, 2], intr[..., 1, 2], intr[..., 2, 2] = w / 2, h / 2, 1.0
    enc = extri_intri_to_pose_encoding(ext, intr, (h, w))
    assert enc.shape == (2, 3, 9)
    assert torch.allclose(enc[..., 3:7].norm(dim=-1), torch.ones(2, 3), atol=1e-6)
    assert torch.allclose(enc[..., 7], 2 * torch.atan(torch.tensor(h / 2 / 350.0)).expand(2, 3))
    ext2, intr2 = pose_encoding_to_extri_intri(enc, (h, w))
    assert torch.allclose(ext2, ext, atol=1e-5)
    assert torch.allclose(intr2, intr, rtol=1e-5)
    # XYZW: a rotation of angle a about +z has quaternion (0, 0, sin(a/2), cos(a/2))
    a = 0.7
    rz = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    assert torch.allclose(mat_to_quat(rz), torch.tensor([0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]), atol=1e-6)


def test_preprocess_crop_and_pad_boxes():
    g = torch.Generator().manual_seed(0)
    land = torch.rand(300, 400, 3, generator=g)  # 4:3 landscape
    port = torch.rand(400, 300, 3, generator=g)  # portrait
    imgs, boxes = preprocess_images([land], mode="crop", target_size=518)
    assert imgs.shape == (1, 3, 392, 518)
    assert torch.allclose(boxes[0], torch.tensor([0.0, 0.0, 400.0, 300.0]))
    imgs, boxes = preprocess_images([port], mode="crop", target_size=518)
    new_h = round(400 * 518 / 300 / 14) * 14  # 686, centre-cropped to 518
    top = (new_h - 518) // 2
    assert imgs.shape == (1, 3, 518, 518)
    assert torch.allclose(boxes[0], torch.tensor([0.0, top * 400 / new_h, 300.0, (top + 518) * 400 / new_h]))
    imgs, boxes = preprocess_images([land, port], mode="pad", target_size=56)
    assert imgs.shape == (2, 3, 56, 56)
    # landscape: 56 x 42 content, 7 white rows above and below
    assert torch.equal(imgs[0, :, :7], torch.ones(3, 7, 56)) and torch.equal(imgs[0, :, -7:], torch.ones(3, 7, 56))
    assert abs(float(imgs[0, :, 7:49].mean()) - 0.5) < 0.05  # the content, not white
    x0, y0, x1, y1 = boxes[0].tolist()
    assert (x0, x1) == (0.0, 400.0) and y0 < 0 < 300 < y1 and math.isclose(y1 - y0, 400.0, rel_tol=1e-6)
    # mixed shapes in crop mode are padded white to the largest size, boxes stay linear maps
    imgs, boxes = preprocess_images([land, port], mode="crop", target_size=56)
    assert imgs.shape == (2, 3, 56, 56)
    x0, y0, x1, y1 = boxes[0].tolist()
    assert math.isclose((300 - y0) * 56 / (y1 - y0), 7 + 42, rel_tol=1e-6)  # bottom edge of the content
    # RGBA is composited over white; bad input is an InputError
    rgba = torch.zeros(28, 28, 4)
    out, _ = preprocess_images([rgba], mode="crop", target_size=28)
    assert torch.allclose(out, torch.ones(1, 3, 28, 28))
    with pytest.raises(InputError, match="image 0"):
        preprocess_images([torch.rand(10, 10)])
    with pytest.raises(InputError, match="mode"):
        preprocess_images([land], mode="squash")


def test_aggregator_patch_embed_kinds():
    from rpg_cli.models.vggt.aggregator import Aggregator

    agg = Aggregator(img_size=28, embed_dim=32, depth=2, num_heads=2, patch_embed="conv").eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        agg.camera_token.copy_(torch.randn(agg.camera_token.shape, generator=g))
        agg.register_token.copy_(torch.randn(agg.register_token.shape, generator=g))
    assert "patch_embed.proj.weight" in agg.state_dict() and "patch_embed.cls_token" not in agg.state_dict()
    with torch.no_grad():
        tokens, start = agg(torch.rand(1, 3, 3, 28, 42))
    assert start == 5 and len(tokens) == 2 and tokens[1].shape == (1, 3, 5 + 2 * 3, 64)
    # frame 0 gets special-token slot 0, the other frames slot 1: identical inputs, different outputs
    with torch.no_grad():
        same, _ = agg(torch.rand(1, 1, 3, 28, 28).expand(1, 3, 3, 28, 28))
    assert not torch.allclose(same[1][0, 0], same[1][0, 1]) and torch.allclose(same[1][0, 1], same[1][0, 2], atol=1e-6)
    with torch.device("meta"):
        small = Aggregator(img_size=518, embed_dim=384, depth=2, num_heads=6, patch_embed="dinov2_vits14_reg")
        giant = Aggregator(img_size=518, embed_dim=1536, depth=2, num_heads=24, patch_embed="dinov2_vitg2_reg")
    assert len(small.patch_embed.blocks) == 12 and small.patch_embed.pos_embed.shape == (1, 1370, 384)
    assert "patch_embed.blocks.39.mlp.w12.weight" in giant.state_dict()
    with pytest.raises(ValueError, match="patch_embed"):
        Aggregator(embed_dim=384, depth=2, num_heads=6, patch_embed="dinov2_vitl14_reg")  # width mismatch
