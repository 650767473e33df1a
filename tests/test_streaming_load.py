"""Loading at small sizes: tensor by tensor (peak memory, no file mapping left, one storage per
tensor), one model family in memory at a time, loads counted (a cached stage loads nothing), `rpg
bench` reconstructing every object before any shape stage; the stage modules import without cycles."""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from conftest import REAL
from rpg_cli.models import precision as P
from rpg_cli.models.hunyuan import loader
from rpg_cli.models.streaming import read_index, stream_tensors
from rpg_cli.models.vggt import from_pretrained as load_vggt
from rpg_cli.pipeline import RunParams, run_pipeline
from rpg_cli.stages.common import StageContext

OBJ = REAL / "1b81d3db" / "render_cond"
linux_only = pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux /proc")

_PROBE = r"""
import re, sys, torch
from rpg_cli.models.streaming import read_index, stream_tensors
def status(key):
    return int(re.search(key + r":\s+(\d+)", open("/proc/self/status").read()).group(1)) * 1024
path = sys.argv[1]
index = read_index(path)
open("/proc/self/clear_refs", "w").write("5")  # VmHWM := VmRSS
base = status("VmRSS")
out = stream_tensors(path, {k: torch.bfloat16 for k in index}, chunk_bytes=4 << 20)
assert all(t.dtype == torch.bfloat16 for t in out.values())
print(status("VmHWM") - base, sum(t.numel() * t.element_size() for t in out.values()))
"""


