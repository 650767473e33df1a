"""One PNG grid of the shape world: a row per family, a column per seed, each shape rendered with its
seeded appearance (materials, textures, gloss, glass, lights) from a fixed three-quarter view.

Usage: python tools/corpus_gallery.py [-o runs/gallery.png] [--families chair,torus] [--seeds 0,1,2,3]
                                      [--size 128] [--resolution 96] [--flat]
Families default to every name in `rpg_cli.corpus.CATEGORIES` at run time. Long lists wrap into
side-by-side blocks of rows (`--rows-per-block`, default: a roughly square picture). A shape that
fails to build becomes a red cell naming the error (and a line on stderr); the rest still render.
Each cell is rendered at twice its size and downsampled (anti-aliasing), over a mid-grey ground.
"""

from __future__ import annotations

import argparse
import io
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

from rpg_cli.cache import atomic_write_bytes
from rpg_cli.corpus import CATEGORIES, FAMILY_GROUP, make_shape
from rpg_cli.corpus.appearance import shape_appearance
from rpg_cli.render import look_at_w2c, render_views
from rpg_cli.render.protocols import intrinsics

GROUND = np.array([118, 121, 126], np.float32)  # mid grey: near-black and near-white both read on it
FOV = math.radians(30.0)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed-size bitmap font
        return ImageFont.load_default()


