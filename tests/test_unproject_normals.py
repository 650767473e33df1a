"""Unprojection, point selection, point-map / PCA normals and canonicalisation of VGGT-1B outputs."""

from __future__ import annotations

import math

import pytest
import torch

from rpg_cli.errors import InputError
from rpg_cli.geometry.canonicalize import canonicalize_vggt, estimate_up, rotation_between
from rpg_cli.geometry.normals import pca_normals, point_map_normals
from rpg_cli.geometry.unproject import depth_to_world_points, select_points


def look_at_w2c(centre: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """OpenCV camera-from-world [3, 4] at `centre` looking at `target`, image up ≈ `up`."""
    z = target - centre
    z = z / z.norm()
    x = torch.linalg.cross(z, up)  # right = forward × up (OpenCV: y down)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    r = torch.stack([x, y, z])
    return torch.cat([r, (-r @ centre)[:, None]], dim=1)


def intrinsics(f: float, w: int, h: int) -> torch.Tensor:
    return torch.tensor([[f, 0.0, w / 2], [0.0, f * 1.1, h / 2], [0.0, 0.0, 1.0]])


def sphere_depth(w2c: torch.Tensor, k: torch.Tensor, h: int, w: int, radius: float, offset: float = 0.5):
    """Ray-cast a sphere at the origin: z-depth [H, W] (inf on misses)."""
    r, t = w2c[:, :3].double(), w2c[:, 3].double()
    centre_cam = t  # world origin in camera coordinates
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64) + offset,
                          torch.arange(w, dtype=torch.float64) + offset, indexing="ij")
    d = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(k.double()).T  # z = 1 rays
    a = (d * d).sum(-1)
    b = -2 * (d @ centre_cam)
    c = centre_cam @ centre_cam - radius ** 2
    disc = b * b - 4 * a * c
    s = (-b - torch.sqrt(disc.clamp(min=0))) / (2 * a)
    return torch.where(disc > 0, s, torch.full_like(s, math.inf)).float()


UP = torch.tensor([0.0, 1.0, 0.0])


def two_cameras():
    c0 = torch.tensor([0.3, 0.4, 3.0])
    c1 = torch.tensor([-2.5, 1.0, 1.2])
    return torch.stack([look_at_w2c(c0, torch.zeros(3), UP), look_at_w2c(c1, torch.zeros(3), UP)])


def test_unproject_plane_matches_known_geometry():
    # camera 0 at the origin looking down +z at the plane z = 2; camera 1 rotated and translated
    h, w = 12, 16
    k = intrinsics(20.0, w, h)
    w2c0 = torch.cat([torch.eye(3), torch.zeros(3, 1)], 1)
    depth = torch.full((1, h, w), 2.0)
    pts = depth_to_world_points(depth, w2c0[None], k[None])
    assert pts.shape == (1, h, w, 3)
    assert torch.allclose(pts[..., 2], torch.full((1, h, w), 2.0))
    # pixel (col 3, row 5), centre convention: x = (3.5 - 8) * 2 / 20, y = (5.5 - 6) * 2 / 22
    assert torch.allclose(pts[0, 5, 3], torch.tensor([(3.5 - 8) * 2 / 20, (5.5 - 6) * 2 / 22, 2.0]), atol=1e-6)
    upstream = depth_to_world_points(depth[..., None], w2c0[None], k[None], pixel_offset=0.0)
    assert torch.allclose(upstream[0, 5, 3, :2], torch.tensor([(3 - 8) * 2 / 20, (5 - 6) * 2 / 22]), atol=1e-6)
    # a moved camera: projecting the unprojected points gives back the pixels and depths
    w2c1 = look_at_w2c(torch.tensor([1.0, -0.5, -2.0]), torch.tensor([0.0, 0.0, 1.0]), UP)
    d1 = torch.rand(1, h, w, generator=torch.Generator().manual_seed(0)) + 1.0
    p1 = depth_to_world_points(d1, w2c1[None], k[None])[0]
    cam = p1 @ w2c1[:, :3].T + w2c1[:, 3]
    assert torch.allclose(cam[..., 2], d1[0], atol=1e-5)
    uv = (cam @ k.T)[..., :2] / cam[..., 2:3]
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    assert torch.allclose(uv, torch.stack([u, v], -1).float(), atol=1e-4)


