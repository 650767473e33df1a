"""Error figure: the error-coloured PRED mesh from 4 views about +Y, with a colour bar (PNG).

Uses the package's CPU renderer (`rpg_cli.render.raster.render_mesh`, imported lazily). Cameras: OpenCV
look-at cameras at yaw 0/90/180/270° about +Y, 20° elevation, distance 5.2, horizontal FoV 40°, so the
whole [-1, 1]³ cube (bounding sphere √3) is in view.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.metrics.evaluate import error_colormap

YAWS_DEG = (0.0, 90.0, 180.0, 270.0)
ELEVATION_DEG = 20.0
DISTANCE = 5.2
FOV_DEG = 40.0


def look_at_w2c(eye: Any, target: Any = None, up: Any = None) -> np.ndarray:
    """`[4, 4]` OpenCV camera-from-world (x right, y down, z forward) of a camera at `eye [3]` looking at
    `target [3]` (default the origin) with world `up [3]` (default +Y) pointing up in the image."""
    eye = np.asarray(eye, dtype=np.float64)
    target = np.zeros(3) if target is None else np.asarray(target, dtype=np.float64)
    up = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    w2c = np.eye(4)
    w2c[:3, :3] = np.stack([x, y, z])
    w2c[:3, 3] = -w2c[:3, :3] @ eye
    return w2c


def four_view_cameras(size: int) -> tuple[np.ndarray, list[np.ndarray]]:
    f = 0.5 * size / math.tan(math.radians(FOV_DEG) / 2)
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    el = math.radians(ELEVATION_DEG)
    cams = []
    for yaw in YAWS_DEG:
        a = math.radians(yaw)
        eye = DISTANCE * np.array([math.sin(a) * math.cos(el), math.sin(el), math.cos(a) * math.cos(el)])
        cams.append(look_at_w2c(eye))
    return K, cams


def error_figure(
    path: str | Path, vertices: Any, faces: Any, errors: Any, vmax: float = 0.1, size: int = 256
) -> None:
    """Write a PNG: 4 views of the mesh coloured by `errors` (viridis, clipped to [0, vmax]) + colour bar.

    Args:
        vertices: `[V, 3]` in the normalised GT frame ([-1, 1], +Y up).
        faces: `[F, 3]`.
        errors: `[V]` per-vertex errors (`error_per_vertex`).
        size: side of each square view in pixels.
    """
    from PIL import Image, ImageDraw

    from rpg_cli.render.raster import render_mesh

    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    e = np.asarray(errors, dtype=np.float64)
    check_shape(v, "[V, 3]", "vertices")
    check_shape(f, "[F, 3]", "faces")
    check_shape(e, f"[{len(v)}]", "errors")
    if not str(path).lower().endswith(".png"):
        raise InputError(f"--figure: {path}: must be a .png file")
    colors = error_colormap(e, vmax)
    K, cams = four_view_cameras(size)
    panels = []
    for w2c in cams:
        r = render_mesh(v, f, K.astype(np.float32), w2c.astype(np.float32), size, size, vertex_colors=colors)
        rgba = np.asarray(r.rgba)
        alpha = rgba[..., 3:4].astype(np.float32) / 255
        panels.append((rgba[..., :3] * alpha + 255 * (1 - alpha)).astype(np.uint8))
    bar_h, pad = 18, 24
    canvas = np.full((size + bar_h + 2 * pad, size * len(panels), 3), 255, dtype=np.uint8)
    canvas[:size] = np.concatenate(panels, axis=1)
    x0, x1 = size // 2, size * len(panels) - size // 2
    bar = error_colormap(np.linspace(0, vmax, x1 - x0), vmax)
    canvas[size + pad // 2 : size + pad // 2 + bar_h, x0:x1] = bar[None]
    img = Image.fromarray(canvas)
    draw = ImageDraw.Draw(img)
    ty = size + pad // 2 + bar_h + 2
    draw.text((x0, ty), "0", fill=(0, 0, 0))
    draw.text((x1 - 40, ty), f"{vmax:g}+", fill=(0, 0, 0))
    draw.text(((x0 + x1) // 2 - 60, ty), "error (normalised GT frame)", fill=(0, 0, 0))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
