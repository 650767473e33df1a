"""Inference precision: which dtype a checkpoint runs in, and what stays in float32.

`--dtype auto | fp32 | bf16 | fp16` is resolved per checkpoint by `resolve_dtype`:

- `auto` on CUDA: fp16 (every CUDA GPU runs it; the fused attention kernels take it).
- `auto` on the CPU: the checkpoint's recorded `rpg.cpu_dtype` (config.json / config.yaml) when this CPU
  runs it natively (fp32 otherwise), else bf16 when the CPU has native bf16 matrix arithmetic, else fp32.
- bf16 / fp16 on a CPU need native arithmetic for it (x86 flags `avx512_bf16` / `amx_bf16` for bf16,
  `avx512_fp16` / `amx_fp16` for fp16; aarch64 `bf16` / `asimdhp`); without it torch would emulate the
  type, slower than fp32, so it is refused (`InputError`). CPU flags come from /proc/cpuinfo, or from
  the environment variable `RPG_CPU_FLAGS` (space or comma separated; empty = none) when set.
- bf16 on CUDA needs `torch.cuda.is_bf16_supported()`.

What a reduced dtype means (`apply_precision`, applied by the loaders): the weights of every linear,
convolution and embedding layer are held in that dtype and the activations between them are computed in
it. These stay in float32:

- normalisation layers (LayerNorm, RMSNorm, GroupNorm): float32 parameters, computed on float32 inputs,
  the result cast back to the model's dtype;
- the subtrees a model family names (`keep_fp32`): the MoE router of the DiT (logits, softmax, top-k),
  VGGT's camera / depth / point heads (upstream VGGT runs them with autocast off);
- non-persistent buffers and position features: Fourier features of point coordinates, the DiT's time
  sinusoid, RoPE tables, interpolated position embeddings (computed in float32, then cast);
- around the networks: point coordinates into the VAE, the ODE state and the classifier-free-guidance
  combination, the SDF grid, and every artifact written to the stage cache.

Attention's softmax runs inside `torch.nn.functional.scaled_dot_product_attention`, whose fused CPU and
CUDA kernels accumulate it in float32.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Optional, Union

import torch
from torch import nn

from rpg_cli.errors import InputError

DTYPES: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
"""Names accepted by `--dtype` (besides `auto`) and the torch dtypes they stand for."""
NAMES: dict[torch.dtype, str] = {v: k for k, v in DTYPES.items()}
CHOICES = ("auto", "fp32", "bf16", "fp16")
CPU_FLAGS_ENV = "RPG_CPU_FLAGS"

NATIVE_FLAGS: dict[str, tuple[str, ...]] = {
    "bf16": ("avx512_bf16", "amx_bf16", "bf16"),
    "fp16": ("avx512_fp16", "amx_fp16", "asimdhp"),
}
"""CPU flags (x86 /proc/cpuinfo `flags`, aarch64 `Features`) that mean native arithmetic in that dtype."""

NORM_TYPES: tuple[type, ...] = (nn.LayerNorm, nn.RMSNorm, nn.GroupNorm)

DeviceLike = Union[str, torch.device]


# --------------------------------------------------------------------------------------------- naming


def dtype_name(dtype: Union[str, torch.dtype]) -> str:
    """`torch.bfloat16` or "bf16" -> "bf16"; InputError for anything else."""
    if isinstance(dtype, torch.dtype):
        if dtype not in NAMES:
            raise InputError(f"--dtype: {dtype} is not supported; choose fp32, bf16 or fp16")
        return NAMES[dtype]
    name = str(dtype).strip().lower()
    if name not in DTYPES:
        raise InputError(f"--dtype: unknown dtype {dtype!r}; choose one of {', '.join(CHOICES)}")
    return name


def torch_dtype(dtype: Union[str, torch.dtype, None]) -> torch.dtype:
    """"bf16" / torch.bfloat16 / None (= float32) -> the torch dtype."""
    return torch.float32 if dtype is None else DTYPES[dtype_name(dtype)]


# --------------------------------------------------------------------------------------------- the CPU


def cpu_flags(flags: Optional[Iterable[str]] = None) -> frozenset[str]:
    """The CPU's feature flags: `flags` when given, else `$RPG_CPU_FLAGS` when set, else /proc/cpuinfo."""
    if flags is not None:
        return frozenset(str(f).lower() for f in flags)
    env = os.environ.get(CPU_FLAGS_ENV)
    if env is not None:
        return frozenset(f.lower() for f in env.replace(",", " ").split())
    return _proc_cpu_flags()


