"""Silhouette consistency (rpg_cli.geometry.silhouette): distance maps, camera refinement, carving,
on an exact scene (an ellipsoid seen by three cameras; masks and points from ray intersections)."""

from __future__ import annotations

import math

import pytest
import torch

from rpg_cli.errors import InputError
from rpg_cli.geometry.cameras import camera_centers
from rpg_cli.geometry.silhouette import (
    _rodrigues,
    outside_distance,
    refine_cameras,
    sample_outside,
    silhouette_keep,
)

SIZE = 64
AXES = torch.tensor([0.9, 0.5, 0.35], dtype=torch.float64)
TILT = _rodrigues(torch.tensor([0.3, 0.5, -0.2], dtype=torch.float64))


def look_at(center: torch.Tensor) -> torch.Tensor:
    z = -center / center.norm()
    x = torch.linalg.cross(z, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    w = torch.eye(4, dtype=torch.float64)
    w[:3, :3], w[:3, 3] = R, -R @ center
    return w


def scene():
    """(w2c [3, 4, 4], K [3, 3, 3], masks [3, H, W], points [N, 3], view_index [N], pixels [N, 2])."""
    centers = torch.tensor([[0.0, 0.8, 4.0], [3.6, 1.2, -1.5], [-2.8, 2.0, -2.2]], dtype=torch.float64)
    w2c = torch.stack([look_at(c) for c in centers])
    K = torch.tensor([[70.0, 0, SIZE / 2], [0, 70.0, SIZE / 2], [0, 0, 1]], dtype=torch.float64).repeat(3, 1, 1)
    A = TILT @ torch.diag(1 / AXES**2) @ TILT.T
    vv, uu = torch.meshgrid(torch.arange(SIZE, dtype=torch.float64) + 0.5,
                            torch.arange(SIZE, dtype=torch.float64) + 0.5, indexing="ij")
    masks, pts, views, pix = [], [], [], []
    for v in range(3):
        R, c = w2c[v, :3, :3], camera_centers(w2c[v])
        rays = torch.stack([(uu - K[v, 0, 2]) / K[v, 0, 0], (vv - K[v, 1, 2]) / K[v, 1, 1], torch.ones_like(uu)], -1)
        d = rays @ R  # world directions (Rᵀ r)
        a = torch.einsum("hwi,ij,hwj->hw", d, A, d)
        b = 2 * torch.einsum("hwi,ij,j->hw", d, A, c)
        cc = c @ A @ c - 1
        disc = b**2 - 4 * a * cc
        hit = disc > 0
        s = (-b - torch.sqrt(disc.clamp(min=0))) / (2 * a)
        masks.append(hit)
        rows, cols = hit.nonzero(as_tuple=True)
        pts.append(c + s[hit][:, None] * d[hit])
        views.append(torch.full((rows.numel(),), v))
        pix.append(torch.stack([cols, rows], -1))
    return w2c, K, torch.stack(masks), torch.cat(pts), torch.cat(views), torch.cat(pix)


def rot_err_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    r = a[..., :3, :3] @ b[..., :3, :3].transpose(-1, -2)
    return torch.rad2deg(torch.acos(((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))


def project_all(P: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    xc = torch.einsum("vij,nj->vni", w2c[:, :3, :3], P) + w2c[:, None, :3, 3]
    return torch.stack([K[:, None, 0, 0] * xc[..., 0] / xc[..., 2] + K[:, None, 0, 2],
                        K[:, None, 1, 1] * xc[..., 1] / xc[..., 2] + K[:, None, 1, 2]], -1)


def perturb(w2c: torch.Tensor, deg: float, shift: float, skip_first: bool = False) -> torch.Tensor:
    out = w2c.clone()
    axes = torch.tensor([[0.2, 1.0, 0.1], [1.0, -0.3, 0.4], [-0.5, 0.2, 1.0]], dtype=torch.float64)
    for v in range(1 if skip_first else 0, w2c.shape[0]):
        E = _rodrigues(axes[v] / axes[v].norm() * math.radians(deg))
        out[v, :3, :3] = E @ w2c[v, :3, :3]
        out[v, :3, 3] = E @ w2c[v, :3, 3] + torch.tensor([shift, -shift, 2 * shift], dtype=torch.float64)
    return out


def test_outside_distance_is_euclidean_and_zero_inside():
    m = torch.zeros(1, 8, 9, dtype=torch.bool)
    m[0, 3, 2] = True
    d = outside_distance(m)
    assert d[0, 3, 2] == 0 and d[0, 3, 6] == pytest.approx(4.0) and d[0, 7, 5] == pytest.approx(5.0)
    assert torch.all(outside_distance(torch.zeros(1, 4, 4, dtype=torch.bool)) == 8.0)  # empty mask: H + W
    # lookups at pixel centres reproduce the map; outside the image the distance to the image is added
    uv = torch.tensor([[[2.5, 3.5], [6.5, 3.5], [-2.5, 3.5]]], dtype=torch.float64)
    got = sample_outside(d.double(), uv)[0]
    assert got[0] == pytest.approx(0.0, abs=1e-6) and got[1] == pytest.approx(4.0) and got[2] == pytest.approx(2.0 + 3.0)


def test_exact_scene_is_consistent_and_kept_whole():
    w2c, K, masks, pts, views, pix = scene()
    assert masks.sum() > 600
    keep = silhouette_keep(pts, views, masks, w2c, K, margin_px=1.0)
    assert keep.float().mean() > 0.99
    r = refine_cameras(pts, views, pix, masks, w2c, K, steps=0)
    assert r.inside_before > 0.97 and r.own_px_before < 0.01


def test_refinement_pulls_perturbed_cameras_back_to_the_masks():
    w2c, K, masks, pts, views, pix = scene()
    bad = perturb(w2c, deg=3.0, shift=0.06)
    r = refine_cameras(pts, views, pix, masks, bad, K)
    assert torch.all(rot_err_deg(r.w2c, w2c) < 0.6 * rot_err_deg(bad, w2c))
    # what the masks determine is the projection: every scene point lands (nearly) where the true camera puts it
    before = (project_all(pts, bad, K) - project_all(pts, w2c, K)).norm(dim=-1).mean()
    after = (project_all(pts, r.w2c, r.intrinsics) - project_all(pts, w2c, K)).norm(dim=-1).mean()
    assert after < 0.15 * before, (before, after)
    assert r.own_px_after < 0.15 * r.own_px_before and r.inside_after > r.inside_before
    assert torch.equal(r.points, pts)  # fixed points are returned as given
    # deterministic: the same call gives the same cameras, bit for bit
    assert torch.equal(refine_cameras(pts, views, pix, masks, bad, K).w2c, r.w2c)


def test_attached_points_follow_their_cameras_and_the_reference_view_stays():
    w2c, K, masks, pts, views, pix = scene()
    bad = perturb(w2c, deg=3.0, shift=0.05, skip_first=True)
    # depth × the perturbed cameras: exact depths, misplaced points in views 1 and 2
    depth = torch.einsum("nij,nj->ni", w2c[views, :3, :3], pts)[:, 2] + w2c[views, 2, 3]
    px = pix.double() + 0.5
    cam = torch.stack([(px[:, 0] - K[views, 0, 2]) / K[views, 0, 0], (px[:, 1] - K[views, 1, 2]) / K[views, 1, 1],
                       torch.ones_like(depth)], -1) * depth[:, None]
    moved = torch.einsum("nji,nj->ni", bad[views, :3, :3], cam - bad[views, :3, 3])
    r = refine_cameras(moved, views, pix, masks, bad, K, attached=True)
    assert torch.allclose(r.w2c[0], w2c[0]) and torch.allclose(r.intrinsics[0], K[0])
    assert torch.allclose(r.points[views == 0], moved[views == 0])
    err_before = (moved - pts).norm(dim=-1).mean()
    assert (r.points - pts).norm(dim=-1).mean() < 0.55 * err_before
    assert r.inside_after > 0.97 > r.inside_before
    # without the fusion term the silhouettes alone are satisfied sooner, farther from the truth
    loose = refine_cameras(moved, views, pix, masks, bad, K, attached=True, fusion=0.0)
    assert (r.points - pts).norm(dim=-1).mean() < (loose.points - pts).norm(dim=-1).mean()
    # each view's points still project onto their own pixels through the refined camera
    xc = torch.einsum("nij,nj->ni", r.w2c[views, :3, :3], r.points) + r.w2c[views, :3, 3]
    u = r.intrinsics[views, 0, 0] * xc[:, 0] / xc[:, 2] + r.intrinsics[views, 0, 2]
    assert torch.allclose(u, px[:, 0], atol=1e-6)


def test_carving_drops_points_outside_other_views_only():
    w2c, K, masks, pts, views, pix = scene()
    stray = torch.tensor([[0.0, 1.6, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)  # above the object; its centre
    P = torch.cat([pts, stray])
    vi = torch.cat([views, torch.tensor([0, 1])])
    keep = silhouette_keep(P, vi, masks, w2c, K)
    assert not keep[-2] and keep[-1]
    # a view's own mask is never tested: a single view keeps everything
    one = silhouette_keep(stray, torch.zeros(2, dtype=torch.long), masks[:1], w2c[:1], K[:1])
    assert one.all()


def test_bad_input_is_named():
    w2c, K, masks, pts, views, pix = scene()
    with pytest.raises(InputError, match="masks"):
        refine_cameras(pts, views, pix, masks.float(), w2c, K)
    with pytest.raises(InputError, match="view_index"):
        refine_cameras(pts, views + 5, pix, masks, w2c, K)
    with pytest.raises(InputError, match="w2c"):
        silhouette_keep(pts, views, masks, w2c[:2], K)
    with pytest.raises(InputError, match="margin_px"):
        silhouette_keep(pts, views, masks, w2c, K, margin_px=-1)
