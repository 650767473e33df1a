"""Read what the stages need to know of a shape model from its `config.yaml`, without loading weights.

Cache keys must be computable for a fully cached rerun without loading any network, so the token
count, channels, point count and image size come from the configuration file alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml

from rpg_cli.errors import WeightsError
from rpg_cli.stages.common import SHAPE_SUBFOLDER, StageContext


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
    decode_band: float = 0.95
    """|field| below which hierarchical decoding refines a cell (upstream 0.95, in the field's units)."""


def shape_config(ctx: StageContext) -> ShapeConfigSummary:
    return read_shape_config(str(ctx.shape_folder))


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
            decode_band=float(rpg.get("decode_band", 0.95)),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise WeightsError(f"{path}: not a Hunyuan3D-2.1 config (missing {e})") from None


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


def recon_config(ctx: StageContext) -> ReconConfigSummary:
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
    )


def _points_from(value: Any, path: Path) -> str:
    v = "depth" if value is None else str(value)
    if v not in ("depth", "point_head"):
        raise WeightsError(f"{path}: rpg.points_from must be depth or point_head, got {value!r}")
    return v