@lru_cache(maxsize=1)
def _proc_cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux: no detection, so no reduced dtype on the CPU unless RPG_CPU_FLAGS says so
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            return frozenset(value.lower().split())
    return frozenset()


def cpu_native(name: str, flags: Optional[Iterable[str]] = None) -> bool:
    """True when the CPU computes in `name` ("bf16", "fp16") natively; fp32 always."""
    name = dtype_name(name)
    if name == "fp32":
        return True
    return bool(cpu_flags(flags) & set(NATIVE_FLAGS[name]))


# --------------------------------------------------------------------------------------------- resolution


def resolve_dtype(
    requested: str = "auto",
    device: DeviceLike = "cpu",
    recorded: Optional[str] = None,
    flags: Optional[Iterable[str]] = None,
) -> str:
    """`--dtype` for one checkpoint on `device` -> "fp32" | "bf16" | "fp16" (see the module docstring).

    `recorded` is the checkpoint's `rpg.cpu_dtype` (None when it records none). Raises `InputError`
    for an unknown name or a dtype the device cannot run.
    """
    req = str(requested).strip().lower()
    if req not in CHOICES:
        raise InputError(f"--dtype: unknown dtype {requested!r}; choose one of {', '.join(CHOICES)}")
    dev = torch.device(device)
    if req != "auto":
        check_runnable(req, dev, flags)
        return req
    if dev.type == "cuda":
        name = "fp16"
    elif recorded is not None:
        name = dtype_name(recorded)
        if not cpu_native(name, flags):
            name = "fp32"
    else:
        name = "bf16" if cpu_native("bf16", flags) else "fp32"
    check_runnable(name, dev, flags)
    return name


def check_runnable(name: str, device: DeviceLike, flags: Optional[Iterable[str]] = None) -> None:
    """InputError (one line) when `device` cannot run `name`: a CPU without native arithmetic in it, a
    CUDA GPU without bf16, or a torch build whose kernels refuse it."""
    name = dtype_name(name)
    dev = torch.device(device)
    if name == "fp32":
        return
    if dev.type == "cpu":
        if not cpu_native(name, flags):
            wanted = " or ".join(f for f in NATIVE_FLAGS[name] if "_" in f)
            raise InputError(
                f"--dtype {name}: this CPU has no native {name} arithmetic (no {wanted} flag); torch would "
                f"emulate it, slower than fp32. Use --dtype fp32 (or auto)"
            )
    elif dev.type == "cuda":
        if name == "bf16" and not torch.cuda.is_bf16_supported():
            raise InputError("--dtype bf16: this CUDA GPU has no bfloat16 support; use --dtype fp16 (or auto)")
    else:
        raise InputError(f"--dtype {name}: not supported on device {dev.type!r} (cpu or cuda)")
    problem = _probe(name, str(dev))
    if problem:
        raise InputError(f"--dtype {name}: this torch build cannot run {name} on {dev.type} ({problem})")


@lru_cache(maxsize=8)
def _probe(name: str, device: str) -> str:
    """'' when the ops the models use run in `name` on `device`, else the error text."""
    dt = DTYPES[name]
    try:
        x = torch.ones(1, 2, 4, 8, dtype=dt, device=device)
        w = torch.ones(8, 8, dtype=dt, device=device)
        y = torch.nn.functional.linear(x, w)
        torch.nn.functional.scaled_dot_product_attention(y, y, y)
        torch.nn.functional.conv2d(torch.ones(1, 2, 4, 4, dtype=dt, device=device), torch.ones(2, 2, 1, 1, dtype=dt, device=device))
        torch.nn.functional.gelu(y)
    except (RuntimeError, NotImplementedError) as e:  # pragma: no cover - depends on the torch build
        return " ".join(str(e).split())[:160]
    return ""


# --------------------------------------------------------------------------------------------- modules

