"""Figures: one mesh tile (the camera of `metrics/figure.py`), the objects × configurations grid, PNG bytes."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

TILE_YAW_DEG = 30.0
TILE_ELEVATION_DEG = 20.0


def render_tile(vertices: Any, faces: Any, colors: Any, size: int = 160) -> np.ndarray:
    """`[size, size, 3]` uint8: the mesh (`vertices [V, 3]` in the normalised GT frame, +Y up, `faces
    [F, 3]`, `colors [V, 3]` uint8) from yaw 30°, elevation 20°, on white (camera of `metrics/figure.py`)."""
    from rpg_cli.metrics.figure import DISTANCE, FOV_DEG, look_at_w2c
    from rpg_cli.render.raster import render_mesh

    f_px = 0.5 * size / math.tan(math.radians(FOV_DEG) / 2)
    K = np.array([[f_px, 0, size / 2], [0, f_px, size / 2], [0, 0, 1.0]], np.float32)
    a, el = math.radians(TILE_YAW_DEG), math.radians(TILE_ELEVATION_DEG)
    eye = DISTANCE * np.array([math.sin(a) * math.cos(el), math.sin(el), math.cos(a) * math.cos(el)])
    r = render_mesh(np.asarray(vertices, np.float32), np.asarray(faces, np.int64), K,
                    look_at_w2c(eye).astype(np.float32), size, size, vertex_colors=np.asarray(colors))
    rgba = np.asarray(r.rgba).astype(np.float32)
    alpha = rgba[..., 3:4] / 255.0
    return np.round(rgba[..., :3] * alpha + 255.0 * (1.0 - alpha)).astype(np.uint8)


def png_bytes(rgb: np.ndarray) -> bytes:
    """`[H, W, 3]` uint8 → the bytes of a PNG file."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _failed_tile(size: int, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (size, size), (235, 235, 235))
    ImageDraw.Draw(img).text((8, size // 2 - 6), text, fill=(160, 0, 0))
    return np.asarray(img)


def grid_image(
    objects: Sequence[str], config_names: Sequence[str], tiles: Mapping[tuple[str, str], Path | None],
    size: int = 160,
) -> np.ndarray:
    """`[H, W, 3]` uint8: objects (rows) × configurations (columns), labels on the top and left.

    `tiles[(object, configuration)]` is a tile PNG or None (a failed / missing row: grey, "failed").
    """
    from PIL import Image, ImageDraw

    label_w, head_h = 120, 24
    W = label_w + size * len(config_names)
    H = head_h + size * max(len(objects), 1)
    img = Image.new("RGB", (W, H), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    for j, name in enumerate(config_names):
        draw.text((label_w + j * size + 6, 6), name, fill=(0, 0, 0))
    for i, obj in enumerate(objects):
        y = head_h + i * size
        draw.text((6, y + size // 2 - 6), obj[:18], fill=(0, 0, 0))
        for j, name in enumerate(config_names):
            path = tiles.get((obj, name))
            tile = None
            if path is not None and Path(path).is_file():
                t = Image.open(path).convert("RGB")
                tile = t if t.size == (size, size) else t.resize((size, size))
            if tile is None:
                tile = Image.fromarray(_failed_tile(size, "failed"))
            img.paste(tile, (label_w + j * size, y))
    return np.asarray(img)
