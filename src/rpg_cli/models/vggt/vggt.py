"""Matches facebookresearch/vggt/vggt/models/vggt.py@e569633 (keys `aggregator.*`, `camera_head.*`,
`depth_head.*`, `point_head.*`; checkpoints' `track_head.*` are ignored when loading).

VGGT top model: aggregator + camera / depth / point heads (the track head is not built).

`config.json` layout read by `VGGT.from_config` / `from_pretrained` (every key optional; an empty or
absent config is full-size VGGT-1B):

    {
      "img_size": 518, "patch_size": 14, "embed_dim": 1024,        # upstream VGGT constructor scalars
      "enable_camera": true, "enable_depth": true, "enable_point": true, "enable_track": false,
      "aggregator": {<Aggregator kwargs>},                        # overrides the scalars above
      "aggregator.patch_embed": {<DinoVisionTransformer kwargs>}, # custom ViT -> patch_embed = "dinov2"
      "camera_head": {<CameraHead kwargs>},
      "depth_head": {<DPTHead kwargs>}, "point_head": {<DPTHead kwargs>},
      "rpg": {"kind": "vggt" | "ca-vggt", "max_views": 8, "image_size": 518}
    }

Each part section is either the kwargs dict itself or `{"class": ..., "kwargs": {...}}` (the layout of
`golden/vggt_tiny.json`, which therefore loads as is). `enable_track` is accepted and ignored.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from rpg_cli.errors import InputError, WeightsError
from rpg_cli.models.precision import apply_precision, state_dtypes, torch_dtype
from rpg_cli.models.streaming import CHUNK_BYTES, read_index, stream_tensors
from rpg_cli.models.vggt.aggregator import Aggregator
from rpg_cli.models.vggt.heads.camera_head import CameraHead
from rpg_cli.models.vggt.heads.dpt_head import DPTHead
from rpg_cli.models.vggt.pose_enc import pose_encoding_to_extri_intri

KINDS = ("vggt", "ca-vggt")
WEIGHT_FILES = ("model.safetensors", "model.pt")
_LAYOUT_HINT = ("expected the facebook/VGGT-1B layout: model.safetensors or model.pt (a plain state dict "
                "with aggregator.*, camera_head.*, depth_head.*, point_head.* keys) and optional config.json")


def _section(cfg: dict, name: str) -> dict:
    part = cfg.get(name) or {}
    if not isinstance(part, dict):
        raise ValueError(f"config section {name!r} must be a mapping")
    part = part.get("kwargs", part) if "class" in part or "kwargs" in part else part
    return copy.deepcopy(dict(part))


class VGGT(nn.Module):
    """VGGT-1B-compatible model (also CA-VGGT, which has the same layout and predicts in the canonical cube).

    Constructor: the upstream scalars (`img_size`, `patch_size`, `embed_dim`, `enable_*`) build the
    full-size parts; `aggregator_kwargs`, `camera_head_kwargs`, `depth_head_kwargs`, `point_head_kwargs`
    override them per part (upstream keyword names). A disabled head is None.
    """

    def __init__(self, img_size: int = 518, patch_size: int = 14, embed_dim: int = 1024,
                 enable_camera: bool = True, enable_point: bool = True, enable_depth: bool = True,
                 enable_track: bool = False, aggregator_kwargs: dict | None = None,
                 camera_head_kwargs: dict | None = None, depth_head_kwargs: dict | None = None,
                 point_head_kwargs: dict | None = None) -> None:
        super().__init__()
        agg = dict(img_size=img_size, patch_size=patch_size, embed_dim=embed_dim)
        agg.update(aggregator_kwargs or {})
        self.aggregator = Aggregator(**agg)
        dim_in = 2 * int(agg["embed_dim"])
        psz = int(agg["patch_size"])
        self.camera_head = CameraHead(**{"dim_in": dim_in, **(camera_head_kwargs or {})}) if enable_camera else None
        self.point_head = DPTHead(**{"dim_in": dim_in, "patch_size": psz, "output_dim": 4, "activation": "inv_log",
                                     "conf_activation": "expp1", **(point_head_kwargs or {})}) if enable_point else None
        self.depth_head = DPTHead(**{"dim_in": dim_in, "patch_size": psz, "output_dim": 2, "activation": "exp",
                                     "conf_activation": "expp1", **(depth_head_kwargs or {})}) if enable_depth else None
        self.track_head = None
        self.patch_size = psz
        self.kind = "vggt"
        self.rpg_config: dict[str, Any] = {"kind": "vggt", "max_views": 8, "image_size": int(agg["img_size"])}
        self.config: dict[str, Any] = {"img_size": img_size, "patch_size": patch_size, "embed_dim": embed_dim}
        self.weights_path: Path | None = None
        self._weights_sha: str | None = None

    # ------------------------------------------------------------------ config
    @classmethod
    def from_config(cls, config: dict | None = None) -> "VGGT":
        """Build from the `config.json` layout in the module docstring (None / {} = VGGT-1B)."""
        cfg = dict(config or {})
        agg = {k: cfg[k] for k in ("img_size", "patch_size", "embed_dim") if k in cfg}
        agg.update(_section(cfg, "aggregator"))
        vit = _section(cfg, "aggregator.patch_embed") or agg.pop("patch_embed_kwargs", None)
        if vit:
            agg["patch_embed"] = "dinov2"
            agg["patch_embed_kwargs"] = vit
        model = cls(enable_camera=bool(cfg.get("enable_camera", True)),
                    enable_point=bool(cfg.get("enable_point", True)),
                    enable_depth=bool(cfg.get("enable_depth", True)),
                    aggregator_kwargs=agg,
                    camera_head_kwargs=_section(cfg, "camera_head"),
                    depth_head_kwargs=_section(cfg, "depth_head"),
                    point_head_kwargs=_section(cfg, "point_head"))
        rpg = dict(cfg.get("rpg") or {})
        kind = rpg.get("kind", "vggt")
        if kind not in KINDS:
            raise ValueError(f"rpg.kind must be one of {KINDS}, got {kind!r}")
        model.kind = kind
        model.rpg_config.update(rpg)
        model.rpg_config["kind"] = kind
        model.config = copy.deepcopy(cfg)
        return model

    # ------------------------------------------------------------------ forward
    def needed_layers(self) -> set[int]:
        """Aggregator layers the enabled heads read (the camera head reads the last one)."""
        depth = self.aggregator.depth
        layers: set[int] = set()
        if self.camera_head is not None:
            layers.add(depth - 1)
        for head in (self.depth_head, self.point_head):
            if head is not None:
                layers.update(i % depth for i in head.intermediate_layer_idx)
        return layers

    def forward(self, images: torch.Tensor) -> dict[str, Any]:
        """Predict cameras, depth and point maps.

        Args:
            images: `[S, 3, H, W]` or `[B, S, 3, H, W]`, RGB in [0, 1] (not normalised; ImageNet
                normalisation happens inside), H and W multiples of 14. Frame 0 is the reference frame.

        Returns (B added when the input was 4-D), present when the head is enabled:
            pose_enc `[B, S, 9]`: t (3), quaternion XYZW (4), fov_h, fov_w (radians) of the camera-from-world
                pose, OpenCV axes (x right, y down, z forward).
            pose_enc_list: list of 4 `[B, S, 9]`, one per refinement iteration (last = pose_enc).
            extrinsic `[B, S, 3, 4]` camera-from-world [R | t], intrinsic `[B, S, 3, 3]` in pixels of the
                H × W input (principal point (W/2, H/2)): pose_enc decoded.
            depth `[B, S, H, W, 1]` > 0: z-depth in each frame's camera; depth_conf `[B, S, H, W]` in (1, ∞).
            world_points `[B, S, H, W, 3]`; world_points_conf `[B, S, H, W]` in (1, ∞). Higher conf = more reliable.
        World frame: for kind "vggt" (VGGT-1B) the first camera's frame at a normalised, arbitrary scale;
        for kind "ca-vggt" the object-canonical cube [-1, 1]³, Y-up.
        """
        if images.dim() == 4:
            images = images.unsqueeze(0)
        if images.dim() != 5 or images.shape[2] != 3:
            raise InputError(f"images must be [S, 3, H, W] or [B, S, 3, H, W], got {list(images.shape)}")
        h, w = images.shape[-2:]
        if h % self.patch_size or w % self.patch_size:
            raise InputError(f"image size {h}x{w} is not a multiple of the patch size {self.patch_size}")
        tokens, psi = self.aggregator(images, keep_layers=sorted(self.needed_layers()))
        out: dict[str, Any] = {}
        with torch.autocast(device_type=images.device.type, enabled=False):
            if self.camera_head is not None:
                poses = self.camera_head(tokens)
                out["pose_enc"] = poses[-1]
                out["pose_enc_list"] = poses
                out["extrinsic"], out["intrinsic"] = pose_encoding_to_extri_intri(poses[-1], (h, w))
            if self.depth_head is not None:
                out["depth"], out["depth_conf"] = self.depth_head(tokens, images=images, patch_start_idx=psi)
            if self.point_head is not None:
                out["world_points"], out["world_points_conf"] = self.point_head(tokens, images=images,
                                                                                patch_start_idx=psi)
        return out

    # ------------------------------------------------------------------ weights
    @property
    def weights_identity(self) -> str:
        """sha256 hex digest of the loaded weight file (cache keys); of the state dict if built in memory."""
        if self._weights_sha is None:
            if self.weights_path is not None:
                self._weights_sha = file_sha256(self.weights_path)
            else:
                h = hashlib.sha256()
                for k, v in sorted(self.state_dict().items()):
                    h.update(k.encode())
                    h.update(v.detach().cpu().contiguous().numpy().tobytes())
                self._weights_sha = h.hexdigest()
        return self._weights_sha

    @classmethod
    def from_pretrained(cls, folder: str | Path, kind: str | None = None,
                        device: str | torch.device = "cpu", dtype: torch.dtype | str | None = None) -> "VGGT":
        return from_pretrained(folder, kind=kind, device=device, dtype=dtype)


def file_sha256(path: str | Path, chunk: int = 1 << 24) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def weights_identity(folder: str | Path) -> str:
    """sha256 hex digest of a weights folder's `model.safetensors` (or `model.pt`), without loading it."""
    return file_sha256(find_weight_file(folder))


