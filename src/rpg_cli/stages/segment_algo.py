"""Foreground masks for the segment stage: alpha, user masks, and an offline classical fallback.

Pure functions on NumPy images (this stage sits at the image-file boundary and uses OpenCV):
rgb uint8 `[H, W, 3]`, alpha uint8 `[H, W]` (255 = opaque), masks bool `[H, W]` (True = object).
`segment_image` picks the source in the order alpha -> user mask -> fallback. The fallback never
downloads anything: it models the background from the image border (a low-order polynomial per
channel, so gradients are fine), thresholds the colour distance to it (Otsu, floored by the border
noise), refines with GrabCut, keeps the largest connected component and fills its small holes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.io.images import IMAGE_EXTENSIONS, LoadedImage, load_image

MaskSource = Literal["alpha", "user", "fallback"]

WORK_SIDE = 384
"""Long side (pixels) the fallback segmentation works at; the mask is upsampled afterwards."""


def mask_from_alpha(alpha: np.ndarray) -> np.ndarray:
    """alpha uint8 `[H, W]` -> bool `[H, W]`, True where alpha > 127."""
    check_shape(alpha, "[H, W]", "alpha")
    return np.asarray(alpha) > 127


def _mask_candidates(masks_dir: Path, stem: str) -> list[Path]:
    """Files in `masks_dir` named `stem` + an image extension, best first ([] if no such folder)."""
    if not Path(masks_dir).is_dir():
        return []
    found = [p for p in Path(masks_dir).iterdir() if p.is_file() and p.stem == stem]
    found = [p for p in found if p.suffix.lower() in IMAGE_EXTENSIONS]
    # Deterministic choice when several exist: PNG first, then by extension order, then name.
    order = {ext: i for i, ext in enumerate(IMAGE_EXTENSIONS)}
    return sorted(found, key=lambda p: (order[p.suffix.lower()], p.name))


def find_user_mask(masks_dir: str | Path, image_path: str | Path) -> Path | None:
    """The mask file `load_user_mask` would read for `image_path`, or None when there is none.

    Same stem as the image, any image extension (any case); with several, `.png` first, then the
    order of `IMAGE_EXTENSIONS`. A missing folder gives None (`load_user_mask` raises for it).
    """
    cands = _mask_candidates(Path(masks_dir), Path(image_path).stem)
    return cands[0] if cands else None


def load_user_mask(
    masks_dir: str | Path, image_path: str | Path, size: tuple[int, int]
) -> np.ndarray:
    """The user's mask for `image_path`: bool `[H, W]` with `(H, W) = size`.

    The mask is the file in `masks_dir` with the same stem as the image and any image extension
    (`photo.jpg` -> `masks/photo.png`). A mask with a real alpha channel uses alpha > 127; otherwise
    its luminance > 127 (white = object). It is resized to `size` nearest-neighbour, after EXIF
    rotation. Raises `InputError` when the folder or the file is missing, or when the mask's aspect
    ratio differs from the image's by more than 3% (a rotated or wrong mask).
    """
    mdir, img = Path(masks_dir), Path(image_path)
    h, w = (int(s) for s in size)
    if not mdir.is_dir():
        raise InputError(f"{mdir}: masks folder not found")
    found = find_user_mask(mdir, img)
    if found is None:
        raise InputError(
            f"{mdir / (img.stem + '.png')}: no mask for image {img.name} (expected a file named "
            f"{img.stem} with an image extension in {mdir})"
        )
    loaded = load_image(found, max_side=max(h, w, 2))
    if loaded.alpha is not None:
        m = loaded.alpha > 127
    else:
        gray = cv2.cvtColor(loaded.rgb, cv2.COLOR_RGB2GRAY)
        m = gray > 127
    mh, mw = m.shape
    if abs((mw / mh) / (w / h) - 1.0) > 0.03:
        raise InputError(
            f"{found}: mask is {mw}x{mh} but image {img.name} is {w}x{h} "
            "(different aspect ratio)"
        )
    if (mh, mw) != (h, w):
        m = cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return m


# ----------------------------------------------------------------------------------------------
# Fallback: border background model + Otsu + GrabCut


def _poly_features(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Quadratic 2-D polynomial features `[N, 6]` of normalised coordinates in [-1, 1]."""
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)


