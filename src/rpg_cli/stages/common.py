"""What every stage shares: its output type, the run context (devices, lazily loaded models)."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from rpg_cli.errors import WeightsError
from rpg_cli.stages.model_configs import SHAPE_SUBFOLDER  # noqa: F401  (re-exported)

WEIGHTS_ROOT = Path(__file__).resolve().parents[1] / "weights"
DEFAULT_SHAPE_WEIGHTS = WEIGHTS_ROOT / "rpg-tiny"
DEFAULT_RECON_WEIGHTS = WEIGHTS_ROOT / "rpg-tiny" / "ca-vggt"

_WEIGHT_SUFFIXES = (".safetensors", ".ckpt", ".pt", ".pth", ".bin", ".yaml", ".json")


@dataclass
class StageOutput:
    """A stage's result: the arrays of its artifact, network evaluations, small JSON metadata."""

    arrays: dict[str, np.ndarray]
    nfe: int = 0
    meta: dict[str, Any] = field(default_factory=dict)


def weights_identity(folder: str | os.PathLike) -> str:
    """A digest identifying a weights folder's content (for cache keys), without loading a model.

    Small files are hashed whole; files over 64 MiB by size + their first and last 4 MiB (official
    checkpoints are several GB: hashing them whole on every run would cost more than the run).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise WeightsError(f"{folder}: weights folder not found")
    h = hashlib.sha256()
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix in _WEIGHT_SUFFIXES)
    for p in files:
        size = p.stat().st_size
        h.update(f"{p.relative_to(folder)}:{size}:".encode())
        with open(p, "rb") as f:
            if size <= 64 << 20:
                h.update(f.read())
            else:
                h.update(f.read(4 << 20))
                f.seek(size - (4 << 20))
                h.update(f.read())
    return h.hexdigest()[:16]


@dataclass
class StageContext:
    """Per-run state handed to every stage: parameters, device, lazily loaded models, progress."""

    params: Any
    device: str = "cpu"
    on_event: Callable[[str, str, Mapping[str, Any]], None] = lambda *a: None
    _shape_model: Any = None
    _recon_model: Any = None
    _identities: dict[str, str] = field(default_factory=dict)
    _dtypes: dict[tuple, str] = field(default_factory=dict)
    model_events: list[tuple[str, str, str]] = field(default_factory=list)
    """("load" | "release", "shape" | "recon", dtype) in the order they happened (tests count loads)."""

    # -- weights folders -------------------------------------------------------------------------
    @property
    def shape_folder(self) -> Path:
        return Path(self.params.weights) if self.params.weights else DEFAULT_SHAPE_WEIGHTS

    @property
    def recon_folder(self) -> Path:
        return Path(self.params.recon_weights) if self.params.recon_weights else DEFAULT_RECON_WEIGHTS

    def identity(self, which: str) -> str:
        if which not in self._identities:
            folder = self.shape_folder if which == "shape" else self.recon_folder
            self._identities[which] = weights_identity(folder)
        return self._identities[which]

    def dtype(self, which: str) -> str:
        """The dtype ("fp32" | "bf16" | "fp16") the "shape" or "recon" checkpoint runs in: `--dtype`
        resolved per checkpoint from its config (no weights read; part of network stages' keys)."""
        key = (which, getattr(self.params, "dtype", "auto"), str(self.device),
               str(self.shape_folder if which == "shape" else self.recon_folder))
        if key not in self._dtypes:
            from rpg_cli.stages.model_configs import resolved_dtype

            self._dtypes[key] = resolved_dtype(self, which)
        return self._dtypes[key]

    # -- models ----------------------------------------------------------------------------------
    # One network family in memory at a time: loading one releases the other, so the peak is the
    # larger model, not the sum (a full-size run: VGGT-1B is freed before the 3.7 B shape stack loads).

    def shape_model(self):
        """The Hunyuan3D-2.1-layout shape model bundle (VAE, DiT, conditioner), loaded once."""
        if self._shape_model is None:
            from rpg_cli.models.hunyuan.loader import from_pretrained

            self.release("recon")
            dtype = self.dtype("shape")
            self._shape_model = from_pretrained(self.shape_folder, device=self.device, dtype=dtype)
            self.model_events.append(("load", "shape", dtype))
        return self._shape_model

    def recon_model(self):
        """The VGGT-layout reconstruction model, loaded once."""
        if self._recon_model is None:
            from rpg_cli.models.vggt import from_pretrained

            self.release("shape")
            dtype = self.dtype("recon")
            self._recon_model = from_pretrained(self.recon_folder, kind=self.params.recon_kind, device=self.device,
                                                dtype=dtype)
            self.model_events.append(("load", "recon", dtype))
        return self._recon_model

    def release(self, which: str) -> None:
        """Drop the "shape" or "recon" model (if loaded) and give its memory back."""
        attr = "_shape_model" if which == "shape" else "_recon_model"
        model = getattr(self, attr)
        if model is None:
            return
        dtype = getattr(model, "dtype", None) or getattr(model, "rpg_dtype", "fp32")
        setattr(self, attr, None)
        del model
        import gc

        gc.collect()
        if str(self.device).startswith("cuda"):
            import torch

            torch.cuda.empty_cache()
        self.model_events.append(("release", which, str(dtype)))

    def progress(self, stage: str, completed: int, total: int) -> None:
        from rpg_cli.cache import failpoint

        failpoint(f"progress:{stage}")
        self.on_event(stage, "progress", {"completed": completed, "total": total})
