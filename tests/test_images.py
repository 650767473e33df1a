"""Tests for rpg_cli.io.images: listing, robust decoding, bad-input errors, huge images."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rpg_cli.errors import InputError
from rpg_cli.io.images import LoadedImage, list_images, load_image


def shared_dir() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.is_dir() else Path("/work/shared")


PHOTOS = shared_dir() / "data" / "photos"


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_header_only(path: Path, w: int, h: int) -> None:
    """A PNG with a valid IHDR of size w x h and one tiny (wrong-sized) IDAT."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    body = _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\0" * 16))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + body + _png_chunk(b"IEND", b""))


def _bits_to_bytes(bits: str) -> bytes:
    bits += "1" * (-len(bits) % 8)  # pad with 1-bits, as the JPEG standard asks
    arr = np.frombuffer(bits.encode(), np.uint8) - ord("0")
    return np.packbits(arr).tobytes().replace(b"\xff", b"\xff\x00")  # byte stuffing


def _huge_gray_jpeg(path: Path, side: int = 20000) -> None:
    """Write a side x side grayscale baseline JPEG directly: left half 64, right half 192.

    Every 8x8 block is DC-only (one Huffman-coded DC difference + EOB), so the file is a few MB and
    is written without ever holding the image in memory. Quantisation 8 everywhere makes a DC
    value d decode to pixel 128 + d.
    """
    assert side % 16 == 0
    nb = side // 8
    # DC table: categories 0, 7, 8 with codes 00, 01, 10; AC table: EOB only, code 0.
    dc_code = {0: "00", 7: "01", 8: "10"}

    def dc(diff: int) -> str:
        if diff == 0:
            return dc_code[0]
        k = abs(diff).bit_length()
        extra = diff if diff > 0 else diff + (1 << k) - 1
        return dc_code[k] + format(extra, f"0{k}b")

    def row(first_diff: int) -> str:
        flat = (dc(0) + "0") * (nb // 2 - 1)
        return dc(first_diff) + "0" + flat + dc(128) + "0" + flat

    bits = row(-64) + row(-128) * (nb - 1)
    dqt = b"\xff\xdb" + struct.pack(">H", 67) + b"\x00" + bytes([8] * 64)
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, side, side, 1) + bytes([1, 0x11, 0])
    dc_counts = bytes([0, 3] + [0] * 14)
    ac_counts = bytes([1] + [0] * 15)
    dht = (
        b"\xff\xc4" + struct.pack(">H", 2 + 1 + 16 + 3) + b"\x00" + dc_counts + bytes([0, 7, 8])
        + b"\xff\xc4" + struct.pack(">H", 2 + 1 + 16 + 1) + b"\x10" + ac_counts + bytes([0])
    )
    sos = b"\xff\xda" + struct.pack(">HB", 8, 1) + bytes([1, 0x00, 0, 63, 0])
    path.write_bytes(b"\xff\xd8" + dqt + sof + dht + sos + _bits_to_bytes(bits) + b"\xff\xd9")


# ------------------------------------------------------------------------------------------------
# list_images


def test_list_images_filters_and_sorts(tmp_path: Path) -> None:
    for name in ["b.JPG", "a.png", "c.txt", "d.Tiff", "e.webp", ".hidden.png", "f.bmp", "g.jpeg"]:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub.png").mkdir()
    names = [p.name for p in list_images(tmp_path)]
    assert names == ["a.png", "b.JPG", "d.Tiff", "e.webp", "f.bmp", "g.jpeg"]
    files = list_images([tmp_path / "g.jpeg", tmp_path / "c.txt", tmp_path / "a.png"])
    assert [p.name for p in files] == ["a.png", "g.jpeg"]


