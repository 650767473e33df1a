"""Robust image loading: the one place where photos enter rpg.

`list_images` finds the input images; `load_image` decodes one of them with Pillow into 8-bit RGB
plus an optional 8-bit alpha, whatever the file holds: EXIF orientation, grayscale, 16-bit, CMYK, palette
with transparency, gray + alpha. Huge images are downscaled while decoding (JPEG DCT scaling via
`Image.draft`), so a 20000 x 20000 JPEG costs about as much memory as its `max_side` result.

Arrays are NumPy (this is a file boundary). Image sizes are written `(width, height)` where they
come from Pillow and `[H, W]` where they are array shapes.
"""

from __future__ import annotations

import contextlib
import struct
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageFile, UnidentifiedImageError

from rpg_cli.errors import InputError

IMAGE_EXTENSIONS: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
"""File name endings (lower case) that count as images; matched case-insensitively."""

MAX_PIXELS: int = 500_000_000
"""Largest image (width x height, before downscaling) `load_image` accepts; larger are refused."""

MIN_SIDE: int = 2
"""Images with a side shorter than this (0 x 0, 1 x 1, 1 x N) are refused."""

# Modes Pillow can resample directly; everything else is converted before any resize.
_RESAMPLABLE = {"L", "LA", "RGB", "RGBA", "I", "F", "I;16", "I;16L", "I;16B", "I;16N", "CMYK"}


@dataclass(frozen=True)
class LoadedImage:
    """One decoded input image.

    rgb: uint8 `[H, W, 3]`, already EXIF-rotated and downscaled so that max(H, W) <= max_side.
    alpha: uint8 `[H, W]` (255 = opaque), or None when the file has no alpha or it is all 255.
    path: the file it came from.
    original_size: `(width, height)` of the file after EXIF rotation, before downscaling; pixel
        coordinates of `rgb` times `original_size[0] / W` give coordinates in the original image.
    """

    rgb: np.ndarray
    alpha: np.ndarray | None
    path: Path
    original_size: tuple[int, int]

    @property
    def scale(self) -> float:
        """`W / original_width`: 1.0 when not downscaled, < 1 otherwise."""
        return self.rgb.shape[1] / self.original_size[0]


def _is_image_name(p: Path) -> bool:
    return p.suffix.lower() in IMAGE_EXTENSIONS


def list_images(folder_or_files: str | Path | Iterable[str | Path]) -> list[Path]:
    """Image files of a folder (not recursive) or of an explicit list, sorted by name.

    Only names ending in one of `IMAGE_EXTENSIONS` (any case) are kept; other files (and hidden
    files such as `.DS_Store`) are ignored. A missing folder or listed file, or no image at all,
    raises `InputError`.
    """
    if isinstance(folder_or_files, (str, Path)):
        root = Path(folder_or_files)
        if not root.exists():
            raise InputError(f"{root}: no such file or folder")
        if root.is_dir():
            candidates = [p for p in root.iterdir() if p.is_file() and not p.name.startswith(".")]
            where = str(root)
        else:
            candidates, where = [root], str(root)
    else:
        candidates = [Path(p) for p in folder_or_files]
        for p in candidates:
            if not p.is_file():
                raise InputError(f"{p}: no such file")
        where = ", ".join(str(p) for p in candidates) or "(empty list)"
    found = sorted({p for p in candidates if _is_image_name(p)}, key=lambda p: (p.name, str(p)))
    if not found:
        raise InputError(
            f"{where}: no image files found (looked for {' '.join(IMAGE_EXTENSIONS)}, any case)"
        )
    return found


@contextlib.contextmanager
def _pillow_limits(max_pixels: int) -> Iterator[None]:
    """Let Pillow open images up to `max_pixels` (the caller checks the size); strict on truncation."""
    old_max, old_trunc = Image.MAX_IMAGE_PIXELS, ImageFile.LOAD_TRUNCATED_IMAGES
    Image.MAX_IMAGE_PIXELS = max_pixels
    ImageFile.LOAD_TRUNCATED_IMAGES = False
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            yield
    finally:
        Image.MAX_IMAGE_PIXELS, ImageFile.LOAD_TRUNCATED_IMAGES = old_max, old_trunc


def _fit(size: tuple[int, int], max_side: int) -> tuple[int, int]:
    """`(w, h)` scaled down (never up) so that max(w, h) <= max_side, aspect ratio kept."""
    w, h = size
    s = min(1.0, max_side / max(w, h))
    return max(1, round(w * s)), max(1, round(h * s))


def _high_bit_to_8bit(im: Image.Image) -> Image.Image:
    """16-bit / 32-bit integer / float single-channel image -> mode "L", scaled to 0..255."""
    a = np.asarray(im)
    if im.mode.startswith("I;16"):
        a8 = (a.astype(np.float32) / 257.0).round()
    elif im.mode == "I":
        a = a.astype(np.float64)
        top = a.max(initial=0.0)
        # 16-bit PNGs open as "I" in some Pillow builds: values up to 65535.
        div = 1.0 if top <= 255 else (257.0 if top <= 65535 else top / 255.0)
        a8 = (np.clip(a, 0, None) / div).round()
    else:  # "F"
        a = np.nan_to_num(a.astype(np.float64))
        a8 = (a * 255.0).round() if a.max(initial=0.0) <= 1.0 else a
    return Image.fromarray(np.clip(a8, 0, 255).astype(np.uint8), mode="L")


