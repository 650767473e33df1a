"""Point-cloud (PLY ascii/binary, NPY, NPZ) and mesh (PLY/OBJ/GLB/STL) input/output."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from rpg_cli.errors import InputError
from rpg_cli.io.mesh import load_mesh, save_mesh
from rpg_cli.io.pointcloud import PointCloud, load_point_cloud, read_ply_vertices, save_point_cloud


def _shared() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.is_dir() else Path("/work/shared")


def _cloud(n: int = 50, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return PointCloud(
        rng.normal(size=(n, 3)).astype(np.float32), nrm, rng.uniform(1, 5, n).astype(np.float32),
        rng.integers(0, 256, (n, 3)).astype(np.float32) / 255.0,
    )


def test_ply_binary_round_trip(tmp_path: Path) -> None:
    pc = _cloud()
    path = tmp_path / "c.ply"
    save_point_cloud(path, pc)
    assert b"property float confidence" in path.read_bytes()[:400]
    back = load_point_cloud(path)
    assert back.points.dtype == np.float32 and back.points.shape == (50, 3)
    np.testing.assert_array_equal(back.points, pc.points)
    np.testing.assert_array_equal(back.normals, pc.normals)
    np.testing.assert_array_equal(back.confidence, pc.confidence)
    np.testing.assert_allclose(back.colors, pc.colors, atol=1 / 255)
    # atomic write leaves no temporary files; overwriting replaces the content
    save_point_cloud(path, PointCloud(pc.points[:5]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.ply"]
    again = load_point_cloud(path)
    assert len(again) == 5 and again.confidence is None and again.normals is None
    # trimesh reads our file too
    assert trimesh.load(path).vertices.shape == (5, 3)


def test_ply_ascii_with_conf_and_faces(tmp_path: Path) -> None:
    text = "\n".join([
        "ply", "format ascii 1.0", "comment test", "element vertex 3",
        "property float x", "property float y", "property float z", "property float conf",
        "property uchar red", "property uchar green", "property uchar blue",
        "element face 1", "property list uchar int vertex_indices", "end_header",
        "0 0 0 1.5 255 0 0", "1 0 0 2.5 0 255 0", "0 1 0 3.5 0 0 255", "3 0 1 2", "",
    ])
    path = tmp_path / "a.ply"
    path.write_text(text)
    pc = load_point_cloud(path)
    np.testing.assert_array_equal(pc.points, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(pc.confidence, [1.5, 2.5, 3.5])
    np.testing.assert_allclose(pc.colors, np.eye(3))
    # a list element before the vertices is skipped token by token
    path.write_text("ply\nformat ascii 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
                    "element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
                    "3 0 0 0\n4 0 0 0 0\n7 8 9\n")
    np.testing.assert_array_equal(load_point_cloud(path).points, [[7, 8, 9]])


def test_ply_big_endian_after_list_element(tmp_path: Path) -> None:
    # an element with a list property BEFORE the vertices must be skipped correctly
    header = ("ply\nformat binary_big_endian 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
              "element vertex 2\nproperty double x\nproperty double y\nproperty double z\n"
              "property float nx\nproperty float ny\nproperty float nz\nproperty float confidence\nend_header\n")
    faces = b"".join(bytes([3]) + np.array([0, 1, 1], ">i4").tobytes() for _ in range(2))
    vdt = np.dtype([("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("nx", ">f4"), ("ny", ">f4"), ("nz", ">f4"), ("c", ">f4")])
    v = np.array([(1.0, 2.0, 3.0, 0, 0, 1, 0.5), (4.0, 5.0, 6.0, 1, 0, 0, 2.0)], vdt)
    path = tmp_path / "b.ply"
    path.write_bytes(header.encode() + faces + v.tobytes())
    pc = load_point_cloud(path)
    np.testing.assert_array_equal(pc.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(pc.normals, [[0, 0, 1], [1, 0, 0]])
    np.testing.assert_array_equal(pc.confidence, [0.5, 2.0])


def test_real_mesh_ply_vertices() -> None:
    path = _shared() / "data" / "real" / "1b81d3db" / "render_cond" / "mesh.ply"
    if not path.exists():
        pytest.skip("shared data not available")
    props = read_ply_vertices(path)
    assert {"x", "y", "z", "s", "t"} <= set(props)
    pc = load_point_cloud(path)
    v, _ = load_mesh(path)
    np.testing.assert_array_equal(pc.points, v)
    assert float(np.abs(pc.points).max()) <= 0.5 + 1e-6


@pytest.mark.parametrize(
    "text,what",
    [
        ("plx\nformat ascii 1.0\nend_header\n", "magic"),
        ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n", "end_header"),
        ("ply\nformat weird 1.0\nelement vertex 1\nproperty float x\nend_header\n", "format"),
        ("ply\nformat ascii 1.0\nproperty float x\nend_header\n", "property"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n0\n", "property"),
        ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
         "end_header\n0 0 0\n", "rows"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
         "end_header\n0 a 0\n", "not numbers"),
        ("ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\nproperty float y\n"
         "property float z\nend_header\n\x00\x00", "truncated"),
    ],
)
def test_malformed_ply_names_file(tmp_path: Path, text: str, what: str) -> None:
    path = tmp_path / "bad.ply"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(InputError, match=what) as e:
        load_point_cloud(path)
    assert "bad.ply" in str(e.value) and "\n" not in str(e.value)


def test_npy_and_npz(tmp_path: Path) -> None:
    pc = _cloud(20)
    a7 = np.concatenate([pc.points, pc.normals, pc.confidence[:, None]], 1)
    for cols in (3, 6, 7):
        np.save(tmp_path / f"p{cols}.npy", a7[:, :cols].astype(np.float64))
        got = load_point_cloud(tmp_path / f"p{cols}.npy")
        np.testing.assert_allclose(got.points, pc.points)
        assert (got.normals is not None) == (cols >= 6) and (got.confidence is not None) == (cols == 7)
    np.save(tmp_path / "p4.npy", a7[:, :4])
    with pytest.raises(InputError, match="p4.npy"):
        load_point_cloud(tmp_path / "p4.npy")
    np.savez(tmp_path / "k.npz", xyz=pc.points, conf=pc.confidence, normals=pc.normals)
    got = load_point_cloud(tmp_path / "k.npz")
    np.testing.assert_array_equal(got.confidence, pc.confidence)
    np.testing.assert_array_equal(got.normals, pc.normals)
    save_point_cloud(tmp_path / "o.npz", pc)
    np.testing.assert_array_equal(load_point_cloud(tmp_path / "o.npz").points, pc.points)
    np.savez(tmp_path / "none.npz", other=pc.points)
    with pytest.raises(InputError, match="points"):
        load_point_cloud(tmp_path / "none.npz")


def test_point_cloud_validation(tmp_path: Path) -> None:
    pts = np.zeros((4, 3), np.float32)
    cases = {
        "empty": {"points": np.zeros((0, 3))},
        "NaN": {"points": np.array([[0, 0, float("nan")]] * 2)},
        "length": {"points": pts, "conf": np.ones(3)},
        ">= 0": {"points": pts, "conf": -np.ones(4)},
    }
    for what, arrays in cases.items():
        path = tmp_path / f"{what[:3]}.npz"
        np.savez(path, **arrays)
        with pytest.raises(InputError, match=what):
            load_point_cloud(path)
    with pytest.raises(InputError, match="not found"):
        load_point_cloud(tmp_path / "missing.ply")
    (tmp_path / "x.xyz").write_text("0 0 0")
    with pytest.raises(InputError, match="unsupported"):
        load_point_cloud(tmp_path / "x.xyz")
    with pytest.raises(InputError, match="unsupported"):
        save_point_cloud(tmp_path / "x.txt", PointCloud(pts))


def _box() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


@pytest.mark.parametrize("ext", [".ply", ".obj", ".glb", ".stl"])
def test_mesh_round_trip_and_deterministic(tmp_path: Path, ext: str) -> None:
    v, f = _box()
    colors = np.linspace(0, 1, len(v) * 3).reshape(-1, 3)
    path = tmp_path / f"m{ext}"
    save_mesh(path, v, f, vertex_colors=colors)
    first = path.read_bytes()
    save_mesh(path, v, f, vertex_colors=colors)
    assert path.read_bytes() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    v2, f2 = load_mesh(path)
    assert v2.dtype == np.float32 and f2.dtype == np.int64 and f2.shape == f.shape
    # the same triangles, in the same order (STL stores unshared corners)
    np.testing.assert_allclose(v2[f2], v[f], atol=1e-6)


def test_mesh_scene_is_concatenated(tmp_path: Path) -> None:
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([3.0, 0, 0])
    path = tmp_path / "s.glb"
    path.write_bytes(trimesh.Scene([a, b]).export(file_type="glb"))
    v, f = load_mesh(path)
    assert f.shape == (24, 3) and float(v[:, 0].max()) == pytest.approx(3.5)


def test_mesh_errors(tmp_path: Path) -> None:
    save_point_cloud(tmp_path / "pts.ply", PointCloud(np.random.default_rng(0).normal(size=(10, 3))))
    with pytest.raises(InputError, match="pts.ply"):
        load_mesh(tmp_path / "pts.ply")
    (tmp_path / "junk.glb").write_bytes(b"not a glb")
    with pytest.raises(InputError, match="junk.glb"):
        load_mesh(tmp_path / "junk.glb")
    with pytest.raises(InputError, match="not found"):
        load_mesh(tmp_path / "none.obj")
    v, f = _box()
    with pytest.raises(InputError, match="unsupported"):
        save_mesh(tmp_path / "m.fbx", v, f)
    with pytest.raises(InputError, match="faces"):
        save_mesh(tmp_path / "m.ply", v, f + 100)


def test_dataset_surface_npz(tmp_path: Path) -> None:
    """A Hunyuan3D-2.1 `surface.npz` reads as its `random_surface` (xyz + unit normals), float32."""
    rng = np.random.default_rng(3)
    xyz = rng.uniform(0, 1, (64, 3))
    nrm = rng.normal(size=(64, 3)) * 0.98  # the sharp set's normals are not unit; random ones may round off
    np.savez(tmp_path / "surface.npz", random_surface=np.concatenate([xyz, nrm], 1).astype(np.float16),
             sharp_surface=np.zeros((8, 6), np.float16))
    got = load_point_cloud(tmp_path / "surface.npz")
    assert 0 < len(got) <= 64 and got.points.dtype == np.float32  # the samples facing the air (below)
    stored = xyz.astype(np.float16).astype(np.float32)
    assert all((stored == q).all(1).any() for q in got.points)  # each read row is a stored one, to the bit
    np.testing.assert_allclose(np.linalg.norm(got.normals, axis=1), 1.0, atol=1e-5)
    np.savez(tmp_path / "bad.npz", random_surface=np.zeros((4, 3), np.float16))
    with pytest.raises(InputError, match=r"bad.npz.*\[N, 6\]"):
        load_point_cloud(tmp_path / "bad.npz")
    # a double shell (the dataset's watertight sheets): only the sheet facing the air is read
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    two = np.concatenate([np.concatenate([0.5 + 0.4 * d, d], 1), np.concatenate([0.5 + 0.39 * d, -d], 1)])
    np.savez(tmp_path / "shell.npz", random_surface=two.astype(np.float16))
    got = load_point_cloud(tmp_path / "shell.npz")
    outer = np.linalg.norm(got.points - 0.5, axis=1) > 0.395
    assert outer.sum() > 0.97 * 20000 and (~outer).sum() < 0.02 * 20000  # the inner sheet all but gone
    assert (np.sum(got.normals[outer] * (got.points[outer] - 0.5), 1) > 0).all()
    real = _shared() / "data" / "real" / "1b81d3db" / "surface.npz"
    if real.exists():  # the real cube: its [0, 1] box (the shell sits 0.008 outside); of its two sheets, the outer
        pc = load_point_cloud(real)
        pts = pc.points
        assert pts.shape[1] == 3 and -0.02 < pts.min() and pts.max() < 1.01
        q = np.abs(pts - 0.4951) / 0.50293  # about the box's centre and half-size: the faces at 1
        axis = q.argmax(1)
        assert np.mean(q.max(1) > 0.98) > 0.99  # on the faces, not 1/64 inside them
        assert np.mean(pc.normals[np.arange(len(pts)), axis] * np.sign(pts[np.arange(len(pts)), axis] - 0.4951) > 0.9) > 0.97  # (edges: another axis)