KeepFp32 = Callable[[str, nn.Module], bool]
"""`(qualified name, module) -> True` for a subtree that runs entirely in float32."""


def fp32_islands(model: nn.Module, keep_fp32: Optional[KeepFp32] = None) -> list[tuple[str, nn.Module, bool]]:
    """The float32 parts of `model`: `(name, module, cast_back)`, outermost only.

    Subtrees chosen by `keep_fp32` (cast_back False: their float32 outputs go on as they are) and every
    normalisation layer outside them (cast_back True: the result returns to the model's dtype).
    """
    out: list[tuple[str, nn.Module, bool]] = []
    covered: list[str] = []
    for name, m in model.named_modules():
        if any(name == c or name.startswith(c + ".") for c in covered):
            continue
        if keep_fp32 is not None and name and keep_fp32(name, m):
            out.append((name, m, False))
            covered.append(name)
        elif isinstance(m, NORM_TYPES):
            out.append((name, m, True))
            covered.append(name)
    return out


def state_dtypes(
    model: nn.Module, dtype: Union[str, torch.dtype], keep_fp32: Optional[KeepFp32] = None
) -> dict[str, torch.dtype]:
    """The dtype every state-dict entry of `model` is loaded in (works on a meta-device model)."""
    dt = torch_dtype(dtype)
    keys = list(model.state_dict().keys())
    if dt == torch.float32:
        return {k: torch.float32 for k in keys}
    prefixes = [name + "." for name, _, _ in fp32_islands(model, keep_fp32)]
    return {k: (torch.float32 if any(k.startswith(p) for p in prefixes) else dt) for k in keys}


def _to_float32(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.float() if obj.is_floating_point() and obj.dtype != torch.float32 else obj
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_float32(o) for o in obj)
    if isinstance(obj, dict):
        return {k: _to_float32(v) for k, v in obj.items()}
    return obj


def _upcast_inputs(module: nn.Module, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
    return _to_float32(args), _to_float32(kwargs)


def apply_precision(
    model: nn.Module, dtype: Union[str, torch.dtype], keep_fp32: Optional[KeepFp32] = None
) -> nn.Module:
    """Make a model whose parameters are already in `state_dtypes(model, dtype, keep_fp32)` run as the
    module docstring says: float32 islands upcast their floating inputs, normalisation layers cast their
    result back to `dtype`. A float32 model is left untouched (no hooks). Returns `model`; its
    `rpg_dtype` attribute names the dtype ("fp32", "bf16", "fp16")."""
    dt = torch_dtype(dtype)
    model.rpg_dtype = NAMES[dt]
    if dt == torch.float32:
        return model
    for _, m, cast_back in fp32_islands(model, keep_fp32):
        m.register_forward_pre_hook(_upcast_inputs, with_kwargs=True)
        if cast_back:
            m.register_forward_hook(lambda _m, _a, out, _dt=dt: out.to(_dt) if isinstance(out, torch.Tensor) else out)
    return model


def cast_model(
    model: nn.Module, dtype: Union[str, torch.dtype], keep_fp32: Optional[KeepFp32] = None,
    device: Optional[DeviceLike] = None,
) -> nn.Module:
    """An already-built float32 model held as the loaders would load it in `dtype` (parameters per
    `state_dtypes`, buffers untouched) and on `device`; then `apply_precision`. Returns `model`."""
    plan = state_dtypes(model, dtype, keep_fp32)
    state = model.state_dict()
    model.load_state_dict({k: v.to(dtype=plan[k] if v.is_floating_point() else v.dtype) for k, v in state.items()},
                          strict=True, assign=True)
    if device is not None:
        model.to(device)  # moves parameters and buffers, keeps their dtypes
    return apply_precision(model, dtype, keep_fp32)


def model_dtype(model: nn.Module) -> str:
    """The dtype name `apply_precision` recorded ("fp32" for a model it never saw)."""
    return getattr(model, "rpg_dtype", "fp32")


def dtype_names(mapping: Mapping[str, torch.dtype]) -> dict[str, str]:
    """For reports: {key: "bf16"} from {key: torch.bfloat16}."""
    return {k: NAMES.get(v, str(v)) for k, v in mapping.items()}
