"""Cameras (dataset convention, canonical frame, yaw rule, similarity transforms) and Plücker rays."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from rpg_cli.errors import InputError
from rpg_cli.geometry.cameras import (
    DATASET_TO_CANONICAL,
    camera_centers,
    canonical_yaw_k,
    canonical_yaw_rotation,
    dataset_cameras_to_canonical,
    intrinsics_from_fov,
    invert_se3,
    load_transforms,
    opengl_to_opencv_c2w,
    project_points,
    transform_cameras,
)
from rpg_cli.geometry.plucker import patch_ray_embedding, ray_map
from rpg_cli.io.mesh import load_mesh


def _shared() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.is_dir() else Path("/work/shared")


REAL = sorted((_shared() / "data" / "real").glob("*/render_cond/transforms.json"))


def _rand_rot(g: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _rand_w2c(g: torch.Generator, v: int) -> torch.Tensor:
    m = torch.zeros(v, 4, 4, dtype=torch.float64)
    for i in range(v):
        m[i, :3, :3] = _rand_rot(g)
        m[i, :3, 3] = torch.randn(3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 4.0], dtype=torch.float64)
    m[:, 3, 3] = 1
    return m


def test_invert_se3_both_shapes() -> None:
    g = torch.Generator().manual_seed(0)
    m = _rand_w2c(g, 3)
    inv = invert_se3(m)
    assert torch.allclose(inv @ m, torch.eye(4, dtype=torch.float64).expand(3, 4, 4), atol=1e-12)
    inv34 = invert_se3(m[:, :3, :])
    assert inv34.shape == (3, 3, 4)
    assert torch.allclose(inv34, inv[:, :3, :])
    with pytest.raises(InputError):
        invert_se3(torch.zeros(3, 3))


def test_opengl_to_opencv_flips_y_and_z() -> None:
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    cv = opengl_to_opencv_c2w(c2w)
    assert torch.equal(cv[:3, 0], torch.tensor([1.0, 0, 0]))
    assert torch.equal(cv[:3, 1], torch.tensor([0, -1.0, 0]))
    assert torch.equal(cv[:3, 2], torch.tensor([0, 0, -1.0]))
    assert torch.equal(cv[:3, 3], c2w[:3, 3])


def test_intrinsics_from_fov() -> None:
    k = intrinsics_from_fov(math.radians(90.0), 512, 256)
    assert torch.allclose(k, torch.tensor([[256.0, 0, 256], [0, 256.0, 128], [0, 0, 1]]), atol=1e-4)
    kb = intrinsics_from_fov(torch.tensor([math.radians(60), math.radians(90)]), 100, 100)
    assert kb.shape == (2, 3, 3) and abs(float(kb[0, 0, 0]) - 50 / math.tan(math.radians(30))) < 1e-3
    with pytest.raises(InputError):
        intrinsics_from_fov(0.0, 10, 10)


def test_dataset_to_canonical_matrix() -> None:
    x = torch.tensor([0.1, 0.2, 0.3, 1.0])
    assert torch.allclose(DATASET_TO_CANONICAL @ x, torch.tensor([0.2, 0.6, -0.4, 1.0]))


@pytest.mark.parametrize(
    "deg,k", [(0, 0), (44, 0), (46, 1), (100, 1), (-100, -1), (179, 2), (-179, -2), (-46, -1), (135.5, 2)]
)
def test_canonical_yaw_k(deg: float, k: int) -> None:
    phi = math.radians(deg)
    c0 = torch.tensor([3 * math.sin(phi), 0.7, 3 * math.cos(phi)])
    assert canonical_yaw_k(c0) == k
    c1 = canonical_yaw_rotation(c0) @ c0
    phi1 = math.degrees(math.atan2(float(c1[0]), float(c1[2])))
    assert -45.0 <= phi1 <= 45.0
    assert abs(float(c1[1]) - 0.7) < 1e-6
    # exact rotation: a multiple of 90° with integer entries
    r = canonical_yaw_rotation(c0)
    assert torch.equal(r, r.round())


def test_yaw_100_degrees_ends_at_10() -> None:
    phi = math.radians(100.0)
    c0 = torch.tensor([math.sin(phi), 0.0, math.cos(phi)])
    c1 = canonical_yaw_rotation(c0) @ c0
    assert abs(math.degrees(math.atan2(float(c1[0]), float(c1[2]))) - 10.0) < 1e-4


def test_transform_cameras_keeps_pixels_and_scales_depth() -> None:
    g = torch.Generator().manual_seed(1)
    w2c = _rand_w2c(g, 4)
    pts = torch.randn(50, 3, generator=g, dtype=torch.float64) * 0.5
    k = torch.tensor([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]], dtype=torch.float64)
    s = torch.eye(4, dtype=torch.float64)
    scale = 2.5
    s[:3, :3] = scale * _rand_rot(g)
    s[:3, 3] = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    pts2 = pts @ s[:3, :3].T + s[:3, 3]
    w2c2 = transform_cameras(w2c, s)
    for v in range(4):
        uv, z = project_points(pts, k, w2c[v])
        uv2, z2 = project_points(pts2, k, w2c2[v])
        assert torch.allclose(uv, uv2, atol=1e-8)
        assert torch.allclose(z2, scale * z, atol=1e-8)
        assert torch.allclose(w2c2[v, :3, :3] @ w2c2[v, :3, :3].T, torch.eye(3, dtype=torch.float64), atol=1e-10)
    # camera centres follow the similarity
    assert torch.allclose(camera_centers(w2c2), camera_centers(w2c) @ s[:3, :3].T + s[:3, 3], atol=1e-8)
    assert transform_cameras(w2c[:, :3, :], s).shape == (4, 3, 4)
    bad = torch.eye(4, dtype=torch.float64)
    bad[0, 1] = 0.5
    with pytest.raises(InputError):
        transform_cameras(w2c, bad)


def _mask(path: str) -> np.ndarray:
    a = np.asarray(Image.open(path).convert("RGBA"))[..., 3] > 0
    return cv2.dilate(a.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0


def _inside(uv: torch.Tensor, z: torch.Tensor, mask: np.ndarray) -> float:
    h, w = mask.shape
    u = np.floor(uv[:, 0].numpy()).astype(np.int64)
    v = np.floor(uv[:, 1].numpy()).astype(np.int64)
    ok = (z.numpy() > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    hit = np.zeros(len(u), bool)
    hit[ok] = mask[v[ok], u[ok]]
    return float(hit.mean())


@pytest.mark.skipif(not REAL, reason="shared/data/real not available")
@pytest.mark.parametrize("tj", REAL, ids=lambda p: p.parent.parent.name)
def test_dataset_projection_lands_in_mask(tj: Path) -> None:
    cams = load_transforms(tj)
    assert cams.w2c.shape == (24, 4, 4) and cams.intrinsics.shape == (24, 3, 3)
    assert (cams.width, cams.height) == (512, 512)
    assert cams.aabb is not None and cams.aabb.shape == (2, 3)
    verts, _ = load_mesh(tj.parent / "mesh.ply")
    mv = torch.from_numpy(verts).to(torch.float64)
    world = torch.stack([mv[:, 0], -mv[:, 2], mv[:, 1]], 1)  # mesh (x, y, z) is world (x, -z, y)
    w2c = cams.w2c.to(torch.float64)
    k = cams.intrinsics.to(torch.float64)
    w2c_c, s = dataset_cameras_to_canonical(w2c, ref_index=0)
    # canonical mesh: x2 and yaw-rotated, equal to S applied to the world points
    c0_unrotated = camera_centers(transform_cameras(w2c[0], DATASET_TO_CANONICAL.double()))
    canon = (2.0 * mv) @ canonical_yaw_rotation(c0_unrotated.float()).double().T
    assert torch.allclose(canon, world @ s[:3, :3].double().T, atol=1e-6)
    # reference camera azimuth ends in [-45°, 45°] in the canonical frame
    c0 = camera_centers(w2c_c[0])
    assert abs(math.degrees(math.atan2(float(c0[0]), float(c0[2])))) <= 45.0 + 1e-6
    step = 1 if len(cams.files) <= 8 else 3
    for v in range(0, len(cams.files), step):
        mask = _mask(cams.files[v])
        uv, z = project_points(world, k[v], w2c[v])
        assert _inside(uv, z, mask) >= 0.99
        uv2, _ = project_points(canon, k[v], w2c_c[v])
        assert torch.allclose(uv, uv2, atol=1e-3)


def test_load_transforms_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        load_transforms(tmp_path / "nope.json")
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(InputError, match="transforms.json"):
        load_transforms(tmp_path)
    (tmp_path / "transforms.json").write_text('{"frames": [{"file_path": "a.png"}]}')
    with pytest.raises(InputError, match="frame 0"):
        load_transforms(tmp_path, 10, 10)


def test_ray_map_directions_and_moments() -> None:
    g = torch.Generator().manual_seed(2)
    w2c = _rand_w2c(g, 2).float()
    k = torch.tensor([[[50.0, 0, 16], [0, 40.0, 12], [0, 0, 1]]] * 2)
    rays = ray_map(k, w2c, 24, 32)
    assert rays.shape == (2, 24, 32, 6)
    d, m = rays[..., :3], rays[..., 3:]
    assert torch.allclose(d.norm(dim=-1), torch.ones(2, 24, 32), atol=1e-5)
    o = camera_centers(w2c)
    # a point along the ray projects back to the pixel centre
    for v in range(2):
        p = o[v] + 3.0 * d[v, 5, 7]
        uv, z = project_points(p[None], k[v], w2c[v])
        assert z[0] > 0
        assert torch.allclose(uv[0], torch.tensor([7.5, 5.5]), atol=1e-3)
        # moment is o x d, orthogonal to d and the same for any point on the ray
        assert torch.allclose(m[v, 5, 7], torch.linalg.cross(p, d[v, 5, 7]), atol=1e-4)
    assert float((d * m).sum(-1).abs().max()) < 1e-4
    # identity camera: principal-point ray is +z, moment 0
    eye = torch.eye(4)[None]
    kk = torch.tensor([[[10.0, 0, 1.0], [0, 10.0, 1.0], [0, 0, 1]]])
    r = ray_map(kk, eye, 2, 2)
    dd = r[0, 0, 0, :3]
    assert torch.allclose(dd, torch.nn.functional.normalize(torch.tensor([-0.05, -0.05, 1.0]), dim=0), atol=1e-6)
    assert torch.allclose(r[..., 3:], torch.zeros(1, 2, 2, 3))


def test_patch_ray_embedding_row_major_means() -> None:
    g = torch.Generator().manual_seed(3)
    w2c = _rand_w2c(g, 2)[:, :3, :].float()
    k = torch.tensor([[[30.0, 0, 14], [0, 30.0, 7], [0, 0, 1]]] * 2)
    emb = patch_ray_embedding(k, w2c, 14, 28, 7)
    assert emb.shape == (2, 2 * 4, 6)
    rays = ray_map(k, w2c, 14, 28)
    # token 5 = patch row 1, column 1
    assert torch.allclose(emb[:, 5], rays[:, 7:14, 7:14].mean(dim=(1, 2)), atol=1e-6)
    assert torch.allclose(emb[:, 3], rays[:, 0:7, 21:28].mean(dim=(1, 2)), atol=1e-6)
    with pytest.raises(InputError):
        patch_ray_embedding(k, w2c, 15, 28, 7)