def read_config(folder: str | Path) -> dict:
    """`config.json` of a weights folder as a dict ({} when absent = VGGT-1B)."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        return {}
    try:
        cfg = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(cfg, dict):
        raise WeightsError(f"{path}: expected a JSON object")
    return cfg


def find_weight_file(folder: str | Path) -> Path:
    folder = Path(folder)
    if not folder.is_dir():
        raise WeightsError(f"{folder}: weights folder not found; {_LAYOUT_HINT}")
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            return folder / name
    raise WeightsError(f"{folder / WEIGHT_FILES[0]}: missing (nor {WEIGHT_FILES[1]}); {_LAYOUT_HINT}")


def _file_names(path: Path) -> dict[str, Any]:
    """{model key: TensorMeta} of a weights file without reading tensor data; `track_head.*` dropped
    and a torch file's `{"model": state_dict}` wrapper removed (keys then read `model.<key>`)."""
    index = read_index(path, _LAYOUT_HINT)
    wrapped = bool(index) and all(k.startswith("model.") for k in index)
    out = {}
    for name, meta in index.items():
        key = name[len("model."):] if wrapped else name
        if not key.startswith("track_head."):
            out[key] = (name, meta)
    return out


def load_state_dict_file(path: Path) -> dict[str, torch.Tensor]:
    """Tensors of `model.safetensors` or `model.pt` in their stored dtype (read tensor by tensor,
    `track_head.*` skipped)."""
    names = _file_names(path)
    tensors = stream_tensors(path, {n: m.dtype for n, m in names.values()}, hint=_LAYOUT_HINT)
    return {key: tensors.pop(n) for key, (n, _) in names.items()}


