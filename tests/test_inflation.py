"""The single-view inflation (rpg_cli.geometry.inflation): local thickness of exact masks, and the inflated solid
of a disc (a ball) and of a strip (a cylinder) seen by a framed orbit camera."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rpg_cli.geometry.inflation import inflate_silhouette, local_thickness
from rpg_cli.geometry.silhouette_poses import orbit_w2c

SIZE = 128
FOCAL = 300.0
DEPTH = 4.0
K = torch.tensor([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1]], dtype=torch.float64)
YY, XX = np.mgrid[:SIZE, :SIZE] + 0.5


def disc(cx: float, cy: float, r: float) -> np.ndarray:
    return (XX - cx) ** 2 + (YY - cy) ** 2 <= r * r


def test_local_thickness_is_the_largest_inscribed_disc_through_each_pixel():
    body, arm = disc(40, 64, 30), np.zeros((SIZE, SIZE), bool)
    arm[58:70, 60:120] = True  # a 12-pixel arm leaving the body
    D, M = local_thickness(body | arm)
    assert M[64, 40] == pytest.approx(29.5, abs=1.0) and M[50, 30] == pytest.approx(29.5, abs=1.0)  # one disc
    assert M[64, 100] == pytest.approx(5.5, abs=0.7)  # the arm keeps its own radius, not the body's
    assert D[64, 100] == pytest.approx(5.5, abs=0.01) and D[58, 100] == pytest.approx(0.5)
    inside = body | arm
    assert (M[inside] >= D[inside] - 1e-9).all() and (M[~inside] == 0).all()
    D0, M0 = local_thickness(np.zeros((8, 8), bool))
    assert not D0.any() and not M0.any()


def test_a_disc_inflates_to_a_ball_about_the_origin_and_keeps_its_silhouette():
    w2c = orbit_w2c(*(torch.tensor([x], dtype=torch.float64) for x in (0.3, 0.25, DEPTH)))[0]
    mask = torch.from_numpy(disc(SIZE / 2, SIZE / 2, 40))
    front, back, h = inflate_silhouette(mask, w2c, K, DEPTH)
    radius = 40 * DEPTH / FOCAL
    cam = -w2c[:3, :3].T @ w2c[:3, 3]
    for sheet, nearer in ((front, True), (back, False)):
        p = sheet[mask].double()
        r = p.norm(dim=-1)
        assert float(r.mean()) == pytest.approx(radius, rel=0.08) and float(r.std()) < 0.05 * radius
        assert float(p.mean(0).norm()) == pytest.approx(2 / 3 * radius, rel=0.1)  # a hemisphere seen evenly in projection
        # the sheet lies on the camera's side of the mid plane (front) or beyond it (back)
        toward = ((p @ cam) > 0).double().mean()
        assert float(toward) > 0.95 if nearer else float(toward) < 0.05
    assert float(h.max()) == pytest.approx(radius, rel=0.05) and float(h[~mask].abs().max()) == 0.0
    # every point lies on its pixel's ray: the solid's silhouette from this camera is the mask
    for sheet in (front, back):
        cam_pts = sheet[mask].double() @ w2c[:3, :3].T + w2c[:3, 3]
        u = cam_pts[:, 0] / cam_pts[:, 2] * FOCAL + SIZE / 2
        v = cam_pts[:, 1] / cam_pts[:, 2] * FOCAL + SIZE / 2
        rows, cols = torch.nonzero(mask, as_tuple=True)
        assert torch.allclose(u, cols.double() + 0.5, atol=1e-3) and torch.allclose(v, rows.double() + 0.5, atol=1e-3)


def test_a_strip_inflates_to_a_cylinder_of_its_half_width():
    mask = np.zeros((SIZE, SIZE), bool)
    mask[54:74, 14:114] = True  # 20 pixels wide
    w2c = orbit_w2c(*(torch.tensor([x], dtype=torch.float64) for x in (0.0, 0.0, DEPTH)))[0]
    front, back, h = inflate_silhouette(torch.from_numpy(mask), w2c, K, DEPTH)
    half = 10 * DEPTH / FOCAL
    mid = h[54:74, 40:90]
    assert float(mid.max()) == pytest.approx(half, rel=0.08)
    # a round cross-section: h at a quarter of the width is √(1 − ½²) of the peak
    assert float(h[59, 64] / h[63, 64]) == pytest.approx(math.sqrt(1 - ((63.5 - 59.5) / 9.5) ** 2) / 1.0, rel=0.1)
    assert float((back[mask] - front[mask]).norm(dim=-1).max()) == pytest.approx(2 * half, rel=0.1)
