"""`--preview out.png`: what came out, readable at a glance.

Each input view (the photo, cropped to the object) beside the result rendered from that view's
camera, the mesh's vertex colours shown unlit so they compare with the photo directly; then two novel
views of the result (lightly shaded, from front-left and back-right above). Tiles are `size` pixels
(at least 256) with a caption; the pairs wrap two to a row. Without colours the mesh is drawn grey and
lit; without input views (`rpg invert` of a bare cloud) only the novel views are shown.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from rpg_cli.cache import Artifact, atomic_write_bytes

MIN_TILE = 256
CAPTION = 22
GAP = 6
PAIRS_PER_ROW = 2
NOVEL_YAWS_DEG = (45.0, 225.0)
NOVEL_ELEVATION_DEG = 20.0
NOVEL_FOV_DEG = 40.0
BORDER = 0.12
"""Margin around the object's mask in a view tile, × the mask's larger side."""


def _on_white(rgba: np.ndarray) -> np.ndarray:
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    return np.round(rgba[..., :3].astype(np.float32) * a + 255.0 * (1.0 - a)).astype(np.uint8)


def _square_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    """A square `[x0, y0, x1, y1]` around the mask's bounding box with a `BORDER` margin (whole image if empty)."""
    H, W = mask.shape
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        side = float(max(H, W))
        return (W - side) / 2, (H - side) / 2, (W + side) / 2, (H + side) / 2
    cx, cy = (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2
    side = max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()) * (1 + 2 * BORDER)
    return cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2


def _crop(rgb: np.ndarray, box, size: int) -> np.ndarray:
    """`rgb [H, W, 3]` uint8 cropped to `box` (white outside the image), resized to `size`²."""
    from PIL import Image

    x0, y0, x1, y1 = box
    return np.asarray(Image.fromarray(rgb).transform((size, size), Image.Transform.EXTENT, (x0, y0, x1, y1),
                                                     resample=Image.BILINEAR, fillcolor=(255, 255, 255)))


