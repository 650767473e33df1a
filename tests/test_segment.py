"""Tests for rpg_cli.stages.segment_algo: fallback IoU, coverage, user masks, source order."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rpg_cli.errors import InputError
from rpg_cli.io.images import LoadedImage, load_image
from rpg_cli.stages.segment_algo import (
    check_mask_coverage,
    composite_on_white,
    fallback_mask,
    load_user_mask,
    mask_from_alpha,
    segment_image,
)


def shared_dir() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.is_dir() else Path("/work/shared")


DATA = shared_dir() / "data"
SIDE = 192  # inputs are downscaled to this long side to keep the test fast

OBJECTS = [
    DATA / "photos" / "plush.png",
    DATA / "photos" / "seahorse.png",
    DATA / "photos" / "truck.png",
    DATA / "real" / "00a4cff3" / "render_cond" / "003.png",
    DATA / "real" / "1b81d3db" / "render_cond" / "010.png",
    DATA / "real" / "2e47ce1d" / "render_cond" / "018.png",
]


def _background(h: int, w: int, kind: str) -> np.ndarray:
    """float32 [h, w, 3] in 0..255."""
    c0, c1 = np.array([60, 110, 170], np.float32), np.array([150, 70, 60], np.float32)
    if kind == "uniform":
        return np.broadcast_to(c0, (h, w, 3)).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = (0.6 * xx / (w - 1) + 0.4 * yy / (h - 1))[..., None]
    bg = c0 * (1 - t) + c1 * t  # linear gradient, top-left to bottom-right
    if kind == "noise":
        bg = bg + np.random.default_rng(0).normal(0.0, 8.0, bg.shape).astype(np.float32)
    return bg


@functools.lru_cache(maxsize=None)
def _load_small(p: Path) -> LoadedImage:
    return load_image(p, max_side=SIDE)


def _composite(img: LoadedImage, kind: str) -> tuple[np.ndarray, np.ndarray]:
    assert img.alpha is not None
    a = img.alpha.astype(np.float32)[..., None] / 255.0
    bg = _background(*img.alpha.shape, kind)
    rgb = np.clip(img.rgb * a + bg * (1 - a), 0, 255).round().astype(np.uint8)
    return rgb, img.alpha > 127


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.mark.parametrize("kind,min_iou", [("uniform", 0.9), ("gradient", 0.85), ("noise", 0.85)])
def test_fallback_iou(kind: str, min_iou: float) -> None:
    ious = {}
    for p in OBJECTS:
        rgb, gt = _composite(_load_small(p), kind)
        m = fallback_mask(rgb)
        assert m.shape == gt.shape and m.dtype == bool
        ious[p.stem] = _iou(m, gt)
    assert min(ious.values()) >= min_iou, ious


def test_fallback_is_deterministic_and_resolution_independent() -> None:
    rgb, gt = _composite(load_image(OBJECTS[1], max_side=600), "gradient")
    a, b = fallback_mask(rgb), fallback_mask(rgb)
    assert np.array_equal(a, b)
    assert a.shape == (600, 600) and _iou(a, gt) >= 0.85  # worked at 384, upsampled to 600


def test_fallback_rejects_nothing_to_find() -> None:
    flat = np.full((120, 160, 3), 128, np.uint8)
    m = fallback_mask(flat)
    assert m.shape == (120, 160) and m.sum() == 0
    with pytest.raises(InputError, match="flat.png: no foreground"):
        check_mask_coverage(m, "flat.png")


@pytest.mark.parametrize("kind", ["gradient", "noise"])
@pytest.mark.parametrize("box", [(60, 150, 100, 220), (80, 200, 0, 220)])
def test_fallback_box(kind: str, box: tuple[int, int, int, int]) -> None:
    """A flat box, centred or covering a third of the border (bottom + left): the border model
    must ignore the object's border pixels."""
    h, w = 200, 300
    rgb = np.clip(_background(h, w, kind), 0, 255).round().astype(np.uint8)
    gt = np.zeros((h, w), bool)
    y0, y1, x0, x1 = box
    gt[y0:y1, x0:x1] = True
    rgb[gt] = (240, 230, 40)
    m = fallback_mask(rgb)
    assert _iou(m, gt) > 0.97


def test_mask_from_alpha_threshold() -> None:
    alpha = np.array([[0, 127, 128, 255]], np.uint8)
    assert mask_from_alpha(alpha).tolist() == [[False, False, True, True]]
    with pytest.raises(InputError, match="alpha"):
        mask_from_alpha(np.zeros((2, 2, 1), np.uint8))


def test_coverage_limits() -> None:
    m = np.zeros((100, 100), bool)
    m[:50] = True
    assert check_mask_coverage(m, "ok.png") == pytest.approx(0.5)
    m[:] = True
    m[0, :] = False
    with pytest.raises(InputError) as ei:
        check_mask_coverage(m, "big.jpg")
    msg = str(ei.value)
    assert msg.startswith("big.jpg: foreground covers 99.0% of the image (outside 0.5–95%)")
    assert "--masks DIR" in msg
    tiny = np.zeros((100, 100), bool)
    tiny[0, :20] = True  # 0.2 %
    with pytest.raises(InputError, match=r"tiny.png: foreground covers 0.2%"):
        check_mask_coverage(tiny, "tiny.png")


