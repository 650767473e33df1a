"""tools/make_fullsize_checkpoints.py, tools/bench_fullsize.py and tools/gpu_check.sh at small sizes:
the official layouts and parameter totals (full size counted on the meta device, nothing written),
the tiny checkpoints loading through rpg's loaders, and the CUDA check script's CPU dry run."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import SHARED, TOOLS, load_tool

_tool = load_tool


mk = _tool("make_fullsize_checkpoints")


def test_full_size_totals_match_the_reference_without_writing():
    """The units the writer materialises one at a time cover every parameter once, and add up to the
    reference totals; the track head shapes of vggt_keys.txt make up the rest of VGGT-1B."""
    from rpg_cli.models.hunyuan.loader import build_modules
    from rpg_cli.models.vggt.vggt import VGGT

    dit, cond, vae = build_modules(mk.hunyuan_config(tiny=False), multiview=False, device="meta")
    with torch.device("meta"):
        vggt = VGGT.from_config(mk.vggt_config(tiny=False))
    for key, module in (("dit", dit), ("vae", vae), ("conditioner", cond), ("vggt_loaded", vggt)):
        seen = []
        for prefix, unit, whole in mk.units(module):
            params = unit.parameters() if whole else unit.parameters(recurse=False)
            seen += list(params)
            assert sum(p.numel() for p in (unit.parameters() if whole else [])) <= mk.UNIT_PARAMS
        assert len({id(p) for p in seen}) == len(seen) == len(list(module.parameters()))
        assert sum(p.numel() for p in seen) == mk.REFERENCE[key], key
    track = sum(int(torch.Size(s).numel()) for s in mk.track_head_shapes(tiny=False).values())
    assert mk.REFERENCE["vggt_loaded"] + track == mk.REFERENCE["vggt_with_track"]


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fullsize")
    torch.manual_seed(0)
    counts = {**mk.write_hunyuan(d / "hunyuan3d-2.1", tiny=True), **mk.write_vggt(d / "VGGT-1B", tiny=True, seed=0)}
    return d, counts


def test_tiny_checkpoints_are_the_official_layouts(tiny_dir):
    from safetensors import safe_open

    from rpg_cli.models.hunyuan.loader import from_pretrained, inspect_pretrained
    from rpg_cli.models.vggt import from_pretrained as load_vggt

    d, counts = tiny_dir
    sub = d / "hunyuan3d-2.1" / "hunyuan3d-dit-v2-1"
    assert sorted(p.name for p in sub.iterdir()) == ["config.yaml", "model.fp16.ckpt"]
    raw = torch.load(sub / "model.fp16.ckpt", weights_only=True, mmap=True)
    assert set(raw) == {"model", "vae", "conditioner"}
    assert {t.dtype for part in raw.values() for t in part.values()} == {torch.float16}
    del raw
    info = inspect_pretrained(d / "hunyuan3d-2.1")
    assert info["ok"] and not info["multiview"]
    assert {k: v["params"] for k, v in info["parts"].items()} == {"dit": counts["dit"], "vae": counts["vae"],
                                                                  "conditioner": counts["conditioner"]}
    shape = from_pretrained(d / "hunyuan3d-2.1", dtype="bf16")
    for m in (shape.dit, shape.vae, shape.conditioner):
        assert all(torch.isfinite(p.float()).all() for p in m.parameters())
    with safe_open(str(d / "VGGT-1B" / "model.safetensors"), "pt") as f:
        keys = list(f.keys())
        assert all(f.get_slice(k).get_dtype() == "F32" for k in keys)
    assert any(k.startswith("track_head.") for k in keys)
    vggt = load_vggt(d / "VGGT-1B", kind="vggt")
    assert sum(p.numel() for p in vggt.parameters()) == counts["vggt_loaded"] < counts["vggt_with_track"]
    with torch.no_grad():
        out = vggt(torch.rand(2, 3, 56, 56))
    assert all(torch.isfinite(out[k]).all() for k in ("depth", "world_points", "pose_enc"))


def test_bench_parts_in_process(tiny_dir):
    bench = _tool("bench_fullsize")
    d, counts = tiny_dir
    dit = bench.part_dit(d / "hunyuan3d-2.1", "bf16", "cpu", evals=1)
    assert dit["finite"] and dit["tokens"] == 32 and dit["context"] == (56 // 14) ** 2 + 1
    assert dit["params"] == counts["dit"] and dit["seconds_per_eval"] > 0 and dit["peak_rss_gb"] > 0
    v = bench.part_vggt(d / "VGGT-1B", "fp32", "cpu")
    assert v["finite"] and v["views"] == 4 and v["size"] == [56, 56]


def test_gpu_check_script(tmp_path):
    assert subprocess.run(["bash", "-n", str(TOOLS / "gpu_check.sh")]).returncode == 0
    res = subprocess.run(["bash", str(TOOLS / "gpu_check.sh")], capture_output=True, text=True)
    assert res.returncode == 2 and "usage" in res.stderr
    if shutil.which("bash") is None or not (SHARED / "reference" / "golden").is_dir():
        pytest.skip("needs bash and ../shared/reference/golden")
    res = subprocess.run(["bash", str(TOOLS / "gpu_check.sh"), "--dry-run"], capture_output=True, text=True,
                         env={**os.environ, "PYTHON": sys.executable}, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    out = res.stdout
    assert "golden checks: all within bounds" in out and "all finite" in out and "gpu_check: all steps passed" in out
