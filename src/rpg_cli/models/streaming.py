"""Read weights files tensor by tensor, into the dtype each parameter is loaded in.

Both formats the official checkpoints use are read without ever holding a second full copy:

- `.safetensors`: `safe_open` (memory-mapped) for at most `chunk_bytes` of tensors at a time, closed in
  between, so at most one chunk of the file is mapped;
- torch zip files (`.ckpt`, `.pt`): `torch.load(mmap=True, weights_only=True)`, reopened for every
  chunk. A memory-mapped file's pages that were read count in the process's resident memory until the
  mapping goes, and torch keeps one mapping of the whole file alive while any tensor of that load
  lives, so each chunk's load (all of its tensors) is dropped before the next is opened. Legacy
  (non-zip) torch files cannot be mapped and are read whole, once.

Each source tensor is copied into a fresh tensor of its target dtype (and device) and released at once.
Names are flat: a torch file's nested dicts are joined with "." (`{"model": {"x.w": t}}` -> `model.x.w`).
"""

from __future__ import annotations

import math
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Optional, Union

import torch

from rpg_cli.errors import WeightsError

CHUNK_BYTES = 256 << 20
"""Source bytes read per opening of the file (the most of it mapped at once)."""

_ST_DTYPES = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
    "BOOL": torch.bool,
}


@dataclass(frozen=True)
class TensorMeta:
    """Shape and dtype of a stored tensor whose data was not read (`dtype` a torch dtype, or the file's
    own code for a type torch does not name here)."""

    shape: tuple[int, ...]
    dtype: Union[torch.dtype, str]

    @property
    def numel(self) -> int:
        return int(math.prod(self.shape))

    @property
    def nbytes(self) -> int:
        size = self.dtype.itemsize if isinstance(self.dtype, torch.dtype) else 4
        return self.numel * size


def is_safetensors(path: Path) -> bool:
    return Path(path).suffix == ".safetensors"


# --------------------------------------------------------------------------------------------- index


def read_index(path: Union[str, Path], hint: str = "") -> dict[str, TensorMeta]:
    """Flat name -> `TensorMeta` of every tensor in a weights file, reading no tensor data.

    Raises `WeightsError` naming the file (and ending with `hint`, the expected layout) when it is
    missing, unreadable, refused by `weights_only`, not a dict, or holds non-tensor entries.
    """
    path = Path(path)
    tail = f"; {hint}" if hint else ""
    if not path.is_file():
        raise WeightsError(f"{path}: file not found{tail}")
    if is_safetensors(path):
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                out = {}
                for k in f.keys():
                    s = f.get_slice(k)
                    code = s.get_dtype()
                    out[k] = TensorMeta(tuple(int(d) for d in s.get_shape()), _ST_DTYPES.get(code, code))
                return out
        except (SafetensorError, OSError, ValueError) as e:
            raise WeightsError(f"{path}: cannot be read as a safetensors file ({' '.join(str(e).split())}){tail}") from None
    obj, _ = _torch_open(path, tail)
    try:
        return {k: TensorMeta(tuple(t.shape), t.dtype) for k, t in _flatten(obj, path, tail).items()}
    finally:
        del obj


def _torch_open(path: Path, tail: str) -> tuple[Any, bool]:
    """(the loaded object, memory-mapped?)."""
    errors = (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError, OSError, TypeError)
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True), True
    except errors:
        pass
    try:  # a legacy (non-zip) torch file cannot be memory-mapped: read whole
        return torch.load(path, map_location="cpu", weights_only=True), False
    except errors as e:
        raise WeightsError(f"{path}: cannot be read as a weights-only checkpoint ({type(e).__name__}){tail}") from None


def _flatten(obj: Any, path: Path, tail: str) -> dict[str, torch.Tensor]:
    if not isinstance(obj, dict):
        raise WeightsError(f"{path}: holds a {type(obj).__name__}, not a state dict{tail}")
    out: dict[str, torch.Tensor] = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            name = f"{prefix}{k}"
            if isinstance(v, dict) and isinstance(k, str):
                walk(v, name + ".")
            elif isinstance(k, str) and isinstance(v, torch.Tensor):
                out[name] = v
            else:
                raise WeightsError(f"{path}: entry {name!s} is a {type(v).__name__}, not a tensor{tail}")

    walk(obj, "")
    return out


# --------------------------------------------------------------------------------------------- reading


def stream_tensors(
    path: Union[str, Path],
    wanted: Mapping[str, torch.dtype],
    device: Union[str, torch.device] = "cpu",
    chunk_bytes: int = CHUNK_BYTES,
    hint: str = "",
    on_tensor: Optional[Callable[[str], None]] = None,
) -> dict[str, torch.Tensor]:
    """Read the tensors named in `wanted` (flat names, in that order) -> {name: tensor in `wanted[name]`
    dtype on `device`}, each a fresh copy; at most `chunk_bytes` of source tensors are open at a time.

    Non-floating tensors keep their dtype. `on_tensor(name)` is called after each tensor is copied and
    its source released (tests look at the process's mappings there).
    """
    path = Path(path)
    tail = f"; {hint}" if hint else ""
    names = list(wanted)
    out: dict[str, torch.Tensor] = {}
    for group in _chunks(path, names, chunk_bytes, tail):
        for name, src in _open_group(path, group, tail):
            out[name] = _convert(src, wanted[name], device)
            del src
            if on_tensor is not None:
                on_tensor(name)
    return out


def _convert(src: torch.Tensor, dtype: torch.dtype, device: Union[str, torch.device]) -> torch.Tensor:
    target = dtype if src.is_floating_point() else src.dtype
    return src.to(device=device, dtype=target, copy=True)


def _chunks(path: Path, names: list[str], chunk_bytes: int, tail: str) -> Iterator[list[str]]:
    index = read_index(path, tail.removeprefix("; "))
    if not is_safetensors(path) and not zipfile.is_zipfile(path):
        chunk_bytes = 1 << 62  # a legacy torch file is read whole anyway: read it once
    missing = [n for n in names if n not in index]
    if missing:
        raise WeightsError(f"{path}: has no tensor {missing[0]}{tail}")
    group: list[str] = []
    size = 0
    for n in names:
        group.append(n)
        size += index[n].nbytes
        if size >= chunk_bytes:
            yield group
            group, size = [], 0
    if group:
        yield group


def _open_group(path: Path, group: list[str], tail: str) -> Iterator[tuple[str, torch.Tensor]]:
    """Yield (name, source tensor) for `group`, the file opened for this group alone."""
    if is_safetensors(path):
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                for n in group:
                    yield n, f.get_tensor(n)
        except (SafetensorError, OSError) as e:
            raise WeightsError(f"{path}: cannot be read as a safetensors file ({' '.join(str(e).split())}){tail}") from None
        return
    obj, _mapped = _torch_open(path, tail)
    flat = _flatten(obj, path, tail)
    del obj
    for n in group:
        t = flat.pop(n)
        yield n, t
        del t
    flat.clear()  # the last reference to this load's tensors: its mapping goes with them
