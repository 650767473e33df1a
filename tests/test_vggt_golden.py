"""Exactness of the VGGT re-implementation against the upstream golden files (golden/README_vggt.md).

Tolerance (README_vggt.md): max |ours − golden| ≤ 1e-5 · max |golden| per output tensor; integers exact.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from rpg_cli.models.vggt import VGGT
from rpg_cli.models.vggt.dinov2 import DinoVisionTransformer
from rpg_cli.models.vggt.pose_enc import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri


def _golden_dir() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared" / "reference" / "golden"
    return p if p.is_dir() else Path("/work/shared/reference/golden")


GOLDEN = _golden_dir()
TOL = 1e-5


def assert_close(ours: torch.Tensor, ref: torch.Tensor, name: str) -> None:
    assert tuple(ours.shape) == tuple(ref.shape), f"{name}: shape {tuple(ours.shape)} != {tuple(ref.shape)}"
    err = float((ours.detach().double() - ref.double()).abs().max())
    scale = float(ref.double().abs().max())
    assert err <= TOL * scale, f"{name}: max err {err:.3e} > {TOL} * {scale:.3e}"


def _split(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in sd.items() if not k.startswith(("input.", "output."))}


@pytest.fixture(scope="module")
def tiny():
    sd = load_file(str(GOLDEN / "vggt_tiny.safetensors"))
    cfg = json.loads((GOLDEN / "vggt_tiny.json").read_text())
    model = VGGT.from_config(cfg).eval()
    model.load_state_dict(_split(sd), strict=True)
    return model, sd


@pytest.mark.parametrize("case", ["a", "b"])
def test_tiny_vggt_outputs(tiny, case):
    model, sd = tiny
    images = sd[f"input.{case}.images"]
    with torch.no_grad():
        vit = model.aggregator.patch_embed
        b, s = images.shape[:2]
        norm = (images - model.aggregator._resnet_mean) / model.aggregator._resnet_std
        dino = vit(norm.reshape(b * s, *images.shape[2:]))["x_norm_patchtokens"]
        tokens, psi = model.aggregator(images)
        out = model(images)
    assert_close(dino, sd[f"output.{case}.dino_patch_tokens"], "dino_patch_tokens")
    assert psi == int(sd[f"output.{case}.patch_start_idx"][0]) == 5
    assert len(tokens) == 4
    for i, t in enumerate(tokens):
        assert_close(t, sd[f"output.{case}.aggregated_tokens.{i}"], f"aggregated_tokens.{i}")
    for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "extrinsic", "intrinsic"):
        assert_close(out[key], sd[f"output.{case}.{key}"], key)
    assert_close(torch.stack(out["pose_enc_list"]), sd[f"output.{case}.pose_enc_list"], "pose_enc_list")


def test_tiny_vggt_unbatched_input_adds_batch(tiny):
    model, sd = tiny
    images = sd["input.a.images"]
    with torch.no_grad():
        out = model(images[0])
    assert out["depth"].shape == (1, 3, 56, 56, 1)
    assert_close(out["world_points"], sd["output.a.world_points"], "world_points")


def test_tiny_vggt_keep_layers_matches_full(tiny):
    model, sd = tiny
    images = sd["input.b.images"]
    with torch.no_grad():
        kept, _ = model.aggregator(images, keep_layers=[3])
    assert kept[0] is None and kept[3] is not None
    assert_close(kept[3], sd["output.b.aggregated_tokens.3"], "aggregated_tokens.3")


@pytest.mark.parametrize("case", ["a", "b", "c"])
def test_dino_register_patch_embed(case):
    sd = load_file(str(GOLDEN / "vggt_dino_tiny.safetensors"))
    cfg = json.loads((GOLDEN / "vggt_dino_tiny.json").read_text())
    vit = DinoVisionTransformer(**cfg["kwargs"]).eval()
    vit.load_state_dict(_split(sd), strict=True)
    x = sd[f"input.{case}.x"]
    with torch.no_grad():
        out = vit(x)
        n = (x.shape[2] // 14) * (x.shape[3] // 14)
        pos = vit.interpolate_pos_encoding(n, x.shape[2], x.shape[3], x.dtype)
    assert_close(pos, sd[f"output.{case}.pos_embed_used"], "pos_embed_used")
    for key in ("x_norm_patchtokens", "x_norm_clstoken", "x_norm_regtokens", "x_prenorm"):
        assert_close(out[key], sd[f"output.{case}.{key}"], key)


def test_pose_encoding_conversions():
    sd = load_file(str(GOLDEN / "vggt_poseenc.safetensors"))
    hw = tuple(int(v) for v in sd["input.image_size_hw"])
    assert hw == (294, 518)
    enc = extri_intri_to_pose_encoding(sd["input.extrinsics"], sd["input.intrinsics"], hw)
    assert_close(enc, sd["output.pose_enc"], "pose_enc")
    assert bool((enc[..., 6] >= 0).all())
    ext, intr = pose_encoding_to_extri_intri(sd["output.pose_enc"], hw)
    assert_close(ext, sd["output.roundtrip_extrinsics"], "roundtrip_extrinsics")
    assert_close(intr, sd["output.roundtrip_intrinsics"], "roundtrip_intrinsics")
    ext, intr = pose_encoding_to_extri_intri(sd["input.raw_pose_enc"], hw)
    assert_close(ext, sd["output.raw_extrinsics"], "raw_extrinsics")
    assert_close(intr, sd["output.raw_intrinsics"], "raw_intrinsics")