def test_fully_transparent_alpha_reports_no_foreground(tmp_path: Path) -> None:
    p = tmp_path / "clear.png"
    Image.fromarray(np.zeros((32, 32, 4), np.uint8)).save(p)
    mask, source = segment_image(load_image(p))
    assert source == "alpha" and not mask.any()
    with pytest.raises(InputError, match="clear.png: no foreground"):
        check_mask_coverage(mask, p)


def _write_photo(folder: Path, name: str, h: int = 60, w: int = 80) -> Path:
    p = folder / name
    rgb = np.random.default_rng(3).integers(0, 255, (h, w, 3), np.uint8)
    Image.fromarray(rgb).save(p)
    return p


def test_user_masks(tmp_path: Path) -> None:
    (tmp_path / "imgs").mkdir()
    (tmp_path / "masks").mkdir()
    photo = _write_photo(tmp_path / "imgs", "cup.jpg")
    small = np.zeros((30, 40), np.uint8)  # half resolution, white = object
    small[5:20, 10:30] = 255
    Image.fromarray(small).save(tmp_path / "masks" / "cup.png")
    m = load_user_mask(tmp_path / "masks", photo, (60, 80))
    expect = np.zeros((60, 80), bool)
    expect[10:40, 20:60] = True
    assert m.shape == (60, 80) and np.array_equal(m, expect)  # nearest-neighbour upscaling

    mask, source = segment_image(load_image(photo), masks_dir=tmp_path / "masks")
    assert source == "user" and np.array_equal(mask, expect)

    # An RGBA mask uses its alpha; a JPEG mask its luminance.
    rgba = np.zeros((60, 80, 4), np.uint8)
    rgba[..., :3] = 255
    rgba[:30, :, 3] = 255
    photo2 = _write_photo(tmp_path / "imgs", "pot.png")
    Image.fromarray(rgba).save(tmp_path / "masks" / "pot.png")
    m2 = load_user_mask(tmp_path / "masks", photo2, (60, 80))
    assert m2[:30].all() and not m2[30:].any()
    lum = np.zeros((60, 80), np.uint8)
    lum[:, 40:] = 250
    photo3 = _write_photo(tmp_path / "imgs", "jar.png")
    Image.fromarray(lum).save(tmp_path / "masks" / "jar.JPG", quality=95)
    m3 = load_user_mask(tmp_path / "masks", photo3, (60, 80))
    assert m3[:, 44:].all() and not m3[:, :36].any()


def test_user_mask_errors(tmp_path: Path) -> None:
    (tmp_path / "masks").mkdir()
    photo = _write_photo(tmp_path, "vase.jpg")
    with pytest.raises(InputError, match=r"masks.vase\.png: no mask for image vase\.jpg"):
        load_user_mask(tmp_path / "masks", photo, (60, 80))
    with pytest.raises(InputError, match="nomasks"):
        segment_image(load_image(photo), masks_dir=tmp_path / "nomasks")
    Image.fromarray(np.zeros((80, 60), np.uint8)).save(tmp_path / "masks" / "vase.png")
    with pytest.raises(InputError, match="different aspect ratio"):
        load_user_mask(tmp_path / "masks", photo, (60, 80))


def test_segment_order_user_masks_then_alpha(tmp_path: Path) -> None:
    img = _load_small(DATA / "photos" / "seahorse.png")
    mask, source = segment_image(img)
    assert source == "alpha" and np.array_equal(mask, img.alpha > 127)
    (tmp_path / "masks").mkdir()
    user = np.zeros((SIDE, SIDE), np.uint8)
    user[: SIDE // 2] = 255
    Image.fromarray(user).save(tmp_path / "masks" / "seahorse.png")
    mask, source = segment_image(img, masks_dir=tmp_path / "masks")  # an explicit --masks wins
    assert source == "user" and np.array_equal(mask, user > 127)
    rgb, gt = _composite(img, "uniform")
    no_alpha = LoadedImage(rgb=rgb, alpha=None, path=img.path, original_size=img.original_size)
    mask, source = segment_image(no_alpha)
    assert source == "fallback" and _iou(mask, gt) > 0.9
    cov = check_mask_coverage(mask, img.path)
    assert abs(cov - gt.mean()) < 0.03


def test_composite_on_white() -> None:
    rgb = np.array([[[255, 0, 0], [0, 0, 0], [100, 100, 100]]], np.uint8)
    alpha = np.array([[255, 0, 128]], np.uint8)
    out = composite_on_white(rgb, alpha)
    assert out.dtype == np.float32 and out.shape == (1, 3, 3)
    np.testing.assert_allclose(out[0, 0], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(out[0, 1], [1, 1, 1], atol=1e-6)
    a = 128 / 255
    np.testing.assert_allclose(out[0, 2], 100 / 255 * a + 1 - a, atol=1e-6)
    hard = composite_on_white(rgb, alpha > 127)
    np.testing.assert_allclose(hard[0, 2], [100 / 255] * 3, atol=1e-6)
    with pytest.raises(InputError):
        composite_on_white(rgb, np.ones((2, 3), bool))


def test_find_user_mask_prefers_png(tmp_path: Path) -> None:
    from rpg_cli.stages.segment_algo import find_user_mask

    assert find_user_mask(tmp_path / "none", "a.jpg") is None
    for name in ["a.jpg", "a.PNG", "a.txt", "b.png"]:
        (tmp_path / name).write_bytes(b"x")
    assert find_user_mask(tmp_path, "/photos/a.jpg") == tmp_path / "a.PNG"
    assert find_user_mask(tmp_path, "c.jpg") is None
