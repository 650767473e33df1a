"""Triangle meshes from/to PLY, OBJ, GLB (glTF binary) and STL, via trimesh.

`load_mesh(path) -> (vertices [V, 3] float32, faces [F, 3] int64)`; a scene is flattened into one mesh
(node transforms applied). `load_mesh_with_colors` also returns the mesh's colours per vertex
(vertex colours, face colours or a texture sampled at the vertices' UVs). `save_mesh` writes
atomically, with the format from the suffix; equal inputs give equal bytes.

Vertex colours are sRGB in the API and in PLY (`red`/`green`/`blue`) and OBJ (`v x y z r g b`).
glTF defines `COLOR_0` as linear, so GLB files store them linearised (and converted back on
loading), with a non-metallic material so viewers do not shade the mesh as bare metal; STL holds no
colour.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from rpg_cli.errors import InputError
from rpg_cli.cache import atomic_write_bytes

MESH_FORMATS = (".ply", ".obj", ".glb", ".stl")
COLOR_FORMATS = ("glb", "obj", "ply")
"""Formats that hold vertex colours."""


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] -> linear (IEC 61966-2-1)."""
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] -> sRGB."""
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


def _checked_path(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: file not found")
    ext = p.suffix.lower()
    if ext not in MESH_FORMATS:
        raise InputError(f"{p}: unsupported mesh format {ext!r} (use {', '.join(MESH_FORMATS)})")
    return p


def _check_arrays(p: Path, v: np.ndarray, f: np.ndarray) -> None:
    if not np.isfinite(v).all():
        raise InputError(f"{p}: vertices contain NaN or infinite values")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"{p}: face indices out of range")


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Mesh file -> (vertices [V, 3] float32, faces [F, 3] int64), vertex order as stored (not merged)."""
    import trimesh

    p = _checked_path(path)
    ext = p.suffix.lower()
    try:
        m = trimesh.load(str(p), file_type=ext[1:], force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise InputError(f"{p}: cannot read mesh ({type(e).__name__}: {e})") from None
    if isinstance(m, trimesh.Scene):
        geoms = [g for g in m.dump() if isinstance(g, trimesh.Trimesh)]
        m = trimesh.util.concatenate(geoms) if geoms else None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise InputError(f"{p}: no triangle faces (not a mesh; a point cloud?)")
    v = np.asarray(m.vertices, dtype=np.float32)
    f = np.asarray(m.faces, dtype=np.int64)
    _check_arrays(p, v, f)
    return v, f


def _geometry_colors(g, gltf: bool) -> np.ndarray | None:
    """A trimesh geometry's colours per vertex, uint8 sRGB [V, 3], or None when it has none."""
    vis = getattr(g, "visual", None)
    kind = getattr(vis, "kind", None)
    try:
        if kind == "texture" and getattr(vis, "uv", None) is None and "color" in vis.vertex_attributes:
            # glTF COLOR_0 beside a material without a texture image (as rpg writes GLB)
            c, kind = np.asarray(vis.vertex_attributes["color"]), "vertex"
        elif kind == "texture":
            c = np.asarray(vis.to_color().vertex_colors)
        elif kind in ("vertex", "face"):
            c = np.asarray(vis.vertex_colors)
        else:
            return None
    except Exception:  # noqa: BLE001 - a texture trimesh cannot sample: treat as uncoloured
        return None
    if c.ndim != 2 or c.shape[0] != len(g.vertices) or c.shape[1] < 3:
        return None
    c = c[:, :3].astype(np.uint8)
    if gltf and kind == "vertex":  # COLOR_0 is linear
        c = np.round(linear_to_srgb(c / 255.0) * 255.0).astype(np.uint8)
    return c


def load_mesh_with_colors(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Mesh file -> (vertices [V, 3] float32, faces [F, 3] int64, colours [V, 3] uint8 sRGB or None).

    Colours come from vertex colours, face colours (spread to their vertices) or a texture sampled at
    each vertex's UV; None when no part of the file has any. In a scene whose parts differ, the parts
    without colour get the renderer's grey. Nodes' transforms are applied.
    """
    import trimesh

    p = _checked_path(path)
    ext = p.suffix.lower()
    try:
        scene = trimesh.load(str(p), file_type=ext[1:], force="scene", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise InputError(f"{p}: cannot read mesh ({type(e).__name__}: {e})") from None
    # the scene graph's instances (`Scene.dump` would drop the glTF colours kept beside a material)
    geoms, mats = [], []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        g = scene.geometry.get(name)
        if isinstance(g, trimesh.Trimesh) and len(g.faces):
            geoms.append(g)
            mats.append(np.asarray(transform, np.float64))
    if not geoms:
        raise InputError(f"{p}: no triangle faces (not a mesh; a point cloud?)")
    cols = [_geometry_colors(g, ext == ".glb") for g in geoms]
    vs, fs, offset = [], [], 0
    for g, T in zip(geoms, mats):
        gv = np.asarray(g.vertices, np.float64) @ T[:3, :3].T + T[:3, 3]
        gf = np.asarray(g.faces, np.int64)
        if np.linalg.det(T[:3, :3]) < 0:  # a mirroring node: keep the faces outward
            gf = gf[:, ::-1]
        vs.append(gv.astype(np.float32))
        fs.append(gf + offset)
        offset += len(g.vertices)
    v, f = np.concatenate(vs), np.ascontiguousarray(np.concatenate(fs))
    _check_arrays(p, v, f)
    colors = None
    if any(c is not None for c in cols):
        grey = np.full(3, 184, np.uint8)  # 0.72, the renderer's default albedo
        colors = np.concatenate([c if c is not None else np.tile(grey, (len(g.vertices), 1))
                                 for c, g in zip(cols, geoms)])
    return v, f, colors


def _gltf_material(glb: bytes) -> bytes:
    """Give every primitive of a GLB without a material a plain non-metallic white one (glTF's default
    material is fully metallic, which makes vertex colours look dark in PBR viewers)."""
    magic, version, _ = struct.unpack_from("<4sII", glb, 0)
    if magic != b"glTF" or version != 2:
        return glb
    jlen, jtype = struct.unpack_from("<I4s", glb, 12)
    if jtype != b"JSON":
        return glb
    doc = json.loads(glb[20 : 20 + jlen].decode())
    rest = glb[20 + jlen :]
    materials = doc.setdefault("materials", [])
    index = len(materials)
    materials.append({"name": "rpg_vertex_color", "doubleSided": True,
                      "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                                               "metallicFactor": 0.0, "roughnessFactor": 0.9}})
    for mesh in doc.get("meshes", []):
        for prim in mesh.get("primitives", []):
            prim.setdefault("material", index)
    js = json.dumps(doc, separators=(",", ":"), sort_keys=True).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + len(rest)
    return struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON") + js + rest


def mesh_bytes(
    vertices: np.ndarray, faces: np.ndarray, file_type: str, vertex_colors: np.ndarray | None = None
) -> bytes:
    """[V, 3], [F, 3], optional sRGB colours [V, 3|4] (uint8, or float in [0, 1]) -> encoded file bytes.

    STL drops the colours (the caller decides whether that deserves a warning).
    """
    import trimesh

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"vertices must have shape [V, 3], got {list(v.shape)}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"faces must have shape [F, 3], got {list(f.shape)}")
    if len(f) == 0:
        raise InputError("faces: mesh has no faces")
    if not np.isfinite(v).all():
        raise InputError("vertices: contain NaN or infinite values")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"faces: indices must be in [0, {len(v) - 1}]")
    kw = {}
    if vertex_colors is not None and file_type != "stl":
        c = np.asarray(vertex_colors)
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4):
            raise InputError(f"vertex_colors must have shape [{len(v)}, 3|4], got {list(c.shape)}")
        c = c.astype(np.float64) / 255.0 if c.dtype == np.uint8 else np.clip(c.astype(np.float64), 0.0, 1.0)
        if file_type == "glb":
            c = np.concatenate([srgb_to_linear(c[:, :3]), c[:, 3:]], axis=1)
        kw["vertex_colors"] = np.round(c * 255.0).astype(np.uint8)
    m = trimesh.Trimesh(vertices=v, faces=f, process=False, **kw)
    out = m.export(file_type=file_type)
    out = out.encode("utf-8") if isinstance(out, str) else bytes(out)
    if file_type == "glb" and kw:
        out = _gltf_material(out)
    return out


def save_mesh(
    path: str | Path, vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray | None = None
) -> None:
    """Write a mesh atomically; format from the suffix (.ply binary, .obj, .glb, .stl binary)."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in MESH_FORMATS:
        raise InputError(f"{p}: unsupported mesh format {ext!r} (use {', '.join(MESH_FORMATS)})")
    atomic_write_bytes(p, mesh_bytes(vertices, faces, ext[1:], vertex_colors))