def test_unproject_sphere_and_select():
    h, w = 24, 32
    w2c = two_cameras()
    k = intrinsics(30.0, w, h).expand(2, 3, 3)
    depth = torch.stack([sphere_depth(w2c[i], k[i], h, w, 0.8) for i in range(2)])
    pts = depth_to_world_points(depth, w2c, k)
    hit = torch.isfinite(depth)
    assert int(hit.sum()) > 200
    assert torch.allclose(pts[hit].norm(dim=-1), torch.full((int(hit.sum()),), 0.8), atol=1e-4)
    # confidence rising with the row index; the mask drops the left half of view 1
    conf = 1.0 + torch.arange(h, dtype=torch.float32)[None, :, None].expand(2, h, w).clone()
    masks = hit.clone()
    masks[1, :, : w // 2] = False
    p, c, view, pix = select_points(pts, conf, masks, drop_percentile=20)
    thr = torch.quantile(conf[masks], 0.2)
    assert p.shape[1] == 3 and p.shape[0] == c.shape[0] == view.shape[0] == pix.shape[0]
    assert int(p.shape[0]) == int((masks & (conf >= thr)).sum())
    assert bool((c >= thr).all()) and float(c.min()) > float(conf[masks].min())
    assert torch.equal(pts[view, pix[:, 1], pix[:, 0]], p)
    assert bool((pix[view == 1, 0] >= w // 2).all())
    p2, c2, _, _ = select_points(pts, conf, masks, conf_threshold=10.0)
    assert bool((c2 >= 10).all()) and int(p2.shape[0]) == int((masks & (conf >= 10)).sum())
    p3, *_ = select_points(pts, conf, None, drop_percentile=0)  # non-finite (missed) pixels always dropped
    assert int(p3.shape[0]) == int(hit.sum())
    with pytest.raises(InputError, match="masks"):
        select_points(pts, conf, masks.float())


def test_point_map_normals_of_sphere_are_radial_and_face_camera():
    h, w = 40, 48
    w2c = two_cameras()
    k = intrinsics(45.0, w, h).expand(2, 3, 3)
    depth = torch.stack([sphere_depth(w2c[i], k[i], h, w, 1.0) for i in range(2)])
    pts = depth_to_world_points(depth, w2c, k)
    n = point_map_normals(pts, w2c)
    assert n.shape == pts.shape
    hit = torch.isfinite(depth)
    # interior pixels (all 8 neighbours hit the sphere) have a well-defined normal
    inner = hit.clone()
    inner[:, 1:-1, 1:-1] &= hit[:, :-2, 1:-1] & hit[:, 2:, 1:-1] & hit[:, 1:-1, :-2] & hit[:, 1:-1, 2:]
    inner[:, [0, -1]] = False
    inner[:, :, [0, -1]] = False
    cos = (n[inner] * pts[inner] / pts[inner].norm(dim=-1, keepdim=True)).sum(-1)
    assert float(cos.median()) > 0.999 and float(cos.min()) > 0.95
    centres = torch.stack([-(w2c[i, :, :3].T @ w2c[i, :, 3]) for i in range(2)])
    to_cam = centres[:, None, None, :] - pts
    assert bool(((n[inner] * to_cam[inner]).sum(-1) > 0).all())
    assert torch.equal(n[~hit], torch.zeros_like(n[~hit]))  # undefined where the point is not finite


def test_pca_normals_of_sphere_point_outward():
    g = torch.Generator().manual_seed(0)
    p = torch.randn(1500, 3, generator=g)
    p = p / p.norm(dim=-1, keepdim=True) * 0.7 + torch.tensor([0.2, -0.1, 0.4])
    n = pca_normals(p, k=16)
    radial = (p - torch.tensor([0.2, -0.1, 0.4])) / 0.7
    cos = (n * radial).sum(-1)
    assert n.shape == (1500, 3) and torch.allclose(n.norm(dim=-1), torch.ones(1500), atol=1e-5)
    assert float(cos.min()) > 0.95
    unoriented = pca_normals(p, k=16, orient=None)
    assert torch.allclose((unoriented * radial).sum(-1).abs(), cos, atol=1e-5)
    with pytest.raises(InputError):
        pca_normals(p[:, :2])


def _vggt_like_scene():
    """Level, upright cameras on a ring around a box (raised, looking horizontally, so each camera's up is
    the world up); returned in camera 0's frame at an odd scale, as VGGT-1B predicts."""
    g = torch.Generator().manual_seed(1)
    box = (torch.rand(4000, 3, generator=g) - 0.5) * torch.tensor([1.0, 0.5, 0.7])  # longest side 1.0 along x
    cams = []
    for az in (20.0, 80.0, 150.0, -60.0):
        a = math.radians(az)
        centre = 2.5 * torch.tensor([math.sin(a), 0.4, math.cos(a)])
        cams.append(look_at_w2c(centre, torch.tensor([0.0, float(centre[1]), 0.0]), UP))
    w2c = torch.stack(cams)
    to_cam0 = torch.eye(4)
    to_cam0[:3] = w2c[0]
    scale = 0.37
    pts = (box @ w2c[0, :, :3].T + w2c[0, :, 3]) * scale  # camera-0 frame, arbitrary scale
    w2c_v = []
    for m in w2c:  # express every camera in the camera-0 world at that scale
        m4 = torch.eye(4)
        m4[:3] = m
        rel = m4 @ torch.linalg.inv(to_cam0)
        rel[:3, 3] *= scale
        w2c_v.append(rel[:3])
    return box, pts, torch.stack(w2c_v)


def test_estimate_up_and_canonicalize_recover_up_and_unit_cube():
    box, pts, w2c = _vggt_like_scene()
    up = estimate_up(w2c)
    # the true up (+Y in the scene) expressed in camera 0's frame is R0 · (0, 1, 0) = -y axis = (0, -1, 0)
    assert torch.allclose(up, torch.tensor([0.0, -1.0, 0.0]), atol=1e-5)
    # a tilted (pitched-down) single camera: up is its own -y axis in the world
    tilted = look_at_w2c(torch.tensor([0.0, 2.0, 2.0]), torch.zeros(3), UP)
    assert torch.allclose(estimate_up(tilted[None]), -tilted[1, :3], atol=1e-6)
    out, w2c_out, sim = canonicalize_vggt(pts, w2c, percentiles=(0.0, 100.0))
    assert out.shape == pts.shape and w2c_out.shape == w2c.shape and sim.shape == (4, 4)
    # up recovered: the box's vertical extent is 0.5 of its longest side; longest side spans [-1, 1]
    # canonical height is a positive affine function of the scene's height alone
    design = torch.stack([box[:, 1], torch.ones(len(box))], dim=1).double()
    coef = torch.linalg.lstsq(design, out[:, 1:2].double()).solution[:, 0]
    assert float(coef[0]) > 0 and float((design @ coef - out[:, 1].double()).abs().max()) < 1e-4
    # and the horizontal plane maps to the horizontal plane with the same scale (a similarity)
    design_h = torch.cat([box[:, [0, 2]], torch.ones(len(box), 1)], dim=1).double()
    sol = torch.linalg.lstsq(design_h, out[:, [0, 2]].double()).solution
    assert torch.allclose(sol[:2].T @ sol[:2], float(coef[0]) ** 2 * torch.eye(2, dtype=torch.float64), atol=1e-4)
    lo, hi = out.min(0).values, out.max(0).values
    assert torch.allclose((hi + lo) / 2, torch.zeros(3), atol=1e-5)
    assert math.isclose(float((hi - lo).max()), 2.0, rel_tol=1e-5)
    assert torch.allclose(estimate_up(w2c_out), UP, atol=1e-5)
    # camera 0 ends up on +Z (azimuth ~0) and every point still projects to the same place
    c0 = -(w2c_out[0, :, :3].T @ w2c_out[0, :, 3])
    assert abs(math.degrees(math.atan2(float(c0[0]), float(c0[2])))) < 10.0
    for i in range(4):
        before = pts @ w2c[i, :, :3].T + w2c[i, :, 3]
        after = out @ w2c_out[i, :, :3].T + w2c_out[i, :, 3]
        assert torch.allclose(after[:, :2] / after[:, 2:], before[:, :2] / before[:, 2:], atol=1e-4)
    # robust percentiles ignore a far outlier
    noisy = torch.cat([pts, torch.tensor([[50.0, 50.0, 50.0]])])
    out2, _, _ = canonicalize_vggt(noisy, w2c)
    assert float(out2[:-1].abs().max()) < 1.2


def test_rotation_between_handles_opposite_vectors():
    a = torch.tensor([0.0, -1.0, 0.0])
    r = rotation_between(a, torch.tensor([0.0, 1.0, 0.0]))
    assert torch.allclose(r @ a.double(), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)
    assert math.isclose(float(torch.linalg.det(r)), 1.0, rel_tol=1e-9)