def _to_rgb_alpha(im: Image.Image) -> Image.Image:
    """Any Pillow mode -> "RGB" or "RGBA" (alpha only where the file has transparency)."""
    mode = im.mode
    if mode in ("RGB", "RGBA"):
        if mode == "RGB" and "transparency" in im.info:
            return im.convert("RGBA")
        return im
    if mode in ("P", "PA"):
        has_alpha = mode == "PA" or "transparency" in im.info
        return im.convert("RGBA" if has_alpha else "RGB")
    if mode in ("LA", "La", "RGBa"):
        return im.convert("RGBA")
    if mode.startswith("I") or mode == "F":
        return _high_bit_to_8bit(im).convert("RGB")
    if mode in ("L", "1") and "transparency" in im.info:
        return im.convert("RGBA")
    return im.convert("RGB")  # L, 1, CMYK, YCbCr, LAB, HSV


def load_image(path: str | Path, max_side: int = 4096) -> LoadedImage:
    """Decode one image file: `LoadedImage` (rgb uint8 `[H, W, 3]`, alpha uint8 `[H, W]` | None).

    - EXIF orientation is applied (the transpose of `ImageOps.exif_transpose`, done after
      downscaling).
    - Grayscale, CMYK, YCbCr become RGB; 16-bit gray is scaled (65535 -> 255), not clipped.
    - Palette PNGs with transparency and gray + alpha keep their alpha; an alpha that is 255
      everywhere is dropped (`alpha=None`), a fully transparent one is kept (the segment stage
      reports it).
    - The result is downscaled (area-like Lanczos) so that max(H, W) <= `max_side`. JPEGs are
      reduced while decoding (DCT scaling), so memory stays near the output size; other formats are
      decoded whole first. Images over `MAX_PIXELS` are refused before decoding.

    Raises `InputError` naming the file for: a missing file, a file that is not an image, a
    truncated or corrupt file, an image with a side under `MIN_SIDE` pixels or over `MAX_PIXELS`.
    """
    p = Path(path)
    if max_side < MIN_SIDE:
        raise InputError(f"max_side: must be at least {MIN_SIDE}, got {max_side}")
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        with _pillow_limits(2 * MAX_PIXELS), Image.open(p) as im:
            w, h = im.size
            if w * h > MAX_PIXELS:
                raise InputError(
                    f"{p}: image is {w}x{h} = {w * h / 1e6:.0f} MP, over the limit of "
                    f"{MAX_PIXELS / 1e6:.0f} MP; downscale it first"
                )
            if min(w, h) < MIN_SIDE:
                raise InputError(f"{p}: image is {w}x{h} pixels, too small to use")
            if im.format == "JPEG":
                # DCT scaling: decodes at 1/2, 1/4 or 1/8 while staying >= the requested size.
                im.draft(im.mode, _fit((w, h), max_side))
            im.load()  # decode now so corruption surfaces here, as OSError / SyntaxError
            transpose = _exif_transpose_method(im)
            out: Image.Image = im
            if out.mode not in _RESAMPLABLE:
                out = _to_rgb_alpha(out)
            target = _fit((w, h), max_side)  # from the header size: draft rounds up
            if target != out.size:
                out = out.resize(target, Image.Resampling.LANCZOS, reducing_gap=3.0)
            out = _to_rgb_alpha(out)
            swapped = False
            if transpose is not None:  # rotate the small result, not the full-size decode
                out = out.transpose(transpose)
                swapped = transpose in _SWAPS_AXES
            original_size = (h, w) if swapped else (w, h)
            arr = np.array(out, dtype=np.uint8)
    except InputError:
        raise
    except Image.DecompressionBombError as e:
        raise InputError(
            f"{p}: image is over the limit of {MAX_PIXELS / 1e6:.0f} MP; downscale it first"
        ) from e
    except UnidentifiedImageError as e:
        raise InputError(f"{p}: not a readable image ({_one_line(e)})") from e
    except (OSError, SyntaxError, ValueError, EOFError, IndexError, KeyError, struct.error) as e:
        raise InputError(f"{p}: corrupt or truncated image ({_one_line(e)})") from e
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or min(arr.shape[:2]) < 1:
        raise InputError(f"{p}: decoded to an unusable array of shape {list(arr.shape)}")
    rgb = np.ascontiguousarray(arr[..., :3])
    alpha = np.ascontiguousarray(arr[..., 3]) if arr.shape[2] == 4 else None
    if alpha is not None and alpha.min() == 255:
        alpha = None
    return LoadedImage(rgb=rgb, alpha=alpha, path=p, original_size=original_size)


_EXIF_ORIENTATION = 0x0112
_TRANSPOSE_FOR_ORIENTATION = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}
_SWAPS_AXES = {
    Image.Transpose.TRANSPOSE,
    Image.Transpose.ROTATE_270,
    Image.Transpose.TRANSVERSE,
    Image.Transpose.ROTATE_90,
}


def _exif_transpose_method(im: Image.Image) -> Image.Transpose | None:
    """The transpose `ImageOps.exif_transpose` would apply for the EXIF Orientation tag, or None.

    Read from the opened file so it can be applied after downscaling; an unreadable EXIF block
    counts as "no rotation" rather than failing the load.
    """
    try:
        orientation = im.getexif().get(_EXIF_ORIENTATION, 1)
    except (OSError, SyntaxError, ValueError, KeyError, TypeError, struct.error):
        return None
    return _TRANSPOSE_FOR_ORIENTATION.get(orientation)


def _one_line(e: BaseException) -> str:
    msg = " ".join(str(e).split()) or type(e).__name__
    return msg[:200]
