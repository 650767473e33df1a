"""Point clouds from/to PLY (ascii and binary), NPY and NPZ.

`PointCloud` holds points [N, 3] float32 and optional normals [N, 3], confidence [N] (>= 0, higher is
more reliable) and colors [N, 3] (float32 in [0, 1]). PLY vertex properties read: x y z, nx ny nz,
confidence (or conf), red green blue (uchar 0..255 or float 0..1). NPY: [N, 3] xyz, [N, 6] xyz+normal,
[N, 7] xyz+normal+confidence. NPZ keys: points|xyz, normals, confidence|conf, colors; or a Hunyuan3D-2.1
dataset `surface.npz` (`random_surface` [N, 6] float16: xyz + normal in its [0, 1] box, which
`rpg invert --normalize` maps into the canonical cube; `sharp_surface` is not read). Such a file samples two
sheets a small gap apart, the inner one with inward normals; only the samples of the sheet facing the air are
read (`geometry.shell.outer_shell`; all of them if that would keep less than `OUTER_SHELL_MIN_FRACTION`).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from rpg_cli.cache import atomic_write_bytes  # noqa: F401 - re-exported for io users
import numpy as np

from rpg_cli.errors import InputError
from rpg_cli.geometry.shell import outer_shell

OUTER_SHELL_MIN_FRACTION = 0.2
"""A dataset surface.npz is read whole when fewer of its samples than this face the air (not a double shell)."""

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class PointCloud:
    """points [N, 3] float32; normals [N, 3] | None; confidence [N] | None; colors [N, 3] in [0, 1] | None."""

    points: np.ndarray
    normals: np.ndarray | None = None
    confidence: np.ndarray | None = None
    colors: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


def validate_point_cloud(pc: PointCloud, name: str = "point cloud") -> PointCloud:
    """Check shapes and values; return a copy with float32 arrays. Raises InputError naming `name`."""
    pts = np.asarray(pc.points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{name}: points must have shape [N, 3], got {list(pts.shape)}")
    n = pts.shape[0]
    if n == 0:
        raise InputError(f"{name}: empty point cloud")
    pts = pts.astype(np.float32)
    if not np.isfinite(pts).all():
        raise InputError(f"{name}: points contain NaN or infinite values")
    out = PointCloud(pts)
    if pc.normals is not None:
        nrm = np.asarray(pc.normals, dtype=np.float32)
        if nrm.shape != (n, 3):
            raise InputError(f"{name}: normals must have shape [{n}, 3], got {list(nrm.shape)}")
        if not np.isfinite(nrm).all():
            raise InputError(f"{name}: normals contain NaN or infinite values")
        out.normals = nrm
    if pc.confidence is not None:
        c = np.asarray(pc.confidence, dtype=np.float32)
        if c.ndim == 2 and c.shape[1] == 1:  # [N, 1] column
            c = c[:, 0]
        if c.shape != (n,):
            raise InputError(f"{name}: confidence has length {list(c.shape)}, expected [{n}] (one per point)")
        if not np.isfinite(c).all():
            raise InputError(f"{name}: confidence contains NaN or infinite values")
        if (c < 0).any():
            raise InputError(f"{name}: confidence must be >= 0, min is {float(c.min())}")
        out.confidence = c
    if pc.colors is not None:
        col = np.asarray(pc.colors)
        if col.shape != (n, 3):
            raise InputError(f"{name}: colors must have shape [{n}, 3], got {list(col.shape)}")
        col = col.astype(np.float32) / 255.0 if col.dtype == np.uint8 else col.astype(np.float32)
        if not np.isfinite(col).all():
            raise InputError(f"{name}: colors contain NaN or infinite values")
        out.colors = np.clip(col, 0.0, 1.0)
    return out


# ---------------------------------------------------------------------------------------------- PLY

def _parse_ply_header(f, name: str) -> tuple[str, list[tuple[str, int, list[tuple]]]]:
    if f.readline().strip() != b"ply":
        raise InputError(f"{name}: not a PLY file (missing 'ply' magic)")
    fmt = None
    elements: list[tuple[str, int, list[tuple]]] = []
    while True:
        line = f.readline()
        if not line:
            raise InputError(f"{name}: malformed PLY header (no end_header)")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            if len(words) < 2 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputError(f"{name}: malformed PLY header (unknown format line {line.strip()!r})")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(f"{name}: malformed PLY header (bad element line {line.strip()!r})")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise InputError(f"{name}: malformed PLY header (property before any element)")
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _PLY_TYPES or words[3] not in _PLY_TYPES:
                    raise InputError(f"{name}: malformed PLY header (bad list type {line.strip()!r})")
                elements[-1][2].append(("list", words[4], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1][2].append(("scalar", words[2], _PLY_TYPES[words[1]]))
            else:
                raise InputError(f"{name}: malformed PLY header (bad property line {line.strip()!r})")
        else:
            raise InputError(f"{name}: malformed PLY header (unexpected line {line.strip()!r})")
    if fmt is None:
        raise InputError(f"{name}: malformed PLY header (no format line)")
    return fmt, elements


def _skip_binary_element(buf: memoryview, pos: int, count: int, props: list[tuple], endian: str) -> int:
    for _ in range(count):
        for prop in props:
            if prop[0] == "scalar":
                pos += np.dtype(prop[2]).itemsize
            else:
                cnt = int(np.frombuffer(buf, endian + prop[2], 1, pos)[0])
                pos += np.dtype(prop[2]).itemsize + cnt * np.dtype(prop[3]).itemsize
    return pos


def _skip_ascii_element(tokens: list[bytes], pos: int, count: int, props: list[tuple], name: str) -> int:
    try:
        for _ in range(count):
            for prop in props:
                pos += 1 if prop[0] == "scalar" else 1 + int(tokens[pos])
    except (IndexError, ValueError):
        raise InputError(f"{name}: malformed ASCII element data") from None
    return pos


def read_ply_vertices(path: str | Path) -> dict[str, np.ndarray]:
    """PLY file -> {property name: [N] array} of its `vertex` element (ascii or binary)."""
    name = str(path)
    try:
        with open(path, "rb") as f:
            fmt, elements = _parse_ply_header(f, name)
            body = f.read()
    except FileNotFoundError:
        raise InputError(f"{name}: file not found") from None
    except OSError as e:
        raise InputError(f"{name}: cannot read ({e})") from None
    if not any(e[0] == "vertex" for e in elements):
        raise InputError(f"{name}: PLY has no 'vertex' element")
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for el_name, count, props in elements:
            if el_name != "vertex":
                pos = _skip_ascii_element(tokens, pos, count, props, name)
                continue
            if any(p[0] == "list" for p in props):
                raise InputError(f"{name}: list properties on vertices are not supported")
            need = count * len(props)
            if len(tokens) - pos < need:
                raise InputError(f"{name}: expected {count} vertex rows of {len(props)} values, data is shorter")
            try:
                arr = np.array(tokens[pos:pos + need], dtype=np.float64).reshape(count, len(props))
            except ValueError:
                raise InputError(f"{name}: malformed ASCII vertex data (not numbers)") from None
            return {p[1]: arr[:, j].astype(p[2]) for j, p in enumerate(props)}
    endian = "<" if fmt == "binary_little_endian" else ">"
    buf = memoryview(body)
    pos = 0
    for el_name, count, props in elements:
        if el_name != "vertex":
            pos = _skip_binary_element(buf, pos, count, props, endian)
            continue
        if any(p[0] == "list" for p in props):
            raise InputError(f"{name}: list properties on vertices are not supported")
        dt = np.dtype([(p[1], endian + p[2]) for p in props])
        if len(buf) - pos < dt.itemsize * count:
            raise InputError(f"{name}: truncated PLY (vertex data shorter than the header says)")
        arr = np.frombuffer(buf, dt, count, pos)
        return {p[1]: np.array(arr[p[1]]) for p in props}
    raise InputError(f"{name}: PLY has no 'vertex' element")  # unreachable


def _from_ply(path: Path) -> PointCloud:
    props = read_ply_vertices(path)
    if not all(k in props for k in "xyz"):
        raise InputError(f"{path}: PLY vertices lack x/y/z properties")
    pts = np.stack([props["x"], props["y"], props["z"]], 1)
    has_n = all(k in props for k in ("nx", "ny", "nz"))
    nrm = np.stack([props["nx"], props["ny"], props["nz"]], 1) if has_n else None
    conf = props.get("confidence", props.get("conf"))
    col = None
    if all(k in props for k in ("red", "green", "blue")):
        col = np.stack([props["red"], props["green"], props["blue"]], 1)
        col = col.astype(np.float32) / 255.0 if col.dtype.kind in "ui" else col.astype(np.float32)
    return PointCloud(pts, nrm, conf, col)


def _from_npy(path: Path) -> PointCloud:
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable .npy file ({e})") from None
    if a.ndim != 2 or a.shape[1] not in (3, 6, 7):
        raise InputError(f"{path}: .npy must be [N, 3], [N, 6] or [N, 7], got {list(a.shape)}")
    return PointCloud(a[:, :3], a[:, 3:6] if a.shape[1] >= 6 else None, a[:, 6] if a.shape[1] == 7 else None)


def _from_npz(path: Path) -> PointCloud:
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable .npz file ({e})") from None
    if "random_surface" in d and "points" not in d and "xyz" not in d:  # a Hunyuan3D-2.1 surface.npz
        a = d["random_surface"]
        if a.ndim != 2 or a.shape[1] != 6:
            raise InputError(f"{path}: 'random_surface' must be [N, 6] (xyz + normal), got {list(a.shape)}")
        a = a.astype(np.float32)
        nrm = a[:, 3:6]
        norm = np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm = np.where(norm > 0, nrm / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
        outer = outer_shell(a[:, :3], nrm)  # its two sheets: the one facing the air is the surface
        if len(a) and outer.mean() >= OUTER_SHELL_MIN_FRACTION:
            return PointCloud(a[outer, :3], nrm[outer])
        return PointCloud(a[:, :3], nrm)
    key = "points" if "points" in d else "xyz" if "xyz" in d else None
    if key is None:
        raise InputError(f"{path}: .npz needs a 'points' or 'xyz' array (or a dataset surface.npz's "
                         f"'random_surface'), has {sorted(d)}")
    conf = d.get("confidence", d.get("conf"))
    return PointCloud(d[key], d.get("normals"), conf, d.get("colors"))


def load_point_cloud(path: str | Path) -> PointCloud:
    """.ply / .npy / .npz -> validated PointCloud (float32). Bad files raise InputError naming the file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: file not found")
    ext = p.suffix.lower()
    if ext == ".ply":
        pc = _from_ply(p)
    elif ext == ".npy":
        pc = _from_npy(p)
    elif ext == ".npz":
        pc = _from_npz(p)
    else:
        raise InputError(f"{p}: unsupported point-cloud format {ext!r} (use .ply, .npy or .npz)")
    return validate_point_cloud(pc, str(p))


