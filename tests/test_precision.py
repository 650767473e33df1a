"""`--dtype`: resolution per checkpoint, what stays fp32, bf16/fp16 against fp32 at small sizes, the
dtype in the cache keys of the network stages only, bad values."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from typer.testing import CliRunner

from conftest import REAL
from rpg_cli.cli.app import app
from rpg_cli.errors import InputError
from rpg_cli.models import precision as P
from rpg_cli.models.hunyuan import loader
from rpg_cli.models.vggt import from_pretrained as load_vggt
from rpg_cli.pipeline import RunParams, run_pipeline
from rpg_cli.stages.common import DEFAULT_RECON_WEIGHTS, DEFAULT_SHAPE_WEIGHTS

OBJ = REAL / "1b81d3db" / "render_cond"
BF16_CPU = "avx512f amx_bf16 avx512_bf16"
FP16_CPU = "avx512f avx512_fp16"

# bf16 / fp16 against fp32 on the shipped rpg-tiny weights: relative L2 error (DiT velocity, VGGT
# outputs, encoder latents) and max |Δ| of the SDF (its values span about ±1). Measured bf16: DiT 0.004,
# VGGT 0.002, latents 0.003, SDF 0.017; fp16 about 8× smaller. The bounds leave 4–5× margin.
TOL = {"bf16": {"dit": 0.02, "vggt": 0.01, "enc": 0.015, "sdf": 0.08},
       "fp16": {"dit": 0.004, "vggt": 0.002, "enc": 0.003, "sdf": 0.015}}


# ------------------------------------------------------------------------------------ resolution


@pytest.mark.parametrize("requested, recorded, flags, want", [
    ("auto", None, BF16_CPU, "bf16"),      # native bf16: bf16
    ("auto", None, "avx512f", "fp32"),     # none: fp32
    ("auto", "fp32", BF16_CPU, "fp32"),    # the checkpoint's measured choice wins
    ("auto", "bf16", BF16_CPU, "bf16"),
    ("auto", "bf16", "avx512f", "fp32"),   # recorded but not native here: fp32
    ("auto", "fp16", FP16_CPU, "fp16"),
    ("fp32", "bf16", BF16_CPU, "fp32"),    # an explicit dtype ignores the record
    ("bf16", None, BF16_CPU, "bf16"),
    ("fp16", None, FP16_CPU, "fp16"),
])
def test_cpu_resolution(requested, recorded, flags, want):
    assert P.resolve_dtype(requested, "cpu", recorded, flags=flags.split()) == want


def test_cuda_auto_is_fp16_and_bf16_needs_support(monkeypatch):
    monkeypatch.setattr(P, "_probe", lambda name, device: "")
    assert P.resolve_dtype("auto", "cuda", "fp32") == "fp16"  # the CPU record does not apply
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    with pytest.raises(InputError, match="bf16.*no bfloat16"):
        P.resolve_dtype("bf16", "cuda")


def test_bad_and_unrunnable_dtypes():
    with pytest.raises(InputError, match=r"--dtype: unknown dtype 'fp8'"):
        P.resolve_dtype("fp8", "cpu")
    with pytest.raises(InputError, match=r"--dtype fp16: this CPU has no native fp16.*avx512_fp16"):
        P.resolve_dtype("fp16", "cpu", flags=BF16_CPU.split())
    with pytest.raises(InputError, match="no native bf16"):
        P.resolve_dtype("bf16", "cpu", flags=[])


def test_cpu_flags_from_env_and_proc(monkeypatch):
    monkeypatch.setenv(P.CPU_FLAGS_ENV, "AMX_BF16, sse4_2")
    assert P.cpu_flags() == {"amx_bf16", "sse4_2"} and P.cpu_native("bf16") and not P.cpu_native("fp16")
    monkeypatch.setenv(P.CPU_FLAGS_ENV, "")
    assert P.cpu_flags() == frozenset() and P.cpu_native("fp32")
    monkeypatch.delenv(P.CPU_FLAGS_ENV)
    assert isinstance(P.cpu_flags(), frozenset)  # /proc/cpuinfo (empty off Linux)


# ------------------------------------------------------------------------------------ what stays fp32


@pytest.fixture(scope="module")
def shape_models():
    return {dt: loader.from_pretrained(DEFAULT_SHAPE_WEIGHTS, dtype=dt) for dt in ("fp32", "bf16", "fp16")}


@pytest.fixture(scope="module")
def vggt_models():
    return {dt: load_vggt(DEFAULT_RECON_WEIGHTS, dtype=dt) for dt in ("fp32", "bf16", "fp16")}


def test_parameter_dtypes(shape_models, vggt_models):
    m = shape_models["bf16"]
    assert m.dtype == "bf16" and shape_models["fp32"].dtype == "fp32"
    for part in (m.dit, m.vae, m.conditioner):
        for name, p in part.named_parameters():
            mod = part.get_submodule(name.rsplit(".", 1)[0])
            fp32 = isinstance(mod, (torch.nn.LayerNorm, torch.nn.RMSNorm)) or "moe.gate" in name
            assert p.dtype == (torch.float32 if fp32 else torch.bfloat16), name
    assert m.vae.fourier_embedder.frequencies.dtype == torch.float32
    v = vggt_models["bf16"]
    for name, p in v.named_parameters():
        head = name.split(".")[0] in ("camera_head", "depth_head", "point_head")
        norm = isinstance(v.get_submodule(name.rsplit(".", 1)[0]), torch.nn.LayerNorm)
        assert p.dtype == (torch.float32 if head or norm else torch.bfloat16), name
    # a float32 model runs exactly as built: no hooks anywhere
    for model in (shape_models["fp32"].dit, vggt_models["fp32"]):
        assert all(not mod._forward_pre_hooks and not mod._forward_hooks for mod in model.modules())


@pytest.mark.parametrize("dt", ["bf16", "fp16"])
def test_reduced_precision_close_to_fp32(shape_models, vggt_models, dt):
    g = torch.Generator().manual_seed(0)
    ref, low = shape_models["fp32"], shape_models[dt]
    rel = lambda a, b: float((a.float() - b).norm() / b.norm())  # noqa: E731
    x, t, c = torch.randn(2, 128, 16, generator=g), torch.tensor([0.3, 0.8]), torch.randn(2, 65, 64, generator=g)
    surf = torch.rand(1, 1024, 7, generator=g) * 2 - 1
    pts = torch.rand(20_000, 3, generator=g) * 2 - 1
    images = torch.rand(3, 3, 112, 112, generator=g)
    with torch.no_grad():
        v = low.dit(x, t, c)
        assert v.dtype == P.DTYPES[dt] and rel(v, ref.dit(x, t, c)) < TOL[dt]["dit"]
        z = ref.vae.encode(surf, queries=surf[:, :128])
        assert rel(low.vae.encode(surf, queries=surf[:, :128]), z) < TOL[dt]["enc"]
        sdf = ref.vae.sdf_fn(ref.vae.decode(z))(pts)
        sdf_low = low.vae.sdf_fn(low.vae.decode(z.to(P.DTYPES[dt])))(pts)
        assert sdf_low.dtype == torch.float32  # the SDF grid is float32
        assert float((sdf_low - sdf).abs().max()) < TOL[dt]["sdf"]
        assert float(((sdf_low > 0) != (sdf > 0)).float().mean()) < 0.01
        out, out_low = vggt_models["fp32"](images), vggt_models[dt](images)
    for k in ("depth", "world_points", "pose_enc"):
        assert out_low[k].dtype == torch.float32 and rel(out_low[k], out[k]) < TOL[dt]["vggt"], k


def test_guidance_combination_in_float32(shape_models):
    """The CFG combination v_u + w (v_c − v_u) is formed in float32 and the solver state stays float32."""
    from rpg_cli.models.hunyuan.velocity import make_velocity

    m = shape_models["bf16"]
    ctx = torch.randn(1, 65, 64, generator=torch.Generator().manual_seed(1)).to(torch.bfloat16)
    x = torch.randn(1, 128, 16, generator=torch.Generator().manual_seed(2))
    v = make_velocity(m.dit, ctx, guidance=5.0)(x, 0.4)
    with torch.no_grad():
        out = m.dit(torch.cat([x, x]), torch.tensor([0.4, 0.4]), torch.cat([ctx, torch.zeros_like(ctx)])).float()
    assert v.dtype == torch.float32
    torch.testing.assert_close(v, out[1:] + 5.0 * (out[:1] - out[1:]))


# ------------------------------------------------------------------------------------ the pipeline


@pytest.fixture(scope="module")
def base(random_models) -> RunParams:
    shape, recon = random_models
    return RunParams(images=tuple(str(OBJ / f"{i:03d}.png") for i in (9, 18)), view_ids=(9, 18),
                     weights=str(shape), recon_weights=str(recon), steps=1, octree_resolution=32, color="none")


def test_dtype_is_in_the_keys_of_network_stages_only(base, tmp_path, monkeypatch):
    monkeypatch.setenv(P.CPU_FLAGS_ENV, BF16_CPU)
    wd = tmp_path / "w"
    first = run_pipeline(replace(base, dtype="fp32"), wd)
    assert first.dtypes == {"recon": "fp32", "shape": "fp32"}
    networks = {"reconstruct", "encode", "invert", "denoise", "extract"}
    for name, art in first.artifacts.items():
        has = {k for k in art.header["weights"] if k.endswith("_dtype")}
        assert has == ({"recon_dtype"} if name == "reconstruct" else {"shape_dtype"} if name in networks else set()), name
    second = run_pipeline(replace(base, dtype="bf16"), wd)
    assert second.dtypes == {"recon": "bf16", "shape": "bf16"}
    # segment runs no network: reused; the rest follow their inputs
    assert [r.stage for r in second.records if r.cached] == ["segment"]
    assert second.artifacts["encode"].header["weights"]["shape_dtype"] == "bf16"
    # `auto` is keyed by what it resolves to: here (native bf16, no rpg.cpu_dtype) bf16, all cached
    assert all(r.cached for r in run_pipeline(replace(base, dtype="auto"), wd).records)
    monkeypatch.setenv(P.CPU_FLAGS_ENV, "")
    assert all(r.cached for r in run_pipeline(replace(base, dtype="auto"), wd).records)  # now fp32


def test_checkpoint_cpu_dtype_is_resolved_per_checkpoint(base, random_models, tmp_path, monkeypatch):
    import json
    import shutil

    from rpg_cli.stages.model_configs import read_recon_config

    monkeypatch.setenv(P.CPU_FLAGS_ENV, BF16_CPU)
    _, recon = random_models
    rec = tmp_path / "recon"
    shutil.copytree(recon, rec)
    cfg = json.loads((rec / "config.json").read_text())
    cfg["rpg"]["cpu_dtype"] = "fp32"
    (rec / "config.json").write_text(json.dumps(cfg))
    res = run_pipeline(replace(base, recon_weights=str(rec)), tmp_path / "w", until="encode")
    assert res.dtypes == {"recon": "fp32", "shape": "bf16"}
    cfg["rpg"]["cpu_dtype"] = "int8"
    (rec / "config.json").write_text(json.dumps(cfg))
    read_recon_config.cache_clear()
    with pytest.raises(InputError, match=r"config.json: rpg.cpu_dtype must be one of fp32, bf16, fp16"):
        run_pipeline(replace(base, recon_weights=str(rec)), tmp_path / "w2", until="encode")


@pytest.mark.parametrize("args, message", [
    (["--dtype", "fp8"], "--dtype: unknown dtype 'fp8'"),
    (["--dtype", "fp16"], "--dtype fp16: this CPU has no native fp16 arithmetic"),
])
@pytest.mark.parametrize("command", ["reconstruct", "invert", "bench"])
def test_cli_refuses_with_one_line(base, tmp_path, args, message, command):
    """RPG_CPU_FLAGS is empty in the tests: no native fp16. Nothing is written."""
    w = ["--weights", base.weights]
    if command == "reconstruct":
        cmd = ["reconstruct", str(OBJ), "-o", str(tmp_path / "o.ply"), "--views", "9,18", "--recon-weights",
               base.recon_weights, *w]
    elif command == "invert":
        import numpy as np

        np.save(tmp_path / "c.npy", np.random.default_rng(0).uniform(-0.5, 0.5, (64, 3)).astype(np.float32))
        cmd = ["invert", str(tmp_path / "c.npy"), "-o", str(tmp_path / "n.npz"), *w]
    else:
        ds = tmp_path / "ds" / "obj"
        ds.mkdir(parents=True)
        (ds / "render_cond").symlink_to(OBJ, target_is_directory=True)
        cmd = ["bench", str(tmp_path / "ds"), "-o", str(tmp_path / "b"), "--views", "9,18", "--recon-weights",
               base.recon_weights, *w]
    res = CliRunner().invoke(app, [*cmd, *args, "--device", "cpu"])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in " ".join(res.output.split()), res.output
    assert not (tmp_path / "o.rpg").exists() and not (tmp_path / "n.rpg").exists()


def test_volume_decoding_batch_follows_free_gpu_memory():
    from rpg_cli.mesh.budget import MAX_BATCH, MIN_BATCH, decode_batch_size
    from rpg_cli.mesh.volume import DEFAULT_BATCH

    assert decode_batch_size("cpu", 1024, 16, 4096, 4) == DEFAULT_BATCH  # the CPU: upstream's chunk
    # full-size geometry decoder in fp16: (12·1024 + 16·4096)·2 bytes a point; half of 8 GiB free
    per_point = (12 * 1024 + 16 * 4096) * 2
    assert decode_batch_size("cuda", 1024, 16, 4096, 2, free_bytes=8 << 30) == (4 << 30) // per_point
    assert decode_batch_size("cuda", 1024, 16, 4096, 2, free_bytes=1 << 20) == MIN_BATCH
    assert decode_batch_size("cuda", 64, 4, 32, 2, free_bytes=80 << 30) == MAX_BATCH


def test_tokens_parameter(base, tmp_path):
    """`RunParams.tokens` (library and tools/bench_tokens.py; not a CLI flag, rpg-tiny gains nothing from
    it): T latent tokens, T/2 inverted by default, `query_tokens` ≤ T."""
    res = run_pipeline(replace(base, tokens=16), tmp_path / "t", until="modulate")
    assert res.artifacts["modulate"]["z_noise"].shape[0] == 16
    assert res.artifacts["invert"]["z_inv"].shape[0] == 8
    with pytest.raises(InputError, match=r"--query-tokens: must be ≤ --tokens \(16\)"):
        replace(base, tokens=16, query_tokens=17).validate()
    with pytest.raises(InputError, match="--tokens: --init interp inverts half"):
        replace(base, tokens=15).validate()
