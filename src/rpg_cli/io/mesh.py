"""Triangle meshes from/to PLY, OBJ, GLB (glTF binary) and STL, via trimesh.

`load_mesh(path) -> (vertices [V, 3] float32, faces [F, 3] int64)`; a scene is flattened into one mesh
(node transforms applied). `save_mesh` writes atomically, with the format from the suffix; equal
inputs give equal bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rpg_cli.errors import InputError
from rpg_cli.cache import atomic_write_bytes

MESH_FORMATS = (".ply", ".obj", ".glb", ".stl")


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Mesh file -> (vertices [V, 3] float32, faces [F, 3] int64), vertex order as stored (not merged)."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: file not found")
    ext = p.suffix.lower()
    if ext not in MESH_FORMATS:
        raise InputError(f"{p}: unsupported mesh format {ext!r} (use {', '.join(MESH_FORMATS)})")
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
    if not np.isfinite(v).all():
        raise InputError(f"{p}: vertices contain NaN or infinite values")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"{p}: face indices out of range")
    return v, f


def mesh_bytes(
    vertices: np.ndarray, faces: np.ndarray, file_type: str, vertex_colors: np.ndarray | None = None
) -> bytes:
    """[V, 3], [F, 3], optional colors [V, 3|4] (uint8, or float in [0, 1]) -> encoded file bytes."""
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
    if vertex_colors is not None:
        c = np.asarray(vertex_colors)
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4):
            raise InputError(f"vertex_colors must have shape [{len(v)}, 3|4], got {list(c.shape)}")
        if c.dtype != np.uint8:
            c = np.round(np.clip(c.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)
        kw["vertex_colors"] = c
    m = trimesh.Trimesh(vertices=v, faces=f, process=False, **kw)
    out = m.export(file_type=file_type)
    return out.encode("utf-8") if isinstance(out, str) else bytes(out)


def save_mesh(
    path: str | Path, vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray | None = None
) -> None:
    """Write a mesh atomically; format from the suffix (.ply binary, .obj, .glb, .stl binary)."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in MESH_FORMATS:
        raise InputError(f"{p}: unsupported mesh format {ext!r} (use {', '.join(MESH_FORMATS)})")
    atomic_write_bytes(p, mesh_bytes(vertices, faces, ext[1:], vertex_colors))
