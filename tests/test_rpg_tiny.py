"""The shipped rpg-tiny weights: load through the official `from_pretrained` paths, carry the recorded
config, give finite outputs of the right shapes, and the VAE actually reconstructs a test-split shape."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from rpg_cli.corpus import make_shape, sample_mesh_surface, split_seeds
from rpg_cli.geometry.fps import farthest_point_sample
from rpg_cli.mesh.marching import extract_mesh
from rpg_cli.mesh.volume import decode_dense
from rpg_cli.metrics import chamfer_l1, sample_surface
from rpg_cli.models.hunyuan.loader import from_pretrained as load_shape
from rpg_cli.models.vggt.vggt import from_pretrained as load_vggt

WEIGHTS = Path(__file__).resolve().parents[1] / "src" / "rpg_cli" / "weights" / "rpg-tiny"
SHAPE_DIR = WEIGHTS / "hunyuan3d-dit-v2-1"
VGGT_DIR = WEIGHTS / "ca-vggt"


@pytest.fixture(scope="module")
def shape_model():
    return load_shape(WEIGHTS)


@pytest.fixture(scope="module")
def vggt_model():
    return load_vggt(VGGT_DIR)


def test_shipped_files_small_and_in_official_layout():
    files = [SHAPE_DIR / "config.yaml", SHAPE_DIR / "model.safetensors", VGGT_DIR / "config.json",
             VGGT_DIR / "model.safetensors"]
    for f in files:
        assert f.is_file(), f
    total = sum(f.stat().st_size for f in WEIGHTS.rglob("*") if f.is_file())
    assert total <= 40 * 2**20
    from safetensors import safe_open

    with safe_open(str(SHAPE_DIR / "model.safetensors"), framework="pt") as f:
        heads = {k.split(".", 1)[0] for k in f.keys()}
    assert heads == {"model", "vae", "conditioner"}
    cfg = yaml.safe_load((SHAPE_DIR / "config.yaml").read_text())
    for part in ("model", "vae", "conditioner", "image_processor", "scheduler"):
        assert {"target", "params"} <= set(cfg[part])


def test_shape_model_config(shape_model):
    m = shape_model
    cfg = yaml.safe_load((SHAPE_DIR / "config.yaml").read_text())
    T = m.vae.config.num_latents
    assert T % 2 == 0 and T == cfg["vae"]["params"]["num_latents"]
    assert m.multiview and cfg["rpg"]["multiview"] is True
    assert m.max_views == cfg["rpg"]["max_views"] >= 4
    assert cfg["rpg"]["image_size"] % 14 == 0
    assert m.scale_factor == pytest.approx(cfg["vae"]["params"]["scale_factor"])
    assert m.scale_factor != 1.0  # computed from the training latents
    assert cfg["rpg"]["training"]["vae"]["steps"] > 0


def test_dit_and_conditioner_outputs(shape_model):
    m = shape_model
    size = int(m.rpg["image_size"])
    views = 2
    g = torch.Generator().manual_seed(0)
    images = torch.randn(1, views, 3, size, size, generator=g)
    p = (size // 14) ** 2
    rays = torch.randn(1, views, p, 6, generator=g)
    ctx = m.conditioner(images, rays)
    assert ctx.shape == (1, views * (1 + p), m.dit.context_dim)
    T, Cc = m.vae.config.num_latents, m.vae.config.embed_dim
    x = torch.randn(1, T, Cc, generator=g)
    v = m.dit(x, torch.tensor([0.3]), ctx)
    assert v.shape == (1, T, Cc) and torch.isfinite(v).all()
    # the condition matters: the unconditional (zero) context gives a different velocity
    v0 = m.dit(x, torch.tensor([0.3]), torch.zeros_like(ctx))
    assert (v - v0).abs().max() > 1e-4


def test_vggt_config_and_outputs(vggt_model):
    import json

    cfg = json.loads((VGGT_DIR / "config.json").read_text())
    assert cfg["rpg"]["kind"] == "ca-vggt" and vggt_model.kind == "ca-vggt"
    assert cfg["rpg"]["max_views"] == 8
    size = cfg["rpg"]["image_size"]
    imgs = torch.rand(1, 2, 3, size, size, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        out = vggt_model(imgs)
    assert out["pose_enc"].shape == (1, 2, 9)
    assert out["depth"].shape == (1, 2, size, size, 1)
    assert out["world_points"].shape == (1, 2, size, size, 3)
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert torch.isfinite(out[k]).all(), k
    assert (out["depth_conf"] >= 1).all()  # 1 + exp(x): exactly 1.0 in float32 where x is very negative


def _vae_round_trip_cd(vae, v: torch.Tensor, f: torch.Tensor, resolution: int = 40) -> float:
    """CD-L1 between a mesh and the shipped VAE's decoding of its surface cloud (dense grid, no alignment)."""
    pts, nrm = sample_mesh_surface(v, f, vae.config.pc_size, seed=0)
    rows = torch.cat([pts, nrm, torch.zeros(pts.shape[0], 1)], 1)[None]
    q = rows[:, farthest_point_sample(pts, vae.config.num_latents, start=0)]
    with torch.no_grad():
        z = vae.encode(rows, q)
        tokens = vae.decode(z)
    vol = decode_dense(vae.sdf_fn(tokens), resolution=resolution, bounds=1.01)
    mv, mf = extract_mesh(vol.grid, bounds=1.01)
    pred, _ = sample_surface(mv.numpy(), mf.numpy(), n=5000, seed=0)
    gt, _ = sample_surface(v.numpy(), f.numpy(), n=5000, seed=1)
    return float(chamfer_l1(pred, gt))


def test_vae_reconstructs_a_test_split_shape(shape_model):
    seed = split_seeds("test")[3]
    v, f = make_shape("sofa", seed).mesh(64)  # a legacy category rpg-tiny v1 was trained on
    cd = _vae_round_trip_cd(shape_model.vae, v, f)
    assert np.isfinite(cd) and cd < 0.08, cd


def test_vae_reconstructs_the_cube_that_fills_the_canonical_cube(shape_model):
    # the basic solid v1's VAE could not represent (tools/bench_vae.py at octree 256: v1 0.203, v2-xs 0.035): its
    # faces lie on the cube's, 0.01 inside the decoding bounds. Here, at 40^3: v2-xs 0.054, v1 0.230.
    corners = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    quads = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))  # outward normals
    faces = torch.tensor([tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))])
    cd = _vae_round_trip_cd(shape_model.vae, corners, faces)
    assert np.isfinite(cd) and cd < 0.08, cd
