"""Read what the stages need to know of the models from their config files, without loading weights.

Cache keys must be computable for a fully cached rerun without loading any network, so the token
count, channels, point count, image size and the dtype each checkpoint runs in come from the
configuration files alone.

Imports nothing of `stages/` at run time (`stages.common` uses it to resolve dtypes).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from rpg_cli.errors import WeightsError

if TYPE_CHECKING:  # annotations only
    from rpg_cli.stages.common import StageContext

SHAPE_SUBFOLDER = "hunyuan3d-dit-v2-1"
CPU_DTYPES = ("fp32", "bf16", "fp16")


@dataclass(frozen=True)
class ShapeConfigSummary:
    num_latents: int
    embed_dim: int
    pc_size: int
    point_feats: int
    scale_factor: float
    image_size: int
    max_views: int
    multiview: bool
    guidance: float = 5.0
    """Recommended classifier-free guidance scale (Hunyuan3D-2.1: 5.0)."""
    decode_band: float | None = 0.95
    """|field| below which hierarchical decoding refines a cell (upstream 0.95, in the field's units); None
    (`decode_band: null`): the sign-change test alone, for a field that saturates away from the surface."""
    cpu_dtype: str | None = None
    """`rpg.cpu_dtype`: the dtype `--dtype auto` picks on a CPU that runs it natively (None: none recorded)."""
    candidates: int = 1
    """`rpg.candidates`: samples a run with input views chooses among by their silhouettes (`--candidates`)."""
    silhouette_fit_steps: int = 0
    """`rpg.silhouette_fit_steps`: steps fitting the extracted sample to the silhouettes (`--fit-steps`)."""


def shape_config(ctx: "StageContext") -> ShapeConfigSummary:
    return read_shape_config(str(ctx.shape_folder))


def latent_tokens(ctx: "StageContext") -> int:
    """Latent tokens T of this run: `--tokens`, else the VAE's `num_latents` (the DiT has no positional
    embedding, so any T runs; fewer is faster and coarser)."""
    t = getattr(ctx.params, "tokens", None)
    return int(t) if t else shape_config(ctx).num_latents


@lru_cache(maxsize=8)
def read_shape_config(folder: str) -> ShapeConfigSummary:
    path = Path(folder) / SHAPE_SUBFOLDER / "config.yaml"
    if not Path(folder).is_dir():
        raise WeightsError(f"{folder}: shape weights folder not found (expected {SHAPE_SUBFOLDER}/config.yaml inside, the Hunyuan3D-2.1 layout)")
    if not path.is_file():
        raise WeightsError(
            f"{path}: missing; a shape-model folder holds {SHAPE_SUBFOLDER}/config.yaml and "
            f"{SHAPE_SUBFOLDER}/model.safetensors (or model.fp16.ckpt), the Hunyuan3D-2.1 layout"
        )
    try:
        cfg = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise WeightsError(f"{path}: unreadable YAML ({e})") from None
    try:
        vae = cfg["vae"]["params"]
        rpg: dict[str, Any] = cfg.get("rpg") or {}
        cond = (cfg.get("conditioner") or {}).get("params") or {}
        image_size = int(rpg.get("image_size") or _find(cond, "image_size") or 518)
        return ShapeConfigSummary(
            num_latents=int(vae["num_latents"]),
            embed_dim=int(vae["embed_dim"]),
            pc_size=int(vae.get("pc_size", 81920)),
            point_feats=int(vae.get("point_feats", 4)),
            scale_factor=float(vae.get("scale_factor", 1.0)),
            image_size=image_size,
            max_views=int(rpg.get("max_views", 1)),
            multiview=bool(rpg.get("multiview", False)),
            guidance=float(rpg.get("guidance", 5.0)),
            decode_band=_decode_band(rpg.get("decode_band", 0.95), path),
            cpu_dtype=_cpu_dtype(rpg.get("cpu_dtype"), path),
            candidates=_candidates(rpg.get("candidates", 1), path),
            silhouette_fit_steps=_fit_steps(rpg.get("silhouette_fit_steps", 0), path),
        )
    except WeightsError:  # already names the file and the field
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise WeightsError(f"{path}: not a Hunyuan3D-2.1 config (missing {e})") from None


def _decode_band(value: Any, path: Path) -> float | None:
    """`rpg.decode_band`: a positive number, or null for the sign-change test alone."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise WeightsError(f"{path}: rpg.decode_band must be a positive number or null, got {value!r}")
    return float(value)