def _check_layout(path: Path, sd: dict[str, Any], expected: dict[str, torch.Size]) -> None:
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    wrong = sorted(k for k in set(sd) & set(expected) if tuple(sd[k].shape) != tuple(expected[k]))
    notfloat = sorted(k for k in set(sd) & set(expected)
                      if not (isinstance(sd[k].dtype, torch.dtype) and sd[k].dtype.is_floating_point))
    if not (missing or unexpected or wrong or notfloat):
        return
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
    if wrong:
        k = wrong[0]
        parts.append(f"{len(wrong)} with wrong shapes (e.g. {k}: {list(sd[k].shape)}, expected {list(expected[k])})")
    if notfloat:
        k = notfloat[0]
        parts.append(f"{len(notfloat)} not floating point (e.g. {k}: {sd[k].dtype})")
    raise WeightsError(f"{path}: tensors do not match the model config: {'; '.join(parts)}; {_LAYOUT_HINT}")


HEADS_FP32 = ("camera_head", "depth_head", "point_head")
"""Run in float32 whatever the dtype (upstream VGGT runs its heads with autocast off)."""


def keep_fp32(name: str, module: nn.Module) -> bool:
    """VGGT's float32 subtrees in bf16/fp16 (besides norms): the camera, depth and point heads."""
    return name in HEADS_FP32