def test_list_images_empty_and_missing(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(InputError, match=r"no image files found \(looked for .*\.png"):
        list_images(tmp_path)
    with pytest.raises(InputError, match="nope"):
        list_images(tmp_path / "nope")
    with pytest.raises(InputError, match="missing.png"):
        list_images([tmp_path / "missing.png"])


# ------------------------------------------------------------------------------------------------
# bad input -> InputError naming the file


def _bad_files(tmp: Path) -> dict[str, Path]:
    out = {}
    p = tmp / "text.png"
    p.write_text("this is not an image\n")
    out["text"] = p
    good = tmp / "good.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)).save(good)
    data = good.read_bytes()
    p = tmp / "truncated.png"
    p.write_bytes(data[: len(data) // 2])
    out["truncated png"] = p
    p = tmp / "corrupt.png"
    bad = bytearray(data)
    idat = data.index(b"IDAT")
    bad[idat + 20 : idat + 60] = b"\x00" * 40  # garbage inside the compressed stream
    p.write_bytes(bytes(bad))
    out["corrupt png"] = p
    goodj = tmp / "good.jpg"
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (64, 64, 3), np.uint8)).save(goodj)
    data = goodj.read_bytes()
    p = tmp / "truncated.jpg"
    p.write_bytes(data[: len(data) // 3])
    out["truncated jpg"] = p
    p = tmp / "zero.png"
    _png_header_only(p, 0, 0)
    out["0x0"] = p
    p = tmp / "one.png"
    Image.new("RGB", (1, 1), (10, 20, 30)).save(p)
    out["1x1"] = p
    p = tmp / "bomb.png"
    _png_header_only(p, 30000, 30000)  # 900 MP: refused before decoding
    out["over limit"] = p
    p = tmp / "empty.jpg"
    p.write_bytes(b"")
    out["empty file"] = p
    return out


@pytest.mark.parametrize(
    "case",
    ["text", "truncated png", "corrupt png", "truncated jpg", "0x0", "1x1", "over limit",
     "empty file"],
)
def test_bad_files_raise_input_error(tmp_path: Path, case: str) -> None:
    p = _bad_files(tmp_path)[case]
    with pytest.raises(InputError) as ei:
        load_image(p)
    msg = str(ei.value)
    assert p.name in msg and "\n" not in msg
    if case == "over limit":
        assert "MP" in msg


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="ghost.jpg"):
        load_image(tmp_path / "ghost.jpg")


# ------------------------------------------------------------------------------------------------
# must-work cases


def test_mixed_sizes_and_downscale(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    Image.fromarray(rng.integers(0, 255, (30, 50, 3), np.uint8)).save(tmp_path / "a.png")
    Image.fromarray(rng.integers(0, 255, (300, 200, 3), np.uint8)).save(tmp_path / "b.jpg")
    imgs = [load_image(p) for p in list_images(tmp_path)]
    assert [i.rgb.shape for i in imgs] == [(30, 50, 3), (300, 200, 3)]
    assert all(i.rgb.dtype == np.uint8 and i.alpha is None for i in imgs)
    assert imgs[1].original_size == (200, 300)
    small = load_image(tmp_path / "b.jpg", max_side=100)
    assert small.rgb.shape == (100, 67, 3) and small.original_size == (200, 300)
    assert small.scale == pytest.approx(67 / 200)


def test_grayscale_and_16bit(tmp_path: Path) -> None:
    g8 = np.tile(np.arange(0, 256, 4, dtype=np.uint8), (20, 1))
    Image.fromarray(g8, mode="L").save(tmp_path / "g.png")
    img = load_image(tmp_path / "g.png")
    assert img.rgb.shape == (20, 64, 3)
    assert np.array_equal(img.rgb[..., 0], g8) and np.array_equal(img.rgb[..., 2], g8)
    g16 = np.tile(np.linspace(0, 65535, 64).astype(np.uint16), (20, 1))
    Image.fromarray(g16).save(tmp_path / "g16.png")
    assert Image.open(tmp_path / "g16.png").mode.startswith("I")
    img = load_image(tmp_path / "g16.png")
    expect = np.round(g16 / 257.0).astype(np.uint8)
    assert np.abs(img.rgb[..., 1].astype(int) - expect).max() <= 1  # scaled, not clipped at 255
    assert img.rgb.max() == 255 and img.rgb.min() == 0 and img.rgb[0, 32, 0] > 100


def test_cmyk_jpeg(tmp_path: Path) -> None:
    cmyk = np.zeros((16, 32, 4), np.uint8)
    cmyk[:, :16, 0] = 255  # pure cyan on the left, white (no ink) on the right
    Image.fromarray(cmyk, mode="CMYK").save(tmp_path / "c.jpg", quality=95)
    img = load_image(tmp_path / "c.jpg")
    assert img.rgb.shape == (16, 32, 3)
    left, right = img.rgb[4:12, 2:12].mean((0, 1)), img.rgb[4:12, 20:30].mean((0, 1))
    assert left[0] < 40 and left[1] > 215 and left[2] > 215
    assert right.min() > 215


def test_exif_rotation_applied(tmp_path: Path) -> None:
    a = np.zeros((20, 40, 3), np.uint8)
    a[:, :20] = (255, 0, 0)  # stored: red left half, blue right half
    a[:, 20:] = (0, 0, 255)
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    im.save(tmp_path / "rot.jpg", exif=exif.tobytes(), quality=95)
    img = load_image(tmp_path / "rot.jpg")
    assert img.rgb.shape == (40, 20, 3) and img.original_size == (20, 40)
    top, bottom = img.rgb[3:17].mean((0, 1)), img.rgb[23:37].mean((0, 1))
    assert top[0] > 200 and top[2] < 60  # the stored left half is now on top
    assert bottom[2] > 200 and bottom[0] < 60
    small = load_image(tmp_path / "rot.jpg", max_side=10)
    assert small.rgb.shape == (10, 5, 3)


def test_palette_png_with_transparency() -> None:
    p = PHOTOS / "plush.png"
    assert Image.open(p).mode == "P"
    img = load_image(p)
    assert isinstance(img, LoadedImage) and img.path == p
    assert img.rgb.shape == (800, 800, 3)
    assert img.alpha is not None and img.alpha.shape == (800, 800)
    ref = np.array(Image.open(p).convert("RGBA"))
    assert np.array_equal(img.alpha, ref[..., 3])
    assert 0.2 < (img.alpha > 127).mean() < 0.5
    assert img.alpha[0, 0] == 0 and img.alpha[400, 400] == 255


def test_alpha_kept_only_when_real(tmp_path: Path) -> None:
    rgba = np.full((8, 8, 4), 200, np.uint8)
    rgba[..., 3] = 255
    Image.fromarray(rgba).save(tmp_path / "opaque.png")
    assert load_image(tmp_path / "opaque.png").alpha is None
    la = np.zeros((8, 8, 2), np.uint8)
    la[..., 0] = 90
    la[2:6, 2:6, 1] = 255
    Image.fromarray(la, mode="LA").save(tmp_path / "la.png")
    img = load_image(tmp_path / "la.png")
    assert img.alpha is not None and int(img.alpha.sum()) == 16 * 255
    assert np.all(img.rgb[3, 3] == 90)
    clear = np.zeros((8, 8, 4), np.uint8)
    Image.fromarray(clear).save(tmp_path / "clear.png")
    img = load_image(tmp_path / "clear.png")
    assert img.alpha is not None and img.alpha.max() == 0  # kept: the segment stage reports it


def test_huge_jpeg_is_downscaled_with_bounded_memory(tmp_path: Path) -> None:
    p = tmp_path / "huge.jpg"
    _huge_gray_jpeg(p, 20000)
    code = (
        "import json, resource, sys\n"
        "from rpg_cli.io.images import load_image\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "img = load_image(sys.argv[1], max_side=1024)\n"
        "print(json.dumps({'shape': img.rgb.shape, 'size': img.original_size, "
        "'left': int(img.rgb[512, 100, 0]), 'right': int(img.rgb[512, 900, 0]), "
        "'rss_kb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True,
                       timeout=60, check=True)
    out = json.loads(r.stdout)
    assert out["shape"] == [1024, 1024, 3] and out["size"] == [20000, 20000]
    assert abs(out["left"] - 64) <= 2 and abs(out["right"] - 192) <= 2
    # Extra peak memory of the load: a full decode would add 400 MB (gray) or 1.2 GB (RGB); DCT
    # scaling decodes 2500 x 2500 instead.
    assert out["rss_kb"] < 120 * 1024, out