def _bounded_int(value: Any, path: Path, name: str, lo: int, hi: int) -> int:
    """`rpg.<name>`: an integer (not a bool) in lo..hi, else a WeightsError naming the file and the field."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise WeightsError(f"{path}: rpg.{name} must be an integer in {lo}..{hi}, got {value!r}")
    return value


def _candidates(value: Any, path: Path) -> int:
    """`rpg.candidates`: an integer in 1..16."""
    return _bounded_int(value, path, "candidates", 1, 16)


def _fit_steps(value: Any, path: Path) -> int:
    """`rpg.silhouette_fit_steps`: an integer in 0..1000."""
    return _bounded_int(value, path, "silhouette_fit_steps", 0, 1000)


def _find(d: Any, key: str) -> Any:
    if isinstance(d, dict):
        if key in d:
            return d[key]
        for v in d.values():
            r = _find(v, key)
            if r is not None:
                return r
    return None


@dataclass(frozen=True)
class ReconConfigSummary:
    kind: str
    image_size: int
    max_views: int
    preprocess_mode: str
    points_from: str = "depth"
    cpu_dtype: str | None = None
    """`rpg.cpu_dtype` of `config.json` (see `ShapeConfigSummary.cpu_dtype`)."""
    mask_refine: str = "none"
    """`rpg.mask_refine`: the recommended test-time use of the masks (none | cameras | carve | hull)."""
    mask_refine_one_view: str | None = None
    """The recommendation for runs of a single view, where it differs (`rpg.mask_refine` given as
    `{"views": ..., "one_view": ...}`); None: `mask_refine` for every view count."""


def recon_config(ctx: "StageContext") -> ReconConfigSummary:
    return read_recon_config(str(ctx.recon_folder), ctx.params.recon_kind)


@lru_cache(maxsize=8)
def read_recon_config(folder: str, kind_override: str | None = None) -> ReconConfigSummary:
    """`config.json` of a VGGT-layout folder; without one the folder is taken as facebook/VGGT-1B."""
    import json

    root = Path(folder)
    if not root.is_dir():
        raise WeightsError(f"{root}: reconstruction weights folder not found (expected config.json + model.safetensors, the facebook/VGGT-1B layout)")
    path = root / "config.json"
    cfg: dict[str, Any] = {}
    if path.is_file():
        try:
            cfg = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise WeightsError(f"{path}: unreadable JSON ({e})") from None
    rpg = cfg.get("rpg") or {}
    kind = kind_override or rpg.get("kind") or "vggt"
    if kind not in ("ca-vggt", "vggt"):
        raise WeightsError(f"{path}: unknown model kind {kind!r} (expected ca-vggt or vggt)")
    return ReconConfigSummary(
        kind=kind,
        image_size=int(rpg.get("image_size") or cfg.get("img_size") or 518),
        max_views=int(rpg.get("max_views") or 64),
        preprocess_mode=str(rpg.get("preprocess_mode") or "crop"),
        points_from=_points_from(rpg.get("points_from"), path),
        cpu_dtype=_cpu_dtype(rpg.get("cpu_dtype"), path),
        **_mask_refine(rpg.get("mask_refine"), path),
    )


def _mask_refine(value: Any, path: Path) -> dict[str, str | None]:
    """`rpg.mask_refine`: a mode for every run, or `{"views": mode, "one_view": mode}` (runs of one image)."""
    modes = ("none", "cameras", "carve", "hull")

    def mode(v: Any) -> str:
        v = "none" if v is None else v
        if not isinstance(v, str) or v not in modes:
            raise WeightsError(f"{path}: rpg.mask_refine must be none, cameras, carve or hull (or an object "
                               f'{{"views": ..., "one_view": ...}} of them), got {value!r}')
        return v

    if isinstance(value, dict):
        if set(value) - {"views", "one_view"}:
            mode(value)  # the error above, naming the object
        return {"mask_refine": mode(value.get("views")),
                "mask_refine_one_view": mode(value["one_view"]) if "one_view" in value else None}
    return {"mask_refine": mode(value), "mask_refine_one_view": None}


def _points_from(value: Any, path: Path) -> str:
    v = "depth" if value is None else str(value)
    if v not in ("depth", "point_head"):
        raise WeightsError(f"{path}: rpg.points_from must be depth or point_head, got {value!r}")
    return v


def _cpu_dtype(value: Any, path: Path) -> str | None:
    if value is None:
        return None
    v = str(value).strip().lower()
    if v not in CPU_DTYPES:
        raise WeightsError(f"{path}: rpg.cpu_dtype must be one of {', '.join(CPU_DTYPES)}, got {value!r}")
    return v


def resolved_dtype(ctx: "StageContext", which: str) -> str:
    """The dtype ("fp32" | "bf16" | "fp16") the shape or recon checkpoint of this run runs in: `--dtype`
    (`ctx.params.dtype`, default auto) resolved on `ctx.device` with the checkpoint's `rpg.cpu_dtype`
    (`rpg_cli.models.precision.resolve_dtype`). InputError for a dtype the device cannot run."""
    from rpg_cli.models.precision import resolve_dtype

    recorded = shape_config(ctx).cpu_dtype if which == "shape" else recon_config(ctx).cpu_dtype
    return resolve_dtype(getattr(ctx.params, "dtype", "auto"), ctx.device, recorded)
