"""Colour at the edges of rpg: mesh files that hold it (GLB COLOR_0, PLY, OBJ), `rpg render` keeping a
mesh's colours, `rpg invert --mesh` colouring from the cloud's own colours (or saying it cannot)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from rpg_cli.cli.app import app
from rpg_cli.io.mesh import linear_to_srgb, load_mesh, load_mesh_with_colors, mesh_bytes, srgb_to_linear
from rpg_cli.io.pointcloud import PointCloud, save_point_cloud

runner = CliRunner()


def coloured_sphere():
    m = trimesh.creation.icosphere(2)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    c = np.where((v[:, 1] > 0)[:, None], [0.9, 0.15, 0.1], [0.1, 0.3, 0.85])
    return v, f, c


def glb_json(data: bytes) -> dict:
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20 : 20 + n])


@pytest.mark.parametrize("fmt", ["glb", "ply", "obj"])
def test_mesh_files_keep_vertex_colours(tmp_path, fmt):
    v, f, c = coloured_sphere()
    path = tmp_path / f"m.{fmt}"
    path.write_bytes(mesh_bytes(v, f, fmt, c))
    v2, f2, c2 = load_mesh_with_colors(path)
    assert np.array_equal(v2, load_mesh(path)[0]) and np.array_equal(f2, f)  # same geometry as load_mesh
    # 8-bit storage; GLB stores linear values, which costs precision in the darks only
    assert np.abs(c2 / 255.0 - c).max() <= (0.03 if fmt == "glb" else 0.003)
    if fmt == "glb":
        doc = glb_json(path.read_bytes())
        prim = doc["meshes"][0]["primitives"][0]
        assert "COLOR_0" in prim["attributes"]
        assert doc["materials"][prim["material"]]["pbrMetallicRoughness"]["metallicFactor"] == 0.0
        acc = doc["accessors"][prim["attributes"]["COLOR_0"]]
        assert acc["componentType"] == 5121 and acc["normalized"]  # unsigned byte, normalised


def test_stl_and_uncoloured_meshes_have_no_colour(tmp_path):
    v, f, c = coloured_sphere()
    (tmp_path / "m.stl").write_bytes(mesh_bytes(v, f, "stl", c))
    (tmp_path / "g.ply").write_bytes(mesh_bytes(v, f, "ply"))
    assert load_mesh_with_colors(tmp_path / "m.stl")[2] is None and load_mesh_with_colors(tmp_path / "g.ply")[2] is None
    assert mesh_bytes(v, f, "glb") == mesh_bytes(v, f, "glb")  # deterministic, and uncoloured GLB unchanged
    assert "materials" not in glb_json(mesh_bytes(v, f, "glb"))


def test_srgb_linear_round_trip():
    x = np.linspace(0, 1, 101)
    assert np.allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-9)
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.2140, abs=1e-4)


def test_a_texture_is_read_as_vertex_colours(tmp_path):
    m = trimesh.creation.box()
    img = Image.fromarray(np.tile(np.array([200, 30, 40], np.uint8), (4, 4, 1)))
    uv = np.random.default_rng(0).random((len(m.vertices), 2))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, image=img)
    m.export(tmp_path / "t.glb")
    _, _, c = load_mesh_with_colors(tmp_path / "t.glb")
    assert c is not None and (c == [200, 30, 40]).all()


def test_render_keeps_the_colours_of_a_mesh_file(tmp_path):
    v, f, c = coloured_sphere()
    (tmp_path / "s.glb").write_bytes(mesh_bytes(v, f, "glb", c))
    res = runner.invoke(app, ["render", str(tmp_path / "s.glb"), "-o", str(tmp_path / "r"), "--views", "4",
                              "--size", "64"])
    assert res.exit_code == 0, res.output
    px = []
    for i in range(4):
        rgba = np.asarray(Image.open(tmp_path / "r" / "render_cond" / f"{i:03d}.png")).astype(np.float32)
        px.append(rgba[rgba[..., 3] > 0, :3])
    px = np.concatenate(px)
    assert (px[:, 0] > px[:, 2] + 40).mean() > 0.2 and (px[:, 2] > px[:, 0] + 40).mean() > 0.2  # red and blue
    _, _, kept = load_mesh_with_colors(tmp_path / "r" / "render_cond" / "mesh.ply")
    assert kept is not None


def _cloud(path, colours: bool, n: int = 3000):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(n, 3)).astype(np.float32)
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    col = np.where((p[:, 1] > 0)[:, None], [0.9, 0.15, 0.1], [0.1, 0.3, 0.85]).astype(np.float32) if colours else None
    save_point_cloud(path, PointCloud(points=0.8 * p, normals=p, colors=col))


def test_invert_mesh_takes_the_clouds_colours(random_models, tmp_path):
    shape, _ = random_models
    base = ["--weights", str(shape), "--steps", "1", "--octree-resolution", "32", "--json"]
    _cloud(tmp_path / "c.ply", colours=True)
    res = runner.invoke(app, ["invert", str(tmp_path / "c.ply"), "-o", str(tmp_path / "n.npz"),
                              "--mesh", str(tmp_path / "m.ply"), *base])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["color"]["used"] == "points" and doc["color"]["notes"] == [] and "warning" not in res.stderr
    v, _, c = load_mesh_with_colors(tmp_path / "m.ply")
    assert c is not None and c.shape == (len(v), 3)
    _cloud(tmp_path / "g.ply", colours=False)
    res = runner.invoke(app, ["invert", str(tmp_path / "g.ply"), "-o", str(tmp_path / "n2.npz"),
                              "--mesh", str(tmp_path / "g_mesh.ply"), *base])
    assert res.exit_code == 0, res.output
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "without colour" in warnings[0], res.stderr
    assert json.loads(res.stdout)["color"]["used"] == "none"
    assert load_mesh_with_colors(tmp_path / "g_mesh.ply")[2] is None


def test_original_intrinsics_map_model_pixels_into_the_photo():
    import torch

    from rpg_cli.stages.reconstruct import original_intrinsics

    K = torch.tensor([[[100.0, 0, 56], [0, 100.0, 56], [0, 0, 1]]], dtype=torch.float64)
    box = [[40.0, 20.0, 240.0, 220.0]]  # a 200-px square of the photo, resized to the model's 112²
    Ko = original_intrinsics(K, box, (112, 112))
    X = torch.tensor([0.1, -0.2, 2.0], dtype=torch.float64)
    u_model = (K[0] @ X)[:2] / X[2]
    u_photo = (Ko[0] @ X)[:2] / X[2]
    assert torch.allclose(u_photo, torch.tensor([40.0, 20.0], dtype=torch.float64) + u_model * 200 / 112)


def test_colour_mode_fallbacks():
    from rpg_cli.stages.color import resolve_mode

    assert resolve_mode("views", True, True, True) == ("views", [])
    assert resolve_mode("points", True, True, True) == ("points", [])
    mode, notes = resolve_mode("points", True, False, True)  # --gt-points: a cloud without colour
    assert mode == "views" and "no colours" in notes[0]
    assert resolve_mode("views", False, True, False) == ("points", [])  # rpg invert CLOUD, no images
    mode, notes = resolve_mode("views", False, True, True)  # images but no transforms.json
    assert mode == "points" and "no cameras" in notes[0]
    mode, notes = resolve_mode("views", False, False, False)
    assert mode == "none" and len(notes) == 1 and "without colour" in notes[0]