def view_camera(vertices: torch.Tensor, size: int, azimuth: float = 35.0, elevation: float = 24.0):
    """A camera (K [1, 3, 3], w2c [1, 4, 4]) looking at the mesh's bounding-box centre from a three-quarter
    view above (canonical frame, Y up), far enough that its bounding sphere fills the image."""
    lo, hi = vertices.min(0).values, vertices.max(0).values
    centre = (lo + hi) / 2
    radius = float((vertices - centre).norm(dim=-1).max())
    dist = radius / math.sin(FOV / 2) * 1.08
    az, el = math.radians(azimuth), math.radians(elevation)
    d = torch.tensor([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    w2c = look_at_w2c((centre + dist * d)[None], centre, up=(0.0, 1.0, 0.0))
    return intrinsics(torch.tensor([FOV]), size, size), w2c


def render_cell(family: str, seed: int, size: int, resolution: int, flat: bool = False) -> np.ndarray:
    """RGB uint8 [size, size, 3]: (family, seed) rendered with its appearance (or flat colours) over GROUND."""
    shape = make_shape(family, seed)
    v, f = shape.mesh(resolution)
    K, w2c = view_camera(v, 2 * size)
    if flat:
        r = render_views(v, f, K, w2c, 2 * size, 2 * size, vertex_colors=shape.vertex_colors(v))[0]
    else:
        r = render_views(v, f, K, w2c, 2 * size, 2 * size, appearance=shape_appearance(shape, v, f))[0]
    rgba = r.rgba.numpy().astype(np.float32)
    a = rgba[..., 3:4] / 255.0
    rgb = rgba[..., :3] * a + GROUND * (1 - a)
    img = Image.fromarray(rgb.round().clip(0, 255).astype(np.uint8))
    return np.asarray(img.resize((size, size), Image.LANCZOS))


def error_cell(size: int, message: str) -> np.ndarray:
    img = Image.new("RGB", (size, size), (150, 40, 40))
    d = ImageDraw.Draw(img)
    font = _font(max(9, size // 12))
    words, lines, line = message.split(), [], ""
    for w in words:
        if d.textlength(line + " " + w, font=font) > size - 8 and line:
            lines.append(line)
            line = w
        else:
            line = (line + " " + w).strip()
    lines.append(line)
    for i, ln in enumerate(lines[: max(1, (size - 8) // (size // 10))]):
        d.text((4, 4 + i * (size // 10)), ln, fill=(255, 235, 235), font=font)
    return np.asarray(img)


def gallery(families: list[str], seeds: list[int], size: int, resolution: int, rows_per_block: int | None,
            flat: bool = False) -> tuple[Image.Image, int]:
    """The grid image and the number of cells that failed."""
    big, small = _font(max(11, size // 8)), _font(max(9, size // 11))
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    label_w = max(int(size * 0.7), 12 + max(int(probe.textlength(fam, font=big)) for fam in families))
    head_h = max(18, size // 6)
    n = len(families)
    if rows_per_block is None:  # blocks side by side, the whole picture about square
        block_w = label_w + len(seeds) * size
        blocks = max(1, round(math.sqrt(n * size / block_w)))
        rows_per_block = math.ceil(n / blocks)
    blocks = math.ceil(n / rows_per_block)
    block_w = label_w + len(seeds) * size
    gap = size // 8
    W = blocks * block_w + (blocks - 1) * gap
    H = head_h + rows_per_block * size
    canvas = Image.new("RGB", (W, H), (245, 245, 242))
    draw = ImageDraw.Draw(canvas)
    failed = 0
    for b in range(blocks):
        x0 = b * (block_w + gap)
        for j, s in enumerate(seeds):
            draw.text((x0 + label_w + j * size + size // 2, head_h // 2), f"seed {s}", fill=(60, 60, 60),
                      font=small, anchor="mm")
    for i, fam in enumerate(families):
        b, row = divmod(i, rows_per_block)
        x0, y0 = b * (block_w + gap), head_h + row * size
        t0 = time.perf_counter()
        for j, s in enumerate(seeds):
            try:
                cell = render_cell(fam, s, size, resolution, flat)
            except Exception as e:  # noqa: BLE001 - a broken family must not hide the others
                failed += 1
                print(f"corpus_gallery: {fam}:{s}: {type(e).__name__}: {e}", file=sys.stderr)
                cell = error_cell(size, f"{type(e).__name__}: {e}")
            canvas.paste(Image.fromarray(cell), (x0 + label_w + j * size, y0))
        draw.text((x0 + 6, y0 + size // 2 - 2), fam, fill=(20, 20, 20), font=big, anchor="lm")
        group = FAMILY_GROUP.get(fam, "")
        if group:
            draw.text((x0 + 6, y0 + size // 2 + size // 7), group, fill=(120, 120, 120), font=small, anchor="lm")
        if row:
            draw.line([(x0, y0), (x0 + block_w - 1, y0)], fill=(215, 215, 212))
        print(f"{fam}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return canvas, failed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", type=Path, default=Path("runs/gallery.png"))
    ap.add_argument("--families", default="", help="comma-separated family names (default: all of CATEGORIES)")
    ap.add_argument("--seeds", default="0,1,2,3", help="comma-separated seeds, one column each")
    ap.add_argument("--size", type=int, default=128, help="cell size in pixels")
    ap.add_argument("--resolution", type=int, default=96, help="marching-cubes resolution of each mesh")
    ap.add_argument("--rows-per-block", type=int, default=None, help="families per column block (default: about square)")
    ap.add_argument("--flat", action="store_true", help="flat part colours instead of the appearance (comparison)")
    a = ap.parse_args()
    families = [s.strip() for s in a.families.split(",") if s.strip()] or list(CATEGORIES)
    unknown = [f for f in families if f not in CATEGORIES]
    if unknown:
        ap.error(f"--families: unknown {', '.join(unknown)}; known: {', '.join(CATEGORIES)}")
    try:
        seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--seeds: expected comma-separated integers, got {a.seeds!r}")
    if not seeds:
        ap.error("--seeds: give at least one seed")
    if a.size < 32:
        ap.error(f"--size: at least 32, got {a.size}")
    if a.rows_per_block is not None and a.rows_per_block < 1:
        ap.error(f"--rows-per-block: at least 1, got {a.rows_per_block}")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    img, failed = gallery(families, seeds, a.size, a.resolution, a.rows_per_block, a.flat)
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(a.out, buf.getvalue())
    print(f"{a.out}: {len(families)} families × {len(seeds)} seeds, {img.width}×{img.height} px, "
          f"{failed} failed, {time.perf_counter() - t0:.0f} s")
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