@linux_only
@pytest.mark.parametrize("fmt", ["safetensors", "ckpt"])
def test_streaming_peak_memory(tmp_path, fmt):
    """128 MB of fp32 tensors read as bf16 (64 MB): the peak above the result stays under three source
    tensors (8 MB each); reading the file whole first would add its 128 MB."""
    sd = {f"blocks.{i}.weight": torch.randn(1024, 2048, generator=torch.Generator().manual_seed(i)) for i in range(16)}
    path = tmp_path / f"m.{fmt}"
    if fmt == "safetensors":
        save_file(sd, str(path))
    else:
        torch.save({"model": sd}, path)  # the nested layout of model.fp16.ckpt
    del sd
    res = subprocess.run([sys.executable, "-c", _PROBE, str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    peak, result = (int(x) for x in res.stdout.split())
    assert result == 64 << 20
    assert peak - result < 3 * (8 << 20), f"peak {peak >> 20} MB for a {result >> 20} MB result"


def _mapped(path: Path) -> int:
    return sum(str(path) in line for line in Path("/proc/self/maps").read_text().splitlines())


@linux_only
@pytest.mark.parametrize("fmt", ["safetensors", "ckpt"])
def test_loaded_model_owns_its_tensors(random_models, tmp_path, fmt):
    """After from_pretrained no mapping of the checkpoint is left and every parameter has a storage of its
    own, in its planned dtype; a torch .ckpt loads the same tensors as safetensors."""
    import shutil

    shape, _ = random_models
    folder = tmp_path / "shape"
    if fmt == "safetensors":
        shutil.copytree(shape, folder)
    else:
        m = loader.from_pretrained(shape)
        loader.save_pretrained(m, folder, fmt="ckpt", dtype=torch.float16)  # as upstream: model.fp16.ckpt
    ckpt = loader._find_checkpoint(folder / loader.DIT_SUBFOLDER)
    seen_chunks = []
    model = loader.from_pretrained(folder, dtype="bf16", chunk_bytes=1 << 18)  # several chunks per file
    assert _mapped(ckpt) == 0
    ptrs = set()
    for part in (model.dit, model.vae, model.conditioner):
        plan = P.state_dtypes(part, "bf16", loader.keep_fp32)
        for name, t in part.state_dict().items():
            assert t.dtype == plan[name], name
            assert t.untyped_storage().nbytes() == t.numel() * t.element_size(), name  # not a view of a bigger buffer
            ptrs.add(t.data_ptr())
    assert len(ptrs) == sum(len(p.state_dict()) for p in (model.dit, model.vae, model.conditioner))
    # small chunks: the file is opened again for each, and only one chunk's mapping is alive at a time
    index = read_index(ckpt)
    first = list(index)[:24]  # each chunk of a torch file unpickles the whole index again: a few are enough
    stream_tensors(ckpt, {k: torch.float32 for k in first}, chunk_bytes=1, on_tensor=lambda n: seen_chunks.append(_mapped(ckpt)))
    assert len(seen_chunks) == len(first) and max(seen_chunks) <= 1 and _mapped(ckpt) == 0
    ref = loader.from_pretrained(shape, dtype="bf16")
    tol = 0 if fmt == "safetensors" else 1e-2  # the fp16 file rounds first
    for a, b in zip(model.dit.state_dict().values(), ref.dit.state_dict().values()):
        torch.testing.assert_close(a.float(), b.float(), atol=tol * float(b.float().abs().max()) + 1e-6, rtol=0)


def test_vggt_loads_in_dtype_and_track_head_is_skipped(random_models, tmp_path):
    import shutil

    from safetensors.torch import load_file

    _, recon = random_models
    rec = tmp_path / "recon"
    shutil.copytree(recon, rec)
    sd = load_file(str(rec / "model.safetensors"))
    sd["track_head.tracker.query_ref_token"] = torch.zeros(1, 2, 388)
    save_file(sd, str(rec / "model.safetensors"))
    del sd  # load_file's tensors map the file
    m = load_vggt(rec, dtype="bf16", chunk_bytes=1 << 12)
    assert m.rpg_dtype == "bf16" and _mapped(rec / "model.safetensors") == 0
    assert m.aggregator.frame_blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    assert m.aggregator.frame_blocks[0].norm1.weight.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in m.depth_head.parameters())
    assert not any(k.startswith("track_head") for k in m.state_dict())


# ------------------------------------------------------------------------------------ one model at a time


@pytest.fixture(scope="module")
def base(random_models) -> RunParams:
    shape, recon = random_models
    return RunParams(images=tuple(str(OBJ / f"{i:03d}.png") for i in (9, 18)), view_ids=(9, 18),
                     weights=str(shape), recon_weights=str(recon), steps=1, octree_resolution=32, color="none")


def _run(params, wd):
    ctx = StageContext(params=params, device=params.device)
    res = run_pipeline(params, wd, ctx=ctx)
    return res, ctx.model_events


def test_recon_released_before_shape_loads_and_cached_rerun_loads_nothing(base, tmp_path):
    res, events = _run(base, tmp_path / "w")
    assert [r.stage for r in res.records if not r.cached] == list(res.artifacts)
    assert events == [("load", "recon", "fp32"), ("release", "recon", "fp32"), ("load", "shape", "fp32")]
    res, events = _run(base, tmp_path / "w")
    assert all(r.cached for r in res.records) and events == []
    # a change of extract's own parameters loads the shape model only
    res, events = _run(replace(base, octree_resolution=40), tmp_path / "w")
    assert [r.stage for r in res.records if not r.cached] == ["extract"]
    assert events == [("load", "shape", "fp32")]


def test_anchor_icp_frees_vggt_before_the_anchor_dit_loads(base, tmp_path):
    """`--recon-kind vggt --align anchor-icp`: the reconstruct stage itself needs both networks."""
    p = replace(base, recon_kind="vggt", align="anchor-icp", steps=2)
    ctx = StageContext(params=p, device=p.device)
    run_pipeline(p, tmp_path / "a", ctx=ctx, until="reconstruct")
    assert ctx.model_events == [("load", "recon", "fp32"), ("release", "recon", "fp32"), ("load", "shape", "fp32")]
    assert ctx._recon_model is None and ctx._shape_model is not None


def test_bench_reconstructs_every_object_before_the_shape_stages(random_models, tmp_path, monkeypatch):
    from rpg_cli import bench as B

    ds = tmp_path / "ds"
    for name in ("00a4cff3", "1b81d3db"):
        src = REAL / name / "render_cond"
        if not (src / "mesh.ply").is_file():
            pytest.skip(f"{src}: shared dataset object not available")
        (ds / name).mkdir(parents=True)
        (ds / name / "render_cond").symlink_to(src, target_is_directory=True)
    made = []
    real = B.run._Models
    monkeypatch.setattr(B.run, "_Models", lambda: made.append(real()) or made[-1])
    shape, recon = random_models
    spec = B.BenchSpec(dataset=ds, out=tmp_path / "o", configs=tuple(B.configurations("pad,interp")),
                       base=RunParams(steps=1, octree_resolution=32, weights=str(shape), recon_weights=str(recon),
                                      color="none"),
                       views="9,18", samples=500, tile_size=32)
    res = B.run_bench(spec)
    assert res.computed == 4
    assert made[0].ctx.model_events == [("load", "recon", "fp32"), ("release", "recon", "fp32"),
                                        ("load", "shape", "fp32")]
    for r in res.rows:  # each object's first row reports its reconstruction as computed
        first = r["configuration"] == "pad"
        assert r["stages"]["reconstruct"]["cached"] is (not first) and r["stages"]["segment"]["cached"] is (not first)


# ------------------------------------------------------------------------------------ the import graph


def _imports(path: Path) -> set[str]:
    """Modules of rpg_cli.stages imported anywhere in a file (function-level too), TYPE_CHECKING blocks excluded."""
    tree = ast.parse(path.read_text())
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for n in ast.walk(node))
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "rpg_cli.stages":
                out.update(f"rpg_cli.stages.{a.name}" for a in node.names)
            elif node.module.startswith("rpg_cli.stages."):
                out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("rpg_cli.stages."))
    return out


def test_stage_modules_import_without_cycles():
    root = Path(__file__).resolve().parents[1] / "src" / "rpg_cli" / "stages"
    graph = {f"rpg_cli.stages.{p.stem}": _imports(p) for p in root.glob("*.py") if p.stem != "__init__"}
    state: dict[str, int] = {}

    def visit(n: str, trail: list[str]) -> None:
        if state.get(n) == 2:
            return
        assert state.get(n) != 1, "import cycle: " + " -> ".join(trail + [n])
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            visit(m, trail + [n])
        state[n] = 2

    for n in sorted(graph):
        visit(n, [])
    assert "rpg_cli.stages.reconstruct" not in graph["rpg_cli.stages.conditioning"]