def _background_model(lab: np.ndarray, band: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Fit the background from the border band of lab float32 `[h, w, 3]`.

    Returns (bg `[h, w, 3]` predicted background colour, border bool `[h, w]`, noise: a robust
    scale of the per-pixel colour distance of border pixels to the fit). The fit is a per-channel
    quadratic polynomial in (x, y), refitted on the border pixels within 3 robust sigmas of it, so
    an object touching part of the border does not pull the model.
    """
    h, w = lab.shape[:2]
    border = np.zeros((h, w), bool)
    border[:band], border[-band:], border[:, :band], border[:, -band:] = True, True, True, True
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xn, yn = xx / max(w - 1, 1) * 2 - 1, yy / max(h - 1, 1) * 2 - 1
    feats_all = _poly_features(xn.ravel(), yn.ravel())
    bi = np.flatnonzero(border.ravel())
    feats, cols = feats_all[bi], lab.reshape(-1, 3)[bi]
    # Start from the half of the border nearest the median colour, then refit on the inliers of
    # the current fit (residual under 3 robust sigmas): object pixels on the border never enter,
    # however much of the border they cover (up to about half).
    dist = np.linalg.norm(cols - np.median(cols, axis=0), axis=1)
    keep = dist <= np.quantile(dist, 0.5)
    for _ in range(4):
        coef, *_ = np.linalg.lstsq(feats[keep], cols[keep], rcond=None)
        dist = np.linalg.norm(cols - feats @ coef, axis=1)
        sigma = 1.4826 * float(np.median(dist[keep])) + 0.25
        keep = dist <= 3.0 * sigma
    bg = (feats_all @ coef).reshape(h, w, 3).astype(np.float32)
    inl = dist[keep]
    noise = float(np.median(inl) + 1.4826 * np.median(np.abs(inl - np.median(inl))))
    return bg, border, noise


def _otsu(values: np.ndarray) -> float:
    """Otsu threshold of float values (256-bin histogram over [0, max])."""
    top = float(values.max())
    if top <= 0:
        return 0.0
    v8 = np.clip(values / top * 255.0, 0, 255).astype(np.uint8)
    t, _ = cv2.threshold(v8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return float(t) / 255.0 * top


def _largest_component(m: np.ndarray) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    if n <= 1:
        return m
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == k


def _fill_holes(m: np.ndarray, dist: np.ndarray, thr: float, max_frac: float = 0.05) -> np.ndarray:
    """Fill background regions enclosed by `m`, unless they are large AND look like background.

    A hole smaller than `max_frac` of the object's area is filled; a larger one only when its mean
    colour distance to the background model exceeds `thr` (object, not a see-through gap).
    """
    inv = (~m).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    h, w = m.shape
    out = m.copy()
    area = max(int(m.sum()), 1)
    for k in range(1, n):
        x, y, bw, bh, a = stats[k]
        if x == 0 or y == 0 or x + bw == w or y + bh == h:
            continue  # touches the border: outside, not a hole
        region = labels == k
        if a < max_frac * area or float(dist[region].mean()) > thr:
            out |= region
    return out


def fallback_mask(
    rgb: np.ndarray, iterations: int = 4, work_side: int = WORK_SIDE, seed: int = 0
) -> np.ndarray:
    """Classical offline foreground mask: rgb uint8 `[H, W, 3]` -> bool `[H, W]`.

    Assumes the object is roughly centred on a background that is smooth at the image border
    (uniform, a gradient, mild noise). Steps at `work_side` long side: Lab colour, quadratic
    background fit on the border band, colour distance, Otsu threshold clamped to 3-6x the border
    noise (at least 2.5 and at most 8 Lab units on a noiseless background), GrabCut (`iterations`, initialised with sure/probable fg/bg from the distance), largest
    connected component, hole filling; the mask is upsampled smoothly to `[H, W]`. Deterministic:
    OpenCV's RNG (GrabCut's k-means initialisation) is reseeded with `seed` before each call.
    """
    check_shape(rgb, "[H, W, 3]", "rgb")
    if rgb.dtype != np.uint8:
        raise InputError(f"rgb: expected uint8 pixels, got {rgb.dtype}")
    H, W = rgb.shape[:2]
    s = min(1.0, work_side / max(H, W))
    w, h = max(16, round(W * s)), max(16, round(H * s))
    small = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA) if (w, h) != (W, H) else rgb
    small = np.ascontiguousarray(small)
    smooth = cv2.GaussianBlur(small, (0, 0), 1.0)
    lab = cv2.cvtColor(smooth.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    band = max(2, round(0.02 * max(h, w)))
    bg, border, noise = _background_model(lab, band)
    dist = np.linalg.norm(lab - bg, axis=2)
    inner = dist[~border]
    # Otsu splits object from background, but on a high-contrast object it lands far above the
    # background's spread and cuts low-contrast parts; so clamp it to a band set by the noise.
    lo, hi = max(3.0 * noise, 2.5), max(6.0 * noise, 8.0)
    thr = float(np.clip(_otsu(inner), lo, hi)) if inner.size else lo

    fg0 = dist > thr
    fg0 = cv2.morphologyEx(fg0.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    if fg0.sum() < 16:  # nothing stands out: return the (empty or tiny) threshold mask
        return _upsample(fg0, (H, W))
    core = cv2.erode(_largest_component(fg0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0

    # GrabCut labels: sure bg = border band and pixels near the bg colour away from the object,
    # probable fg = above threshold, sure fg = the eroded main blob where clearly off-background.
    kernel = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    near_obj = cv2.dilate(fg0.astype(np.uint8), kernel) > 0
    gc = np.full((h, w), cv2.GC_PR_BGD, np.uint8)
    gc[fg0] = cv2.GC_PR_FGD
    gc[core & (dist > 1.5 * thr)] = cv2.GC_FGD
    gc[(dist < 0.5 * thr) & ~near_obj] = cv2.GC_BGD
    gc[border & ~fg0] = cv2.GC_BGD
    # GrabCut only inside the object's neighbourhood (the rest is sure background anyway).
    ys, xs = np.nonzero(near_obj)
    pad = 3 * band
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
    roi = gc[y0:y1, x0:x1].copy()
    m = fg0
    if (roi == cv2.GC_BGD).any() and ((roi == cv2.GC_FGD) | (roi == cv2.GC_PR_FGD)).any():
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        try:
            crop = np.ascontiguousarray(small[y0:y1, x0:x1])
            cv2.setRNGSeed(seed)
            cv2.grabCut(crop, roi, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
            m = np.zeros((h, w), bool)
            m[y0:y1, x0:x1] = (roi == cv2.GC_FGD) | (roi == cv2.GC_PR_FGD)
        except cv2.error:
            pass  # degenerate colour model: keep the threshold mask
    m = _largest_component(m)
    m = _fill_holes(m, dist, thr)
    return _upsample(m, (H, W))


def _upsample(m: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """bool `[h, w]` -> bool `[H, W]` via a lightly blurred bilinear resize thresholded at 0.5."""
    H, W = size
    if m.shape == (H, W):
        return m
    f = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 0.7)
    return cv2.resize(f, (W, H), interpolation=cv2.INTER_LINEAR) > 0.5


# ----------------------------------------------------------------------------------------------
# Choosing the source, checking, compositing


def segment_image(
    img: LoadedImage, masks_dir: str | Path | None = None
) -> tuple[np.ndarray, MaskSource]:
    """Foreground mask bool `[H, W]` of `img` and where it came from.

    Order: the user's mask in `masks_dir` when given (an explicit `--masks` wins; a missing file
    raises `InputError`) -> the image's own alpha (if it has one that is not all 255) -> `fallback_mask`.
    """
    h, w = img.rgb.shape[:2]
    if masks_dir is not None:
        return load_user_mask(masks_dir, img.path, (h, w)), "user"
    if img.alpha is not None:
        return mask_from_alpha(img.alpha), "alpha"
    return fallback_mask(img.rgb), "fallback"


def check_mask_coverage(
    mask: np.ndarray, path: str | Path, lo: float = 0.005, hi: float = 0.95
) -> float:
    """Raise `InputError` unless lo <= mask.mean() <= hi; returns the coverage fraction.

    mask: bool `[H, W]`. An empty mask (e.g. a fully transparent alpha) reports "no foreground".
    """
    check_shape(mask, "[H, W]", "mask")
    cov = float(np.asarray(mask, bool).mean())
    if cov == 0.0:
        raise InputError(
            f"{path}: no foreground (the mask or alpha channel is empty / fully transparent); "
            "pass --masks DIR"
        )
    if not lo <= cov <= hi:
        raise InputError(
            f"{path}: foreground covers {100 * cov:.1f}% of the image (outside "
            f"{100 * lo:g}–{100 * hi:g}%); the segmentation probably failed — pass --masks DIR"
        )
    return cov


def composite_on_white(rgb: np.ndarray, mask_or_alpha: np.ndarray) -> np.ndarray:
    """rgb uint8 `[H, W, 3]` over white -> float32 `[H, W, 3]` in [0, 1].

    `mask_or_alpha`: bool `[H, W]` (hard) or uint8 alpha `[H, W]` (soft, 255 = opaque) or a float
    `[H, W]` in [0, 1]. out = rgb/255 · a + (1 − a).
    """
    check_shape(rgb, "[H, W, 3]", "rgb")
    check_shape(mask_or_alpha, f"[{rgb.shape[0]}, {rgb.shape[1]}]", "mask_or_alpha")
    m = np.asarray(mask_or_alpha)
    if m.dtype == bool:
        a = m.astype(np.float32)
    elif m.dtype == np.uint8:
        a = m.astype(np.float32) / 255.0
    else:
        a = np.clip(m.astype(np.float32), 0.0, 1.0)
    a = a[..., None]
    return (rgb.astype(np.float32) / 255.0 * a + (1.0 - a)).astype(np.float32)