def from_pretrained(folder: str | Path, kind: str | None = None, device: str | torch.device = "cpu",
                    dtype: torch.dtype | str | None = None, chunk_bytes: int = CHUNK_BYTES) -> VGGT:
    """Load a VGGT / CA-VGGT weights folder (`model.safetensors` or `model.pt` + optional `config.json`).

    `kind` ("vggt" or "ca-vggt") overrides the config's `rpg.kind` (default "vggt"); it only changes the
    declared output frame, not the architecture. Missing files and key/shape mismatches raise
    `WeightsError` naming the file, before any tensor is read.
    `dtype`: float32 (default), bfloat16 or float16 (or "fp32" / "bf16" / "fp16"): the aggregator's
    weights in that dtype, norms and the camera / depth / point heads in float32 (`HEADS_FP32`; see
    `rpg_cli.models.precision`). The model is built on the meta device and each tensor is read straight
    into its dtype and device (`streaming.stream_tensors`). Returned in eval mode without gradients.
    """
    cfg = read_config(folder)
    if kind is not None and kind not in KINDS:
        raise WeightsError(f"kind: must be one of {KINDS}, got {kind!r}")
    if kind is not None:
        cfg = {**cfg, "rpg": {**(cfg.get("rpg") or {}), "kind": kind}}
    dt = torch_dtype(dtype)
    path = find_weight_file(folder)
    try:
        with torch.device("meta"):
            model = VGGT.from_config(cfg)
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"{Path(folder) / 'config.json'}: invalid model config ({exc})") from None
    names = _file_names(path)
    _check_layout(path, {k: m for k, (_, m) in names.items()}, {k: v.shape for k, v in model.state_dict().items()})
    plan = state_dtypes(model, dt, keep_fp32)
    tensors = stream_tensors(path, {names[k][0]: plan[k] for k in plan}, device=device, chunk_bytes=chunk_bytes,
                             hint=_LAYOUT_HINT)
    sd = {k: tensors.pop(names[k][0]) for k in plan}
    model.load_state_dict(sd, strict=True, assign=True)
    del sd
    model.aggregator.reset_buffers(device=device)
    apply_precision(model, dt, keep_fp32)
    model.weights_path = path
    return model.eval().requires_grad_(False)


def save_pretrained(model: VGGT, folder: str | Path, config: dict | None = None, fmt: str = "safetensors") -> Path:
    """Write `model.safetensors` (or `model.pt` with fmt="pt") + `config.json` in the official layout.

    `config` defaults to the one the model was built from (`model.config`); its `rpg` section is
    completed from `model.rpg_config`. Returns the weight file's path.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    if fmt == "safetensors":
        from safetensors.torch import save_file
        path = folder / "model.safetensors"
        save_file(sd, str(path))
    elif fmt == "pt":
        path = folder / "model.pt"
        torch.save(sd, str(path))
    else:
        raise ValueError(f"fmt must be 'safetensors' or 'pt', got {fmt!r}")
    cfg = copy.deepcopy(dict(config if config is not None else model.config))
    cfg["rpg"] = {**model.rpg_config, **(cfg.get("rpg") or {})}
    (folder / "config.json").write_text(json.dumps(cfg, indent=2))
    return path
