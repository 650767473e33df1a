"""`--preview out.png`: the input views beside four renders of the result, so a user sees at a glance
what came out. Top row: the condition images as the DiT saw them; bottom row: the mesh from four
yaw angles (package CPU renderer)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from rpg_cli.cache import Artifact, atomic_write_bytes

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def _tile(img: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((size, size), Image.BILINEAR))


def preview_image(artifacts: Mapping[str, Artifact], size: int = 192) -> np.ndarray:
    """RGB uint8 `[2·size, max(V, 4)·size, 3]`: input views (top), four renders of the mesh (bottom)."""
    from rpg_cli.metrics.figure import four_view_cameras
    from rpg_cli.render.raster import render_views

    tops = []
    if "segment" in artifacts:
        imgs = np.asarray(artifacts["segment"]["cond_images"], np.float32)  # [V, 3, S, S], normalised
        for im in imgs:
            rgb = (im.transpose(1, 2, 0) * IMAGENET_STD + IMAGENET_MEAN).clip(0, 1)
            tops.append(_tile((rgb * 255).round().astype(np.uint8), size))
    v = np.asarray(artifacts["extract"]["vertices"], np.float32)
    f = np.asarray(artifacts["extract"]["faces"], np.int64)
    K, w2cs = four_view_cameras(size)
    renders = render_views(v, f, np.stack([K] * len(w2cs)), np.stack(w2cs), size, size,
                           face_colors=np.tile([[0.75, 0.72, 0.68]], (f.shape[0], 1)))
    bottoms = []
    for r in renders:
        rgba = r.rgba.numpy()
        a = rgba[..., 3:4].astype(np.float32) / 255.0
        bottoms.append((rgba[..., :3] * a + 255 * (1 - a)).round().astype(np.uint8))
    cols = max(len(tops), len(bottoms))
    canvas = np.full((2 * size, cols * size, 3), 255, np.uint8)
    for i, t in enumerate(tops):
        canvas[:size, i * size : (i + 1) * size] = t
    for i, b in enumerate(bottoms):
        canvas[size:, i * size : (i + 1) * size] = b
    return canvas


def write_preview(path: str | Path, artifacts: Mapping[str, Artifact], size: int = 192) -> None:
    """Write the preview PNG atomically."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(preview_image(artifacts, size)).save(buf, format="PNG")
    atomic_write_bytes(Path(path), buf.getvalue())