def _box_K(K: np.ndarray, box, size: int) -> np.ndarray:
    x0, y0, x1, y1 = box
    s = size / (x1 - x0)
    A = np.array([[s, 0.0, -x0 * s], [0.0, s, -y0 * s], [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, np.float64)


def novel_cameras(vertices: np.ndarray, size: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """(K [3, 3], two w2c [4, 4]) framing the mesh's bounding sphere from `NOVEL_YAWS_DEG` about +Y."""
    from rpg_cli.metrics.figure import look_at_w2c

    lo, hi = vertices.min(0), vertices.max(0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(vertices - centre, axis=1).max()), 1e-3)
    half = math.radians(NOVEL_FOV_DEG) / 2
    dist = radius / math.sin(half) * 1.05
    f = 0.5 * size / math.tan(half)
    K = np.array([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])
    el = math.radians(NOVEL_ELEVATION_DEG)
    cams = []
    for yaw in NOVEL_YAWS_DEG:
        a = math.radians(yaw)
        eye = centre + dist * np.array([math.sin(a) * math.cos(el), math.sin(el), math.cos(a) * math.cos(el)])
        cams.append(look_at_w2c(eye, centre))
    return K, cams


def _views(artifacts: Mapping[str, Artifact], params: Any):
    """Per input view: (photo uint8 [H, W, 3] on white, mask, K, w2c, caption of the result), in the
    pixels the colouring used; [] when the run has no views with cameras."""
    from rpg_cli.io.images import load_image
    from rpg_cli.stages.color import MAX_SIDE, load_views

    seg, rec = artifacts.get("segment"), artifacts.get("reconstruct")
    if params is None or not getattr(params, "images", ()) or seg is None or rec is None or "w2c" not in rec:
        return []
    _, masks, Ks, w2cs = load_views(params, seg, rec, MAX_SIDE)
    Ks = Ks.numpy()
    quality: list[dict] = []
    col = artifacts.get("color")
    if col is not None and "view_K" in col and len(col["view_K"]) == len(Ks):
        Ks = np.asarray(col["view_K"], np.float64)  # the cameras after the silhouette correction
        quality = col.header.get("meta", {}).get("views", [])
    ids = list(params.view_ids) if len(params.view_ids) == len(params.images) else list(range(len(params.images)))
    out = []
    for i, f in enumerate(params.images):
        img = load_image(f, max_side=MAX_SIDE)
        rgb = img.rgb
        if img.alpha is not None:
            a = img.alpha[..., None].astype(np.float32) / 255.0
            rgb = np.round(rgb.astype(np.float32) * a + 255.0 * (1.0 - a)).astype(np.uint8)
        caption = "result from this camera"
        if i < len(quality):
            q = quality[i]
            caption = f"result, IoU {q['iou']:.2f}" + ("" if q["used"] else " (dropped)")
        out.append((rgb, masks[i].numpy(), Ks[i], w2cs[i].numpy(), f"view {ids[i]}: {Path(f).name}", caption))
    return out


def preview_image(artifacts: Mapping[str, Artifact], params: Any = None, size: int = MIN_TILE) -> np.ndarray:
    """RGB uint8 image: rows of (input view | result from its camera) pairs, two pairs a row, then the
    two novel views; each tile `max(size, 256)`² with a caption above it."""
    from PIL import Image, ImageDraw, ImageFont

    from rpg_cli.render.raster import Light, render_views
    from rpg_cli.stages.color import vertex_colors

    size = max(int(size), MIN_TILE)
    v = np.asarray(artifacts["extract"]["vertices"], np.float32)
    f = np.asarray(artifacts["extract"]["faces"], np.int64)
    colors = vertex_colors(artifacts.get("color"), len(v))
    unlit = Light(ambient=1.0, diffuse=0.0)
    soft = Light(ambient=0.7, diffuse=0.45)

    def render(K, w2c, light) -> np.ndarray:
        r = render_views(v, f, np.asarray(K, np.float32)[None], np.asarray(w2c, np.float32)[None], size, size,
                         vertex_colors=colors, light=light if colors is not None else Light())[0]
        return _on_white(r.rgba.numpy())

    items: list[list[tuple[str, np.ndarray]]] = []
    for rgb, mask, K, w2c, cap_in, cap_out in _views(artifacts, params):
        box = _square_box(mask)
        items.append([(cap_in, _crop(rgb, box, size)), (cap_out, render(_box_K(K, box, size), w2c, unlit))])
    Kn, novel = novel_cameras(v, size)
    items.append([(f"novel view (yaw {yaw:g}°)", render(Kn, w2c, soft)) for yaw, w2c in zip(NOVEL_YAWS_DEG, novel)])

    per_row = PAIRS_PER_ROW if len(items) > 1 else 1
    rows = math.ceil(len(items) / per_row)
    cell_w, cell_h = size + GAP, size + CAPTION + GAP
    canvas = Image.new("RGB", (per_row * 2 * cell_w + GAP * (per_row - 1) * 2 + GAP, rows * cell_h + GAP), "white")
    draw = ImageDraw.Draw(canvas)
    try:
        font = ImageFont.load_default(size=14)
    except TypeError:  # Pillow < 10.1: the bitmap font
        font = ImageFont.load_default()
    for k, pair in enumerate(items):
        r, c = divmod(k, per_row)
        x0 = GAP + c * (2 * cell_w + 2 * GAP)
        y0 = GAP + r * cell_h
        for j, (caption, tile) in enumerate(pair):
            x = x0 + j * cell_w
            while len(caption) > 4 and draw.textlength(caption, font=font) > size - 4:
                caption = caption[:-2].rstrip() + "…"  # keep each caption above its own tile
            draw.text((x + 2, y0 + 3), caption, fill=(40, 40, 40), font=font)
            canvas.paste(Image.fromarray(tile), (x, y0 + CAPTION))
    return np.asarray(canvas)


def write_preview(path: str | Path, artifacts: Mapping[str, Artifact], params: Any = None, size: int = MIN_TILE) -> None:
    """Write the preview PNG atomically (`params`: the run's parameters, for the input images)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(preview_image(artifacts, params, size)).save(buf, format="PNG")
    atomic_write_bytes(Path(path), buf.getvalue())
