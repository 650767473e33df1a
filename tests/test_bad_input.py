"""Bad input: every case exits with code 2 and one line naming the file or flag, no traceback, and
writes nothing to the output path. The cases marked "must work" (huge, mixed sizes, grayscale,
16-bit, CMYK, EXIF-rotated) run instead.

All cases run in-process through typer's CliRunner (no torch import per case).
"""

from __future__ import annotations

import io
import json
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from rpg_cli.cli.app import app

from conftest import REAL

OBJ = REAL / "1b81d3db" / "render_cond"
runner = CliRunner()


# -- helpers -------------------------------------------------------------------------------------------
def run_cli(args) -> "object":
    return runner.invoke(app, [str(a) for a in args])


def assert_refused(res, *names: str, out: Path | None = None) -> str:
    """Exit 2, exactly one `error:` line mentioning each of `names`, no traceback, no output file."""
    text = res.output
    assert res.exit_code == 2, f"exit {res.exit_code}: {text}"
    assert "Traceback" not in text, text
    lines = [ln for ln in text.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1, text
    for n in names:
        assert n in errors[0], f"{n!r} not in {errors[0]!r}"
    if out is not None:
        assert not out.exists(), f"{out} was written"
    return errors[0]


def rgba_view(i: int = 9) -> Image.Image:
    return Image.open(OBJ / f"{i:03d}.png").convert("RGBA")


def on_white(im: Image.Image) -> Image.Image:
    bg = Image.new("RGBA", im.size, (255, 255, 255, 255))
    return Image.alpha_composite(bg, im).convert("RGB")


def png_bytes(im: Image.Image) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return buf.getvalue()


def jpeg_bytes(im: Image.Image, **kw) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=90, **kw)
    return buf.getvalue()


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares `width` x `height` (Pillow cannot write a 0 x 0 image)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