def point_cloud_ply_bytes(pc: PointCloud) -> bytes:
    """PointCloud -> binary little-endian PLY bytes (x y z [nx ny nz] [confidence] [red green blue])."""
    pc = validate_point_cloud(pc)
    fields: list[tuple[str, str, np.ndarray]] = [(a, "<f4", pc.points[:, j]) for j, a in enumerate("xyz")]
    if pc.normals is not None:
        fields += [(a, "<f4", pc.normals[:, j]) for j, a in enumerate(("nx", "ny", "nz"))]
    if pc.confidence is not None:
        fields.append(("confidence", "<f4", pc.confidence))
    if pc.colors is not None:
        c8 = np.round(pc.colors * 255.0).astype(np.uint8)
        fields += [(a, "u1", c8[:, j]) for j, a in enumerate(("red", "green", "blue"))]
    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pc)}"]
    header += [f"property {ply_type[t]} {n}" for n, t, _ in fields]
    header.append("end_header")
    arr = np.empty(len(pc), dtype=np.dtype([(n, t) for n, t, _ in fields]))
    for n, _, v in fields:
        arr[n] = v
    return ("\n".join(header) + "\n").encode("ascii") + arr.tobytes()


def save_point_cloud(path: str | Path, pc: PointCloud) -> None:
    """PointCloud -> `path` (.ply binary with a `confidence` property, or .npz), written atomically."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext == ".ply":
        atomic_write_bytes(p, point_cloud_ply_bytes(pc))
    elif ext == ".npz":
        import io

        pc = validate_point_cloud(pc)
        arrays = {k: v for k, v in (("points", pc.points), ("normals", pc.normals),
                                     ("confidence", pc.confidence), ("colors", pc.colors)) if v is not None}
        bio = io.BytesIO()
        np.savez(bio, **arrays)
        atomic_write_bytes(p, bio.getvalue())
    else:
        raise InputError(f"{p}: unsupported point-cloud output format {ext!r} (use .ply or .npz)")
