"""CPU renderer (analytic sphere), camera protocols, render_cond writer round trip, `rpg render` CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from typer.testing import CliRunner

from rpg_cli.cli.app import app
from rpg_cli.geometry.cameras import load_transforms, project_points
from rpg_cli.io.mesh import load_mesh
from rpg_cli.render import available_backends, bench_cameras, render_mesh, train_cameras, write_render_cond

SHARED = Path(__file__).resolve().parents[2] / "shared"
if not SHARED.exists():
    SHARED = Path("/work/shared")
REAL = SHARED / "data" / "real"
runner = CliRunner()


def _sphere(r: float):
    m = trimesh.creation.icosphere(subdivisions=5, radius=r)
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces, dtype=torch.long)


@pytest.mark.parametrize("backend", available_backends())
def test_sphere_mask_area_and_centre_depth(backend):
    r, d, W, H = 0.5, 3.0, 160, 120
    fov = math.radians(40)
    f = 0.5 * W / math.tan(fov / 2)
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    w2c = torch.eye(4)
    w2c[2, 3] = d  # camera at z = −d looking along +z
    v, fc = _sphere(r)
    out = render_mesh(v, fc, K, w2c, W, H, backend=backend)
    rho = f * math.tan(math.asin(r / d))  # silhouette radius in pixels
    area = float(out.mask.sum())
    assert abs(area - math.pi * rho**2) / (math.pi * rho**2) < 0.02
    # the depth map is camera z: d − r at the centre, +inf where empty
    assert abs(float(out.depth[H // 2, W // 2]) - (d - r)) < 2e-3
    assert torch.isinf(out.depth[0, 0]) and int(out.face_id[0, 0]) == -1 and int(out.rgba[0, 0, 3]) == 0
    assert bool((out.rgba[..., 3] == 255).eq(out.mask).all())
    # world normals: the centre pixel sees the point (0, 0, −r), normal (0, 0, −1)
    assert float(out.normal[H // 2, W // 2, 2]) < -0.99
    # the silhouette circle is centred on the principal point
    ii, jj = out.mask.nonzero(as_tuple=True)
    assert abs(float(jj.float().mean()) + 0.5 - W / 2) < 0.3 and abs(float(ii.float().mean()) + 0.5 - H / 2) < 0.3


def test_backends_agree_and_colors():
    if "embree" not in available_backends():
        pytest.skip("embreex not installed")
    v, fc = _sphere(0.5)
    cols = (v + 0.5).clamp(0, 1)
    cams = bench_cameras(2, 96, seed=3)
    a = render_mesh(v * 0.6, fc, cams.K[0], cams.w2c[0], 96, 96, vertex_colors=cols, backend="zbuffer")
    b = render_mesh(v * 0.6, fc, cams.K[0], cams.w2c[0], 96, 96, vertex_colors=cols, backend="embree")
    assert float((a.mask != b.mask).float().mean()) < 0.005
    both = a.mask & b.mask
    assert float((a.depth[both] - b.depth[both]).abs().max()) < 1e-3
    assert float((a.rgba[both].float() - b.rgba[both].float()).abs().mean()) < 2


def test_protocol_distributions():
    b = bench_cameras(24, 512, seed=0)
    assert b.w2c.shape == (24, 4, 4) and b.K.shape == (24, 3, 3)
    deg = torch.rad2deg(b.fov)
    assert float(deg.min()) >= 10 and float(deg.max()) <= 70
    # the bounding sphere of the [-0.5, 0.5] cube fills the view: r·sin(fov/2) = √3/2
    assert torch.allclose(b.cam_dis * torch.sin(b.fov / 2), torch.full((24,), math.sqrt(3) / 2), atol=1e-4)
    assert float(b.elevation.min()) < -0.3 and float(b.elevation.max()) > 0.9  # near-full sphere
    assert bool((b.elevation[1:] > b.elevation[:-1]).all())  # ascending, as in the real renders
    c = -(b.w2c[:, :3, :3].transpose(1, 2) @ b.w2c[:, :3, 3:])[..., 0]
    exp = torch.stack([torch.cos(b.elevation) * torch.cos(b.azimuth), torch.cos(b.elevation) * torch.sin(b.azimuth),
                       torch.sin(b.elevation)], -1) * b.cam_dis[:, None]
    assert torch.allclose(c, exp, atol=1e-4)
    assert torch.allclose(bench_cameras(24, 512, seed=0).w2c, b.w2c)
    assert not torch.allclose(bench_cameras(24, 512, seed=1).w2c, b.w2c)
    t = train_cameras(200, 128, seed=0)
    r = t.cam_dis
    assert float(r.min()) > 3.75 - 0.18 and float(r.max()) < 3.75 + 0.18
    deg = torch.rad2deg(t.fov)
    assert float(deg.min()) >= 38 and float(deg.max()) <= 63
    # every camera looks at the origin: the optical axis through the centre hits it
    ct = -(t.w2c[:, :3, :3].transpose(1, 2) @ t.w2c[:, :3, 3:])[..., 0]
    assert torch.allclose(t.w2c[:, 2, :3], -ct / ct.norm(dim=-1, keepdim=True), atol=1e-5)


def _inside_fraction(render_cond: Path) -> float:
    cams = load_transforms(render_cond / "transforms.json")
    mv, _ = load_mesh(render_cond / "mesh.ply")
    mv = torch.from_numpy(np.asarray(mv, dtype=np.float32))
    world = torch.stack([mv[:, 0], -mv[:, 2], mv[:, 1]], -1)  # Y-up mesh.ply -> Z-up world
    worst = 1.0
    for i, fn in enumerate(cams.files):
        alpha = np.array(Image.open(fn))[..., 3] > 0
        alpha = cv2.dilate(alpha.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        uv, z = project_points(world, cams.intrinsics[i], cams.w2c[i])
        u = uv[:, 0].floor().long()
        v = uv[:, 1].floor().long()
        ok = (u >= 0) & (u < cams.width) & (v >= 0) & (v < cams.height) & (z > 0)
        hit = torch.zeros_like(ok)
        hit[ok] = torch.from_numpy(alpha[v[ok].numpy(), u[ok].numpy()])
        worst = min(worst, float(hit.float().mean()))
    return worst


@pytest.mark.parametrize("obj", sorted(p.name for p in REAL.iterdir()) if REAL.exists() else [])
def test_real_objects_project_inside_alpha(obj):
    assert _inside_fraction(REAL / obj / "render_cond") >= 0.99


def test_write_render_cond_layout_and_round_trip(tmp_path):
    from rpg_cli.corpus import make_shape

    s = make_shape("lamp", 200_003)
    v, f = s.mesh(48)
    # an arbitrary placement/scale of the input must be undone by the recorded scale/offset
    v_in = v * 3.0 + torch.tensor([1.0, 2.0, -0.5])
    rc = write_render_cond(tmp_path / "obj", v_in, f, views=6, protocol="bench", size=96, seed=5,
                           colors=s.vertex_colors(v))
    assert rc == tmp_path / "obj" / "render_cond"
    names = sorted(p.name for p in rc.iterdir())
    assert names == ["000.png", "001.png", "002.png", "003.png", "004.png", "005.png", "mesh.ply", "transforms.json"]
    meta = json.loads((rc / "transforms.json").read_text())
    assert meta["aabb"] == [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]]
    fr = meta["frames"][0]
    assert set(fr) == {"file_path", "camera_angle_x", "proj_type", "azimuth", "elevation", "cam_dis", "transform_matrix"}
    im = Image.open(rc / "000.png")
    assert im.mode == "RGBA" and im.size == (96, 96)
    a = np.array(im)[..., 3]
    assert a[0, 0] == 0 and (a == 255).any()
    mv, _ = load_mesh(rc / "mesh.ply")
    ext = mv.max(0) - mv.min(0)
    assert abs(ext.max() - 1.0) < 1e-4 and np.abs((mv.max(0) + mv.min(0)) / 2).max() < 1e-4
    # scale/offset: normalised world = scale · world(input) + offset
    w_in = np.stack([v_in[:, 0], -v_in[:, 2], v_in[:, 1]], -1)
    w_out = np.stack([mv[:, 0], -mv[:, 2], mv[:, 1]], -1)
    assert np.abs(w_in * meta["scale"] + np.array(meta["offset"]) - w_out).max() < 1e-4
    assert _inside_fraction(rc) >= 0.99
    # deterministic
    rc2 = write_render_cond(tmp_path / "again", v_in, f, views=6, protocol="bench", size=96, seed=5,
                            colors=s.vertex_colors(v))
    assert (rc / "transforms.json").read_text() == (rc2 / "transforms.json").read_text()
    assert np.array_equal(np.array(Image.open(rc / "003.png")), np.array(Image.open(rc2 / "003.png")))


def test_cli_render_corpus_and_train(tmp_path):
    r = runner.invoke(app, ["render", "corpus:stool:200002", "-o", str(tmp_path / "m"), "--views", "3",
                            "--size", "64", "--protocol", "train", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    rc = Path(out["render_cond"])
    assert out["views"] == 3 and out["protocol"] == "train"
    cams = load_transforms(rc)
    assert len(cams.files) == 3 and cams.width == 64
    assert not [p for p in (tmp_path / "m").iterdir() if p.name != "render_cond"]  # no temp left behind


def test_cli_render_mesh_file_and_errors(tmp_path):
    m = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    mesh = tmp_path / "box.obj"
    m.export(mesh)
    r = runner.invoke(app, ["render", str(mesh), "-o", str(tmp_path / "b"), "--views", "2", "--size", "48"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "b" / "render_cond" / "001.png").is_file()
    bad = tmp_path / "bad.ply"
    bad.write_text("not a mesh at all\n")
    for args in (["render", str(bad), "-o", str(tmp_path / "x")],
                 ["render", str(tmp_path / "missing.obj"), "-o", str(tmp_path / "x")],
                 ["render", "corpus:spaceship:1", "-o", str(tmp_path / "x")],
                 ["render", str(mesh), "-o", str(tmp_path / "x"), "--protocol", "orbit"]):
        r = runner.invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert len(r.stderr.strip().splitlines()) == 1 and "error" in r.stderr
    assert not (tmp_path / "x" / "render_cond").exists()
    # the message quotes the spec as typed (rich would turn ":chair:" into an emoji)
    r = runner.invoke(app, ["render", "corpus:chair:x", "-o", str(tmp_path / "x")])
    assert r.exit_code == 2 and "corpus:chair:x" in r.stderr and "corpus:<family>:<seed>" in r.stderr, r.stderr