def huge_jpeg(side: int = 20000, obj: tuple[float, float] = (0.3, 0.7)) -> bytes:
    """A `side` x `side` grayscale baseline JPEG (a dark square on white) written directly: every 8x8
    block is flat (DC only), one restart interval per block row, so only two distinct rows of entropy
    data exist and the file is ~2 MB while a decoder sees 400 MP."""
    nb = side // 8
    q0 = 8  # DC quantiser: quantised DC of a flat block of value v is v - 128
    white, dark = 127, 40 - 128
    dc_bits = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0]  # JPEG Annex K.3 luminance DC table
    dc_codes = ["00", "010", "011", "100", "101", "110", "1110", "11110", "111110", "1111110", "11111110", "111111110"]

    def dc(diff: int) -> str:
        cat = abs(diff).bit_length()
        extra = "" if cat == 0 else format(diff if diff > 0 else diff + (1 << cat) - 1, f"0{cat}b")
        return dc_codes[cat] + extra + "0"  # + AC table's only code: EOB = "0"

    def row(x0: int | None, x1: int | None) -> bytes:
        if x0 is None:
            bits = dc(white) + dc(0) * (nb - 1)
        else:
            bits = dc(white) + dc(0) * (x0 - 1) + dc(dark - white) + dc(0) * (x1 - x0 - 1) + dc(white - dark) + dc(0) * (nb - x1 - 1)
        bits += "1" * (-len(bits) % 8)
        return int(bits, 2).to_bytes(len(bits) // 8, "big").replace(b"\xff", b"\xff\x00")

    lo, hi = int(obj[0] * nb), int(obj[1] * nb)
    bg_row, obj_row = row(None, None), row(lo, hi)
    seg = lambda marker, payload: marker + struct.pack(">H", len(payload) + 2) + payload
    head = b"\xff\xd8"
    head += seg(b"\xff\xdb", bytes([0]) + bytes([q0] * 64))
    head += seg(b"\xff\xc0", struct.pack(">BHHB", 8, side, side, 1) + bytes([1, 0x11, 0]))
    head += seg(b"\xff\xc4", bytes([0x00]) + bytes(dc_bits) + bytes(range(12)))
    head += seg(b"\xff\xc4", bytes([0x10]) + bytes([1] + [0] * 15) + bytes([0]))
    head += seg(b"\xff\xdd", struct.pack(">H", nb))
    head += seg(b"\xff\xda", bytes([1, 1, 0x00, 0, 63, 0]))
    body = bytearray()
    for r in range(nb):
        if r:
            body += bytes([0xFF, 0xD0 + (r - 1) % 8])
        body += obj_row if lo <= r < hi else bg_row
    return head + bytes(body) + b"\xff\xd9"


@pytest.fixture(scope="module")
def models(random_models):
    return random_models


def recon_args(models, images, out: Path, *extra) -> list:
    shape, recon = models
    return [
        "reconstruct", *([images] if not isinstance(images, list) else images), "-o", out,
        "--steps", "1", "--octree-resolution", "32", "--device", "cpu",
        "--weights", shape, "--recon-weights", recon, "-q", *extra,
    ]


def folder_with(tmp_path: Path, files: dict[str, bytes], good: int = 1) -> Path:
    """A folder holding `good` valid views (009, 018, ...) plus `files` (name → bytes)."""
    d = tmp_path / "imgs"
    d.mkdir(exist_ok=True)
    for i in (9, 18, 19, 20)[:good]:
        shutil.copy(OBJ / f"{i:03d}.png", d / f"a{i:03d}.png")
    for name, data in files.items():
        (d / name).write_bytes(data)
    return d


# -- images: each refused, naming the file -------------------------------------------------------------
def _truncated_png() -> bytes:
    b = png_bytes(rgba_view())
    return b[: len(b) // 2]


def _corrupt_png() -> bytes:
    b = bytearray(png_bytes(rgba_view()))
    mid = len(b) // 2
    b[mid : mid + 64] = bytes(64)
    return bytes(b)


def _truncated_jpeg() -> bytes:
    b = jpeg_bytes(on_white(rgba_view()))
    return b[: len(b) // 3]


def _corrupt_jpeg() -> bytes:
    b = jpeg_bytes(on_white(rgba_view()))
    return b[:600] + b"\xff\xd9"  # headers, then an end marker right away


BAD_IMAGES = {
    "not_a_png": ("zz.png", lambda: b"this is a text file, not a picture\n" * 10),
    "truncated_png": ("zz.png", _truncated_png),
    "corrupt_png": ("zz.png", _corrupt_png),
    "truncated_jpeg": ("zz.jpg", _truncated_jpeg),
    "corrupt_jpeg": ("zz.jpg", _corrupt_jpeg),
    "zero_by_zero": ("zz.png", lambda: png_header_only(0, 0)),
    "one_by_one": ("zz.png", lambda: png_bytes(Image.new("RGB", (1, 1), (10, 20, 30)))),
    "empty_file": ("zz.png", lambda: b""),
    "transparent": ("zz.png", lambda: png_bytes(Image.new("RGBA", (64, 64), (200, 30, 30, 0)))),
    "no_foreground": ("zz.png", lambda: png_bytes(Image.new("RGB", (64, 64), (255, 255, 255)))),
}


@pytest.mark.parametrize("case", sorted(BAD_IMAGES))
def test_bad_image_is_refused_naming_it(models, tmp_path, case):
    name, make = BAD_IMAGES[case]
    d = folder_with(tmp_path, {name: make()})
    out = tmp_path / "o" / "mesh.ply"
    out.parent.mkdir()
    assert_refused(run_cli(recon_args(models, d, out)), name, out=out)
    assert not list(out.parent.glob("*.rpg/*.npz")), "an artifact was written for bad input"
    assert not list(out.parent.iterdir()), "a refused run left its work directory (or anything) behind"


def test_empty_folder(models, tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    out = tmp_path / "m.ply"
    assert_refused(run_cli(recon_args(models, d, out)), str(d), "no image files", out=out)


def test_folder_of_non_images(models, tmp_path):
    d = tmp_path / "docs"
    d.mkdir()
    (d / "notes.txt").write_text("hello")
    (d / "transforms.json").write_text("{}")
    (d / ".DS_Store").write_bytes(b"\0\1")
    out = tmp_path / "m.ply"
    assert_refused(run_cli(recon_args(models, d, out)), str(d), out=out)


def test_missing_input(models, tmp_path):
    out = tmp_path / "m.ply"
    assert_refused(run_cli(recon_args(models, tmp_path / "nope", out)), "nope", out=out)
    assert_refused(run_cli(recon_args(models, [OBJ / "009.png", tmp_path / "gone.png"], out)), "gone.png", out=out)


# -- flags -------------------------------------------------------------------------------------------
FLAG_CASES = {
    "views_out_of_range": (["--views", "9,99"], "--views"),
    "views_not_numbers": (["--views", "a,b"], "--views"),
    "views_twice": (["--views", "9,9"], "--views"),
    "too_many_recon_views": (["--views", "0,1,2,3,4,5,6,7,8", "--diffusion", "single"], "--views"),
    "too_many_dit_views": (["--views", "0,1,2,3,4"], "--views"),
    "octree_absurd": (["--octree-resolution", "100000"], "--octree-resolution"),
    "octree_zero": (["--octree-resolution", "0"], "--octree-resolution"),
    "unknown_init": (["--init", "magic"], "--init"),
    "unknown_mapping": (["--mapping", "cubic"], "--mapping"),
    "steps_zero": (["--steps", "0"], "--steps"),
    "cond_view_not_selected": (["--views", "9,18", "--cond-view", "3"], "--cond-view"),
    "unknown_device": (["--device", "tpu"], "--device"),
    "unknown_until": (["--until", "polish"], "--until"),
    "negative_c_min": (["--c-min", "-1"], "--c-min"),
    "unknown_color": (["--color", "rainbow"], "--color"),
    "no_color_and_color": (["--no-color", "--color", "points"], "--no-color"),
}


@pytest.mark.parametrize("case", sorted(FLAG_CASES))
def test_bad_flag_is_refused_naming_it(models, tmp_path, case):
    extra, flag = FLAG_CASES[case]
    out = tmp_path / "m.ply"
    args = recon_args(models, OBJ, out, *extra)
    if "--views" not in extra:
        args += ["--views", "9,18"]
    assert_refused(run_cli(args), flag, out=out)
    assert not list(tmp_path.glob("*.rpg/*.npz"))


def test_output_paths(models, tmp_path):
    out = tmp_path / "missing" / "deeper" / "m.ply"
    assert_refused(run_cli(recon_args(models, OBJ, out, "--views", "9,18")), "does not exist", out=out)
    out = tmp_path / "m.xyz"
    assert_refused(run_cli(recon_args(models, OBJ, out, "--views", "9,18")), "m.xyz", out=out)
    d = tmp_path / "adir.ply"
    d.mkdir()
    assert_refused(run_cli(recon_args(models, OBJ, d, "--views", "9,18")), "adir.ply")


def test_stl_holds_no_colour(models, tmp_path):
    """The default colouring with an .stl output warns once and writes the mesh; asking for colour
    explicitly with .stl is bad input."""
    out = tmp_path / "m.stl"
    for mode in ("views", "points"):
        line = assert_refused(run_cli(recon_args(models, OBJ, out, "--views", "9,18", "--color", mode)), "--color", "STL",
                              out=out)
        assert mode in line
    res = run_cli(recon_args(models, OBJ, out, "--views", "9,18"))
    assert res.exit_code == 0, res.output
    warnings = [ln for ln in res.output.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "STL" in warnings[0] and "colour" in warnings[0], res.output
    assert out.is_file() and not list(tmp_path.glob("*.rpg/08_color.*.npz"))  # nothing was coloured
    res = run_cli(recon_args(models, OBJ, out, "--views", "9,18", "--no-color"))
    assert res.exit_code == 0 and "warning:" not in res.output


def test_cuda_without_a_gpu_is_a_clear_error(models, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    out = tmp_path / "m.ply"
    args = recon_args(models, OBJ, out, "--views", "9,18")
    args[args.index("--device") + 1] = "cuda"
    assert_refused(run_cli(args), "--device cuda", "no CUDA", out=out)


# -- weights ---------------------------------------------------------------------------------------------
def _copy_models(models, tmp_path) -> tuple[Path, Path]:
    shape, recon = models
    s2, r2 = tmp_path / "shape", tmp_path / "recon"
    shutil.copytree(shape, s2)
    shutil.copytree(recon, r2)
    return s2, r2


def _edit_safetensors(path: Path, edit) -> None:
    from safetensors.torch import load_file, save_file

    sd = load_file(str(path))
    edit(sd)
    save_file(sd, str(path))


def _shape_ckpt(shape: Path) -> Path:
    (p,) = [q for q in (shape / "hunyuan3d-dit-v2-1").iterdir() if q.name.startswith("model.")]
    return p


def _wrong_shape(sd):
    k = next(k for k, v in sd.items() if v.ndim == 2)
    sd[k] = torch.zeros(sd[k].shape[0] + 1, sd[k].shape[1])


def _wrong_dtype(sd):
    k = next(k for k, v in sd.items() if v.ndim == 2)
    sd[k] = torch.zeros(sd[k].shape, dtype=torch.int32)


def _missing_key(sd):
    sd.pop(next(iter(sorted(sd))))


class NotAStateDict:  # pickled by torch.save: weights_only loading must refuse it
    def __reduce__(self):
        return (print, ("this pickle would run code",))


WEIGHT_CASES = ["no_shape_folder", "no_shape_checkpoint", "no_shape_config", "shape_wrong_shape", "shape_wrong_dtype",
                "shape_missing_key", "shape_pickle", "recon_no_checkpoint", "recon_bad_config", "recon_wrong_shape"]


@pytest.mark.parametrize("case", WEIGHT_CASES)
def test_bad_weights_are_refused_naming_the_file(models, tmp_path, case):
    shape, recon = _copy_models(models, tmp_path)
    named = None
    if case == "no_shape_folder":
        shutil.rmtree(shape)
        named = f"{shape}: shape weights folder not found"
    elif case == "no_shape_checkpoint":
        ck = _shape_ckpt(shape)
        ck.unlink()
        named = str(shape)
    elif case == "no_shape_config":
        (shape / "hunyuan3d-dit-v2-1" / "config.yaml").unlink()
        named = "config.yaml"
    elif case.startswith("shape_") and case != "shape_pickle":
        ck = _shape_ckpt(shape)
        if ck.suffix != ".safetensors":  # pragma: no cover - the fixture writes safetensors
            pytest.skip("checkpoint is not safetensors")
        _edit_safetensors(ck, {"shape_wrong_shape": _wrong_shape, "shape_wrong_dtype": _wrong_dtype,
                               "shape_missing_key": _missing_key}[case])
        named = ck.name
    elif case == "shape_pickle":
        ck = _shape_ckpt(shape)
        ck.unlink()
        torch.save(NotAStateDict(), ck.with_name("model.fp16.ckpt"))
        named = "model.fp16.ckpt"
    elif case == "recon_no_checkpoint":
        (recon / "model.safetensors").unlink()
        named = str(recon)
    elif case == "recon_bad_config":
        (recon / "config.json").write_text("{ this is not json")
        named = "config.json"
    elif case == "recon_wrong_shape":
        _edit_safetensors(recon / "model.safetensors", _wrong_shape)
        named = "model.safetensors"
    out = tmp_path / "m.ply"
    res = run_cli(recon_args((shape, recon), OBJ, out, "--views", "9,18"))
    assert_refused(res, named, out=out)


# -- point clouds for `rpg invert` ---------------------------------------------------------------------
def _sphere(n=600, seed=0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return (0.6 * v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def _ply_ascii(pts: np.ndarray, header_extra: str = "") -> bytes:
    head = f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n{header_extra}end_header\n"
    return (head + "".join(f"{a} {b} {c}\n" for a, b, c in pts)).encode()


CLOUD_CASES = {
    "empty": ("c.npy", lambda: np.zeros((0, 3), np.float32), None),
    "one_point": ("c.npy", lambda: np.zeros((1, 3), np.float32), None),
    "all_equal": ("c.npy", lambda: np.full((500, 3), 0.25, np.float32), None),
    "nan": ("c.npy", lambda: np.where(np.arange(600)[:, None] == 7, np.nan, _sphere()).astype(np.float32), None),
    "inf": ("c.npy", lambda: np.where(np.arange(600)[:, None] == 3, np.inf, _sphere()).astype(np.float32), None),
    "wrong_columns": ("c.npy", lambda: np.zeros((600, 2), np.float32), None),
    "conf_wrong_length": ("c.npy", _sphere, lambda: np.ones(599, np.float32)),
    "conf_negative": ("c.npy", _sphere, lambda: -np.ones(600, np.float32)),
    "ply_malformed_header": ("c.ply", lambda: b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n1 2 3\n", None),
    "ply_no_magic": ("c.ply", lambda: b"plx\nformat ascii 1.0\nend_header\n", None),
    "ply_truncated": ("c.ply", lambda: _ply_ascii(_sphere(50)).replace(b"element vertex 50", b"element vertex 80"), None),
    "unknown_suffix": ("c.xyz", lambda: b"0 0 0\n", None),
}


@pytest.mark.parametrize("case", sorted(CLOUD_CASES))
def test_bad_point_cloud_is_refused(models, tmp_path, case):
    name, make, make_conf = CLOUD_CASES[case]
    path = tmp_path / name
    data = make()
    if isinstance(data, np.ndarray):
        np.save(path, data)
    else:
        path.write_bytes(data)
    shape, _ = models
    out = tmp_path / "noise.npz"
    args = ["invert", path, "-o", out, "--weights", shape, "--steps", "1", "--device", "cpu", "-q"]
    named = name
    if make_conf is not None:
        np.save(tmp_path / "conf.npy", make_conf())
        args += ["--conf", tmp_path / "conf.npy"]
        named = "conf"
    assert_refused(run_cli(args), named, out=out)


def test_invert_output_must_be_npz(models, tmp_path):
    np.save(tmp_path / "c.npy", _sphere())
    out = tmp_path / "noise.txt"
    assert_refused(run_cli(["invert", tmp_path / "c.npy", "-o", out, "--weights", models[0], "-q"]), "noise.txt", out=out)


# -- meshes for `rpg eval` -----------------------------------------------------------------------------
def test_eval_gt_mesh_without_faces(tmp_path):
    gt = tmp_path / "gt.ply"
    gt.write_bytes(_ply_ascii(_sphere(100)))
    pred = tmp_path / "pred.npy"
    np.save(pred, _sphere(200, seed=1))
    assert_refused(run_cli(["eval", pred, gt]), "gt.ply")
    gt_obj = tmp_path / "gt.obj"
    gt_obj.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in _sphere(10)))
    assert_refused(run_cli(["eval", pred, gt_obj]), "gt.obj")


def test_eval_missing_and_garbage_files(tmp_path):
    gt = tmp_path / "gt.glb"
    gt.write_bytes(b"glTF garbage")
    pred = tmp_path / "p.npy"
    np.save(pred, _sphere())
    assert_refused(run_cli(["eval", pred, gt]), "gt.glb")
    import trimesh

    good = tmp_path / "good.ply"
    trimesh.creation.icosphere(subdivisions=2).export(good)
    assert_refused(run_cli(["eval", tmp_path / "none.ply", good]), "none.ply")
    assert_refused(run_cli(["eval", pred, tmp_path / "none.obj"]), "none.obj")


# -- must work ---------------------------------------------------------------------------------------
def _exif_rotated(i: int) -> bytes:
    """View i stored rotated 90° with EXIF Orientation 6 (display: rotate it back)."""
    im = on_white(rgba_view(i)).crop((0, 56, 512, 456)).transpose(Image.Transpose.ROTATE_90)  # stored 400 x 512
    exif = Image.Exif()
    exif[0x0112] = 6
    return jpeg_bytes(im, exif=exif.tobytes())


def _sixteen_bit(i: int) -> bytes:
    g = np.asarray(on_white(rgba_view(i)).convert("L"), np.uint16) * 257
    return png_bytes(Image.fromarray(g.astype(np.uint16)))


MUST_WORK = {
    "grayscale": ("g.png", lambda: png_bytes(on_white(rgba_view(18)).convert("L"))),
    "sixteen_bit": ("s.png", lambda: _sixteen_bit(19)),
    "cmyk": ("c.jpg", lambda: jpeg_bytes(on_white(rgba_view(20)).resize((384, 300)).convert("CMYK"))),
    "exif_rotated": ("e.jpg", lambda: _exif_rotated(22)),
}


def test_unusual_but_valid_images_reconstruct(models, tmp_path):
    """Grayscale, 16-bit, CMYK at another size and aspect (mixed sizes), EXIF-rotated: one full run."""
    d = tmp_path / "mixed"
    d.mkdir()
    for name, make in MUST_WORK.values():
        (d / name).write_bytes(make())
    out = tmp_path / "m.ply"
    res = run_cli(recon_args(models, d, out, "--json", "--seed", "0"))
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["outputs"]["mesh"] == str(out) and out.stat().st_size > 500
    from rpg_cli.cache import read_artifact

    (seg,) = (tmp_path / "m.rpg").glob("00_segment.*.npz")
    art = read_artifact(seg)
    sizes = [tuple(s) for s in np.asarray(art["original_sizes"]).tolist()]  # [H, W] per view, EXIF applied
    assert sorted(sizes) == sorted([(512, 512), (512, 512), (300, 384), (400, 512)])  # EXIF: upright 512 x 400


def test_huge_jpeg_is_downscaled_with_bounded_memory(models, tmp_path):
    """A 20000 x 20000 JPEG (400 MP; 400 MB as one decoded 8-bit plane, 1.2 GB as RGB) decodes
    through DCT scaling: loading it in a fresh process peaks far below one full plane, and the
    segment stage of a run on it works."""
    import subprocess
    import sys

    d = tmp_path / "huge"
    d.mkdir()
    big = d / "big.jpg"
    big.write_bytes(huge_jpeg())
    assert big.stat().st_size < 8 << 20
    probe = (
        "import resource, sys; from rpg_cli.io.images import load_image; "
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; "
        "im = load_image(sys.argv[1], max_side=2048); "
        "print(im.rgb.shape[0], im.rgb.shape[1], im.original_size[0], "
        "resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base)"
    )
    r = subprocess.run([sys.executable, "-c", probe, str(big)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    h, w, orig_w, grown_kib = map(int, r.stdout.split())
    assert (h, w, orig_w) == (2048, 2048, 20000)
    assert grown_kib < 120 * 1024, f"decoding grew the peak RSS by {grown_kib / 1024:.0f} MiB"
    shutil.copy(OBJ / "009.png", d / "small.png")
    out = tmp_path / "m.ply"
    res = run_cli(recon_args(models, d, out, "--until", "segment"))
    assert res.exit_code == 0, res.output
    from rpg_cli.cache import read_artifact

    (seg,) = (tmp_path / "m.rpg").glob("00_segment.*.npz")
    assert [20000, 20000] in np.asarray(read_artifact(seg)["original_sizes"]).tolist()
