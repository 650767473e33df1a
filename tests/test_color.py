"""The colouring algorithms (`rpg_cli.color`), each on a case whose answer is known: projection and
bilinear samples, the depth test, the edge and facing weights, silhouette IoU and the moment
correction, blending, diffusion over the mesh graph, nearest-point colours; then the whole
view-based colouring of a two-coloured box seen by good and by bad cameras."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from rpg_cli.color import (
    align_to_mask,
    blend,
    color_from_views,
    diffuse,
    facing,
    fill_unseen,
    mask_edge_distance,
    mean_color,
    mesh_edges,
    nearest_point_colors,
    project,
    quality_weight,
    sample_bilinear,
    silhouette_iou,
    visible_by_depth,
    warp_nearest,
)
from rpg_cli.metrics.figure import look_at_w2c
from rpg_cli.render.raster import Light, rasterize, render_views

RED = torch.tensor([0.9, 0.1, 0.1])
BLUE = torch.tensor([0.1, 0.2, 0.9])


def camera(eye, size=64, fov_deg=40.0):
    f = 0.5 * size / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    return K, torch.tensor(look_at_w2c(np.asarray(eye, float)), dtype=torch.float32)


def test_project_and_sample():
    K, w2c = camera([0, 0, 5])
    uv, z = project(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 6.0]]), w2c, K)
    assert torch.allclose(uv[0], torch.tensor([32.0, 32.0])) and z[0] == pytest.approx(5.0)
    assert z[1] < 0 and torch.isnan(uv[1]).all()  # behind the camera
    img = torch.arange(12.0).reshape(2, 2, 3)
    # a pixel centre returns that pixel; halfway between two pixels, their mean
    assert torch.equal(sample_bilinear(img, torch.tensor([[1.5, 0.5]]))[0], img[0, 1])
    assert torch.allclose(sample_bilinear(img, torch.tensor([[1.0, 0.5]]))[0], (img[0, 0] + img[0, 1]) / 2)


def test_depth_test_hides_what_is_behind():
    # two parallel squares facing a camera on +z: the far one is hidden where the near one covers it
    near = trimesh.creation.box((1.0, 1.0, 0.01))
    far = trimesh.creation.box((3.0, 3.0, 0.01))
    far.apply_translation((0, 0, -1.0))
    m = trimesh.util.concatenate([near, far])
    v, f = torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces)
    K, w2c = camera([0, 0, 5], size=128)
    depth, _ = rasterize(v, f, K, w2c, 128, 128)
    pts = torch.tensor([[0.0, 0.0, 0.005], [0.0, 0.0, -0.995], [1.2, 1.2, -0.995]])
    uv, z = project(pts, w2c, K)
    vis = visible_by_depth(z, uv, depth, 0.02)
    assert vis.tolist() == [True, False, True]


def test_mask_edge_distance():
    m = torch.zeros(9, 9, dtype=torch.bool)
    m[1:8, 1:8] = True
    d = mask_edge_distance(m, 3)
    assert d[0, 0] == 0 and d[1, 1] == 1 and d[2, 4] == 2 and d[4, 4] == 3  # capped at 3
    full = torch.ones(5, 5, dtype=torch.bool)
    assert mask_edge_distance(full, 5)[0, 2] == 1  # the image border counts as outside


def test_facing_is_one_head_on_and_zero_edge_on():
    K, w2c = camera([0, 0, 5])
    n = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    p = torch.zeros(3, 3)
    assert torch.allclose(facing(n, p, w2c), torch.tensor([1.0, 1.0, 0.0]), atol=1e-6)


def test_iou_moment_alignment_and_warp():
    yy, xx = torch.meshgrid(torch.arange(64.0) + 0.5, torch.arange(64.0) + 0.5, indexing="ij")
    disc = lambda cx, cy, r: (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r  # noqa: E731
    sil, mask = disc(24, 30, 8), disc(36, 34, 12)
    before = silhouette_iou(sil, mask)
    A = align_to_mask(sil, mask)
    assert A[0, 0] == pytest.approx(1.5, rel=0.03)  # the scale that matches the areas
    warped = warp_nearest(sil.float(), A, 0.0) > 0.5
    assert before < 0.3 and silhouette_iou(warped, mask) > 0.9
    assert torch.equal(align_to_mask(torch.zeros_like(sil), mask), torch.eye(3, dtype=torch.float64))
    # warping by A is rendering with A·K
    v = torch.tensor([[0.0, 0, 0]])
    K, w2c = camera([0, 0, 5])
    uv, _ = project(v, w2c, K)
    uv2, _ = project(v, w2c, (A @ K.double()).float())
    assert torch.allclose(uv2[0].double(), (A @ torch.tensor([*uv[0].double(), 1.0]))[:2], atol=1e-4)
    assert quality_weight(torch.tensor([0.3, 0.5, 0.75, 1.0]), 0.5).tolist() == [0.0, 0.0, 0.5, 1.0]


def test_blend_weights_and_sharpness():
    c = torch.stack([RED.expand(2, 3), BLUE.expand(2, 3)])  # [S=2, V=2, 3]
    w = torch.tensor([[3.0, 0.0], [1.0, 0.0]])
    out, total = blend(c, w)
    assert torch.allclose(out[0], (3 * RED + BLUE) / 4) and torch.equal(out[1], torch.zeros(3))
    assert total.tolist() == [4.0, 0.0]
    sharp, _ = blend(c, w, sharpness=2.0)
    assert torch.allclose(sharp[0], (9 * RED + BLUE) / 10)


def strip(n: int):
    """A strip of 2n triangles along x: vertices (i, 0), (i, 1) for i in 0..n."""
    v = torch.tensor([[float(i), float(j), 0.0] for i in range(n + 1) for j in (0, 1)])
    f = []
    for i in range(n):
        a, b, c, d = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
        f += [[a, c, b], [b, c, d]]
    return v, torch.tensor(f)


def test_mesh_edges_counts_each_edge_once():
    _, f = strip(1)
    assert mesh_edges(f).tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]


def test_diffusion_spreads_from_the_known_ends():
    v, f = strip(10)
    known = torch.zeros(len(v), dtype=torch.bool)
    known[:2] = known[-2:] = True
    c = torch.zeros(len(v), 3)
    c[:2], c[-2:] = RED, BLUE
    out, filled = diffuse(c, known, v, f, smooth_iters=0)
    assert filled.all()
    assert torch.equal(out[:2], c[:2]) and torch.equal(out[-2:], c[-2:])  # known colours stay
    assert torch.allclose(out[4], RED) and torch.allclose(out[-5], BLUE)  # nearest source along the strip
    smooth, _ = diffuse(c, known, v, f, smooth_iters=200)
    x = smooth[::2, 0]  # relaxed: the red channel falls monotonically from one end to the other
    assert (x[1:] <= x[:-1] + 1e-6).all() and RED[0] > x[5] > BLUE[0]


def test_fill_unseen_reaches_disconnected_parts():
    v1, f1 = strip(2)
    v2, f2 = strip(2)
    v = torch.cat([v1, v2 + torch.tensor([0.0, 5.0, 0.0])])
    f = torch.cat([f1, f2 + len(v1)])
    known = torch.zeros(len(v), dtype=torch.bool)
    known[0] = True
    c = torch.zeros(len(v), 3)
    c[0] = RED
    _, filled = diffuse(c, known, v, f)
    assert filled[: len(v1)].all() and not filled[len(v1):].any()  # the graph cannot reach the second strip
    out = fill_unseen(v, f, c, known)
    assert torch.allclose(out, RED.expand(len(v), 3), atol=1e-6)  # no vertex is left uncoloured
    with pytest.raises(ValueError):
        fill_unseen(v, f, c, torch.zeros(len(v), dtype=torch.bool))


def test_nearest_point_and_mean_colours():
    pts = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
    cols = torch.stack([RED, BLUE])
    out = nearest_point_colors(torch.tensor([[0.0, 0, 0], [0.9, 0, 0]]), pts, cols, k=2)
    assert torch.allclose(out[0], RED, atol=1e-3) and (out[1] - BLUE).abs().max() < 0.15
    img = torch.stack([RED.expand(2, 3), BLUE.expand(2, 3)])  # [2, 2, 3]
    m = torch.tensor([[True, False], [True, True]])
    assert torch.allclose(mean_color([img], [m]), (RED + 2 * BLUE) / 3)


# -- the whole view-based colouring ----------------------------------------------------------------
@pytest.fixture(scope="module")
def two_colour_box():
    """A slab with a tower on one side (no symmetry), red above y = 0 and blue below, seen unlit by
    four cameras."""
    slab = trimesh.creation.box((1.6, 0.6, 1.0))
    slab.apply_translation((0, -0.3, 0))
    tower = trimesh.creation.box((0.5, 1.4, 0.5))
    tower.apply_translation((0.55, 0.7, 0.25))
    m = trimesh.util.concatenate([slab, tower]).subdivide_to_size(0.08)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    f = torch.tensor(m.faces)
    colours = torch.where((v[:, 1] > 0)[:, None], RED, BLUE)
    eyes = [[3.0, 1.5, 4.0], [-4.0, 1.0, 3.0], [0.5, -3.0, 4.0], [4.0, 2.0, -3.0]]
    Ks, w2cs = zip(*(camera(e, size=96) for e in eyes))
    Ks, w2cs = torch.stack(Ks), torch.stack(w2cs)
    rs = render_views(v, f, Ks, w2cs, 96, 96, vertex_colors=colours, light=Light(ambient=1.0, diffuse=0.0))
    images = [r.rgba[..., :3].float() / 255 for r in rs]
    masks = [r.mask for r in rs]
    return v, f, colours, images, masks, Ks, w2cs


def test_views_give_each_vertex_its_colour(two_colour_box):
    v, f, colours, images, masks, Ks, w2cs = two_colour_box
    res = color_from_views(v, f, images, masks, Ks, w2cs)
    assert res.used.all() and (res.iou > 0.97).all()
    assert 0.5 < res.seen.float().mean() < 1.0  # the cameras see most, not all, of the shape
    err = (res.colors - colours).abs().max(1).values
    away = v[:, 1].abs() > 0.05  # vertices not on the colour boundary (whose pixels mix both colours)
    assert (err[res.seen] <= 0.1).float().mean() > 0.95
    assert (err[res.seen & away] <= 0.1).float().mean() > 0.99
    filled = fill_unseen(v, f, res.colors, res.seen)
    assert ((filled - colours).abs().max(1).values <= 0.1).float().mean() > 0.9
    again = color_from_views(v, f, images, masks, Ks, w2cs)
    assert torch.equal(again.colors, res.colors)  # deterministic


def test_a_camera_that_does_not_fit_the_mesh_is_dropped(two_colour_box):
    v, f, colours, images, masks, Ks, w2cs = two_colour_box
    bad = w2cs.clone()
    bad[1] = w2cs[3]  # another view's camera: the mesh's silhouette does not fit the mask
    bad[2, :3, 3] += torch.tensor([0.6, 0.3, 0.0])  # shifted: the moment correction brings it back
    res = color_from_views(v, f, images, masks, Ks, bad)
    assert res.iou_raw[2] < 0.5 < res.iou[2] and res.used[2]
    assert res.iou[1] <= 0.5 and not res.used[1] and res.quality[1] == 0
    err = (res.colors - colours).abs().max(1).values
    assert (err[res.seen & (v[:, 1].abs() > 0.05)] <= 0.1).float().mean() > 0.97
    K_nan = Ks.clone()
    K_nan[0, 0, 0] = float("nan")
    assert not color_from_views(v, f, images, masks, K_nan, w2cs).used[0]
