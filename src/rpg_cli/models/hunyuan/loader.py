"""Load / save the Hunyuan3D-2.1 shape stack (DiT + ShapeVAE + DINOv2 conditioner) in the official layout.

Layout (reference §6), the same for the released weights and for rpg-tiny::

    <folder>/hunyuan3d-dit-v2-1/config.yaml          model / vae / conditioner: {target, params}; optional rpg: {...}
    <folder>/hunyuan3d-dit-v2-1/model.safetensors    flat keys model.*, vae.*, conditioner.*
                            or model.fp16.ckpt       torch dict {"model": sd, "vae": sd, "conditioner": sd}
    <folder>/hunyuan3d-vae-v2-1/config.yaml          optional: {target, params} of ShapeVAE
    <folder>/hunyuan3d-vae-v2-1/model.safetensors    optional: flat VAE keys (used only when the DiT
                            or model.fp16.ckpt       checkpoint carries no vae.* part)

Every problem with the files raises `WeightsError` naming the file and the expected layout. Checkpoints
are read tensor by tensor (`rpg_cli.models.streaming`: safetensors through `safe_open`, torch files with
`torch.load(mmap=True, weights_only=True)`) into modules built on the meta device, each tensor straight
into its dtype: float32 by default, or bfloat16 / float16 with the float32 parts listed in
`rpg_cli.models.precision`. Modules come back in eval mode without gradients.
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Union

import torch
import yaml
from torch import nn

from rpg_cli.errors import InputError, WeightsError
from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner
from rpg_cli.models.hunyuan.dinov2 import canonical_dinov2_keys
from rpg_cli.models.hunyuan.dit import MoEGate, ShapeDiT
from rpg_cli.models.precision import NAMES, apply_precision, state_dtypes, torch_dtype
from rpg_cli.models.streaming import CHUNK_BYTES, read_index, stream_tensors

DIT_SUBFOLDER = "hunyuan3d-dit-v2-1"
VAE_SUBFOLDER = "hunyuan3d-vae-v2-1"
CHECKPOINT_NAMES = ("model.safetensors", "model.fp16.safetensors", "model.fp16.ckpt", "model.ckpt")
PARTS = ("model", "vae", "conditioner")
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "weights" / "rpg-tiny"
"""The shipped rpg-tiny checkpoint folder (official layout)."""

LAYOUT = (
    "expected the Hunyuan3D-2.1 layout: a torch dict {'model', 'vae', 'conditioner'} of flat state dicts "
    "(.ckpt) or flat keys 'model.*', 'vae.*', 'conditioner.*' (.safetensors)"
)

HUNYUAN21_DIT: dict[str, Any] = dict(
    input_size=4096, in_channels=64, hidden_size=2048, context_dim=1024, depth=21, num_heads=16,
    qk_norm=True, text_len=1370, with_decoupled_ca=False, use_attention_pooling=False, qk_norm_type="rms",
    qkv_bias=False, use_pos_emb=False, num_moe_layers=6, num_experts=8, moe_top_k=2,
)
"""The released HunYuanDiTPlain `params` (reference §3.1)."""

HUNYUAN21_DINO: dict[str, Any] = dict(
    attention_probs_dropout_prob=0.0, drop_path_rate=0.0, hidden_act="gelu", hidden_dropout_prob=0.0,
    hidden_size=1024, image_size=518, initializer_range=0.02, layer_norm_eps=1e-6, layerscale_value=1.0,
    mlp_ratio=4, model_type="dinov2", num_attention_heads=16, num_channels=3, num_hidden_layers=24,
    patch_size=14, qkv_bias=True, torch_dtype="float32", use_swiglu_ffn=False,
)
"""The DINOv2-L/14 config of the released conditioner (reference §4.1)."""


def make_config(
    dit_params: Mapping[str, Any],
    vae_params: Mapping[str, Any],
    dino_config: Mapping[str, Any],
    rpg: Optional[Mapping[str, Any]] = None,
    image_size: int = 518,
) -> dict[str, Any]:
    """The `hunyuan3d-dit-v2-1/config.yaml` dict (upstream targets + params), plus an optional `rpg:` block."""
    cfg: dict[str, Any] = {
        "model": {"target": "hy3dshape.models.denoisers.hunyuandit.HunYuanDiTPlain", "params": dict(dit_params)},
        "vae": {"target": "hy3dshape.models.autoencoders.ShapeVAE", "params": dict(vae_params)},
        "conditioner": {
            "target": "hy3dshape.models.conditioner.SingleImageEncoder",
            "params": {
                "main_image_encoder": {
                    "type": "DinoImageEncoder",
                    "kwargs": {"config": dict(dino_config), "image_size": image_size, "use_cls_token": True},
                }
            },
        },
        "scheduler": {"target": "hy3dshape.schedulers.FlowMatchEulerDiscreteScheduler",
                      "params": {"num_train_timesteps": 1000}},
        "image_processor": {"target": "hy3dshape.preprocessors.ImageProcessorV2",
                            "params": {"size": 512, "border_ratio": 0.15}},
    }
    if rpg is not None:
        cfg["rpg"] = dict(rpg)
    return cfg


def hunyuan21_config() -> dict[str, Any]:
    """The full-size Hunyuan3D-2.1 config (DiT, VAE, DINOv2-L) as a config.yaml dict."""
    from rpg_cli.models.hunyuan.vae import HUNYUAN21_VAE

    return make_config(HUNYUAN21_DIT, HUNYUAN21_VAE, HUNYUAN21_DINO)


# --------------------------------------------------------------------------------------------- bundle


@dataclass
class ShapeModel:
    """The loaded shape stack.

    `scale_factor`: VAE latents × scale_factor = DiT space (applied by the caller, never inside modules).
    `multiview`: the conditioner has `ray_proj` (all views condition the DiT); False = single-view
    weights (the conditioner uses one view). `max_views`: most views the conditioner is meant for
    (`rpg.max_views` of the config for multi-view weights, default 8; 1 for single-view).
    `rpg`: the config's extra `rpg:` block ({} when absent). `weights_id`: sha256 over the files read.
    """

    dit: ShapeDiT
    conditioner: MultiViewConditioner
    vae: Optional[nn.Module]
    config: dict[str, Any]
    scale_factor: float
    max_views: int
    multiview: bool
    folder: Path
    files: tuple[Path, ...] = ()
    rpg: dict[str, Any] = field(default_factory=dict)
    dtype: str = "fp32"
    """"fp32" | "bf16" | "fp16": the dtype the weights are held in (norms and the MoE router: fp32)."""
    _weights_id: Optional[str] = field(default=None, repr=False)

    @property
    def weights_id(self) -> str:
        if self._weights_id is None:
            self._weights_id = files_sha256(self.files)
        return self._weights_id

    def param_counts(self) -> dict[str, int]:
        """Parameters per part: {"vae", "dit", "conditioner"} (vae 0 when not loaded)."""
        count = lambda m: 0 if m is None else sum(p.numel() for p in m.parameters())  # noqa: E731
        return {"vae": count(self.vae), "dit": count(self.dit), "conditioner": count(self.conditioner)}


def files_sha256(files: Iterable[Path]) -> str:
    """sha256 over the names and bytes of `files` (in the given order), hex."""
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).name.encode() + b"\0")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 22), b""):
                h.update(chunk)
    return h.hexdigest()


# --------------------------------------------------------------------------------------------- reading


def _dit_dir(folder: Path) -> Path:
    if (folder / DIT_SUBFOLDER).is_dir():
        return folder / DIT_SUBFOLDER
    if (folder / "config.yaml").is_file():
        return folder
    raise WeightsError(f"{folder}: no {DIT_SUBFOLDER}/config.yaml; {LAYOUT} beside config.yaml in {DIT_SUBFOLDER}/")


def _find_checkpoint(sub: Path) -> Path:
    for name in CHECKPOINT_NAMES:
        if (sub / name).is_file():
            return sub / name
    raise WeightsError(f"{sub}: no checkpoint file (looked for {', '.join(CHECKPOINT_NAMES)})")


def read_config(path: Path) -> dict[str, Any]:
    """Parse a `config.yaml`; WeightsError if missing or not a mapping."""
    if not path.is_file():
        raise WeightsError(f"{path}: file not found")
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise WeightsError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    if not isinstance(cfg, dict):
        raise WeightsError(f"{path}: expected a mapping with model/vae/conditioner {{target, params}}")
    return cfg


def _params(cfg: Mapping[str, Any], part: str, path: Path) -> dict[str, Any]:
    sec = cfg.get(part)
    if not isinstance(sec, Mapping) or not isinstance(sec.get("params"), Mapping):
        raise WeightsError(f"{path}: missing '{part}: {{target, params}}' section")
    return dict(sec["params"])


def _dino_kwargs(cfg: Mapping[str, Any], path: Path) -> tuple[dict[str, Any], bool]:
    p = _params(cfg, "conditioner", path)
    try:
        kw = p["main_image_encoder"]["kwargs"]
        dino = dict(kw["config"])
    except (KeyError, TypeError):
        raise WeightsError(
            f"{path}: conditioner.params.main_image_encoder.kwargs.config (the Dinov2Config dict) is missing"
        ) from None
    return dino, bool(kw.get("use_cls_token", True))


def _split_flat(flat: Mapping[str, Any], path: Path) -> dict[str, dict[str, Any]]:
    parts: dict[str, dict[str, Any]] = {p: {} for p in PARTS}
    bad = []
    for key, value in flat.items():
        head, _, rest = key.partition(".")
        if head in parts and rest:
            parts[head][rest] = value
        else:
            bad.append(key)
    if bad:
        raise WeightsError(f"{path}: unexpected top-level key(s) {_names(bad)}; {LAYOUT}")
    return parts


def read_checkpoint(path: Path, flat_vae: bool = False, lazy: bool = False) -> dict[str, dict[str, Any]]:
    """Checkpoint file -> {"model", "vae", "conditioner"} flat state dicts (`flat_vae`: the file is a bare
    VAE state dict, returned as the "vae" part). `lazy`: `TensorMeta` (shape, dtype) entries, no tensor
    data read; otherwise the tensors in their stored dtype, read one chunk at a time (`streaming`)."""
    index = read_index(path, LAYOUT)
    if flat_vae:
        parts = {"model": {}, "vae": dict(index), "conditioner": {}}
    else:
        parts = _split_flat(index, path)
    if lazy:
        return parts
    keys = {_file_key(p, k, flat_vae): (p, k) for p in PARTS for k in parts[p]}
    tensors = stream_tensors(path, {fk: index[fk].dtype for fk in keys}, hint=LAYOUT)
    out: dict[str, dict[str, Any]] = {p: {} for p in PARTS}
    for fk, (p, k) in keys.items():
        out[p][k] = tensors.pop(fk)
    return out


def _file_key(part: str, key: str, flat_vae: bool = False) -> str:
    """The flat name of a part's tensor in its file (`model.x` / bare `x` in a VAE-only file)."""
    return key if flat_vae else f"{part}.{key}"


def _names(keys: Iterable[str], limit: int = 6) -> str:
    keys = sorted(keys)
    more = f" (+{len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def _shape_dtype(t: Any) -> tuple[tuple[int, ...], str]:
    """Shape and dtype name ("float16", ...) of a tensor or a `TensorMeta`."""
    dtype = t.dtype
    name = str(dtype).replace("torch.", "") if isinstance(dtype, torch.dtype) else str(dtype).lower()
    return tuple(t.shape), name


_FLOAT_DTYPES = {"float16", "bfloat16", "float32", "float64"}


def compare_state_dict(
    expected: Mapping[str, torch.Tensor], found: Mapping[str, Any]
) -> dict[str, list[str]]:
    """{"missing", "unexpected", "mismatched"} between a module's state dict and a file's tensors.

    `mismatched` lists "name: file [..] dtype, expected [..]" for wrong shapes or non-float dtypes.
    """
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    mismatched = []
    for k in sorted(set(expected) & set(found)):
        shape, dtype = _shape_dtype(found[k])
        want = tuple(expected[k].shape)
        if shape != want or dtype not in _FLOAT_DTYPES:
            mismatched.append(f"{k}: file {list(shape)} {dtype}, expected {list(want)} floating point")
    return {"missing": missing, "unexpected": unexpected, "mismatched": mismatched}


def _raise_on(report: Mapping[str, list[str]], path: Path, part: str) -> None:
    if any(report.values()):
        bits = []
        for kind in ("missing", "unexpected", "mismatched"):
            if report[kind]:
                bits.append(f"{len(report[kind])} {kind} ({_names(report[kind], 3)})")
        raise WeightsError(f"{path}: {part} weights do not match the config: {'; '.join(bits)}; {LAYOUT}")


# --------------------------------------------------------------------------------------------- building


def _vae_class():
    from rpg_cli.models.hunyuan.vae import ShapeVAE

    return ShapeVAE


def build_modules(
    config: Mapping[str, Any], multiview: bool, device: Union[str, torch.device] = "cpu", with_vae: bool = True,
    config_path: Path = Path("config.yaml"),
) -> tuple[ShapeDiT, MultiViewConditioner, Optional[nn.Module]]:
    """Construct (dit, conditioner, vae) from a config dict; `device="meta"` allocates nothing (the
    VAE's Fourier frequencies are then rebuilt by `rebuild_buffers` once it is loaded)."""
    dit_params = _params(config, "model", config_path)
    dino, use_cls = _dino_kwargs(config, config_path)
    with torch.device(device):
        dit = ShapeDiT(**dit_params)
        cond = MultiViewConditioner(dino, multiview=multiview, use_cls_token=use_cls)
        vae = _vae_class()(**_params(config, "vae", config_path)) if with_vae else None
    if cond.context_dim != dit.context_dim:
        raise WeightsError(
            f"{config_path}: conditioner hidden_size {cond.context_dim} != model.params.context_dim {dit.context_dim}"
        )
    return dit, cond, vae


def rebuild_buffers(vae: nn.Module, device: Union[str, torch.device] = "cpu") -> None:
    """Recreate the VAE's non-persistent Fourier frequencies (float32) after a meta-device build."""
    from rpg_cli.models.hunyuan.attention_blocks import FourierEmbedder

    fe = vae.fourier_embedder  # one instance, shared by the encoder and the geometry decoder
    fresh = FourierEmbedder(num_freqs=vae.config.num_freqs, include_pi=vae.config.include_pi)
    fe.register_buffer("frequencies", fresh.frequencies.to(device), persistent=False)


def keep_fp32(name: str, module: nn.Module) -> bool:
    """The shape stack's float32 subtrees in bf16/fp16 (besides norms): the DiT's MoE router."""
    return isinstance(module, MoEGate)


def _resolve(folder: Union[str, os.PathLike]) -> tuple[Path, Path, Path, dict[str, Any]]:
    folder = Path(folder)
    if not folder.is_dir():
        raise WeightsError(f"{folder}: weights folder not found")
    sub = _dit_dir(folder)
    cfg_path = sub / "config.yaml"
    return folder, sub, cfg_path, read_config(cfg_path)


@dataclass
class _VaeSource:
    index: dict[str, Any]
    """module key -> TensorMeta"""
    params: dict[str, Any]
    path: Path
    flat: bool
    """the file is a bare VAE state dict (the `hunyuan3d-vae-v2-1/` folder)"""
    extra_files: list[Path]


def _vae_source(folder: Path, sub: Path, parts: dict, config: dict, ckpt_path: Path) -> _VaeSource:
    """Where the VAE comes from: the DiT checkpoint's `vae.*` part, else the VAE subfolder."""
    if parts["vae"]:
        return _VaeSource(parts["vae"], _params(config, "vae", sub / "config.yaml"), ckpt_path, False, [])
    vdir = (sub.parent if sub != folder else folder) / VAE_SUBFOLDER
    if not vdir.is_dir():
        raise WeightsError(f"{sub}: checkpoint has no vae.* weights and there is no {VAE_SUBFOLDER}/ folder; {LAYOUT}")
    vcfg_path = vdir / "config.yaml"
    vcfg = read_config(vcfg_path)
    params = vcfg["params"] if isinstance(vcfg.get("params"), Mapping) else _params(vcfg, "vae", vcfg_path)
    ckpt = _find_checkpoint(vdir)
    index = read_checkpoint(ckpt, flat_vae=True, lazy=True)["vae"]
    return _VaeSource(index, dict(params), ckpt, True, [vcfg_path, ckpt])


def _max_views(rpg: Mapping[str, Any], multiview: bool, path: Path) -> int:
    if not multiview:
        return 1
    mv = rpg.get("max_views", 8)
    if not isinstance(mv, int) or mv < 1:
        raise WeightsError(f"{path}: rpg.max_views must be a positive integer, got {mv!r}")
    return mv


def _dino_renames(index: Mapping[str, Any]) -> dict[str, str]:
    """{module key: key in the file} for the conditioner (transformers 5.x DINO names -> 4.x)."""
    renamed = canonical_dinov2_keys({k: k for k in index})
    return {new: old for new, old in renamed.items()}


def from_pretrained(
    folder: Union[str, os.PathLike] = DEFAULT_WEIGHTS,
    device: Union[str, torch.device] = "cpu",
    dtype: Union[torch.dtype, str, None] = None,
    load_vae: bool = True,
    chunk_bytes: int = CHUNK_BYTES,
) -> ShapeModel:
    """Load the shape stack from an official-layout folder (the root or `hunyuan3d-dit-v2-1/` itself).

    Strict: any missing/unexpected key, wrong shape or non-float tensor raises `WeightsError` before a
    tensor is read. `dtype`: float32 (default), bfloat16 or float16 (or "fp32" / "bf16" / "fp16"), on
    any device; what stays in float32 is listed in `rpg_cli.models.precision` (here: norms and the MoE
    router). The modules are built on the meta device and each tensor is read straight into its dtype
    and device (`streaming.stream_tensors`, at most `chunk_bytes` of the file open at a time).
    """
    device = torch.device(device)
    dt = torch_dtype(dtype)
    folder, sub, cfg_path, config = _resolve(folder)
    ckpt_path = _find_checkpoint(sub)
    parts = read_checkpoint(ckpt_path, lazy=True)
    renames = _dino_renames(parts["conditioner"])
    parts["conditioner"] = {new: parts["conditioner"][old] for new, old in renames.items()}
    multiview = "ray_proj.weight" in parts["conditioner"]
    files = [cfg_path, ckpt_path]
    vae_src = None
    if load_vae:
        vae_src = _vae_source(folder, sub, parts, config, ckpt_path)
        files += vae_src.extra_files
        config = copy.deepcopy(config)
        config["vae"] = {**config.get("vae", {}), "params": vae_src.params}
    dit, cond, vae = build_modules(config, multiview, device="meta", with_vae=load_vae, config_path=cfg_path)
    _raise_on(compare_state_dict(dit.state_dict(), parts["model"]), ckpt_path, "model")
    _raise_on(compare_state_dict(cond.state_dict(), parts["conditioner"]), ckpt_path, "conditioner")
    if vae is not None:
        _raise_on(compare_state_dict(vae.state_dict(), vae_src.index), vae_src.path, "vae")
    # what to read from which file, in which dtype: {file: {file key: (module, module key, dtype)}}
    reads: dict[Path, dict[str, tuple[nn.Module, str, torch.dtype]]] = {}
    for module, part, keymap, path, flat in (
        (dit, "model", None, ckpt_path, False),
        (cond, "conditioner", renames, ckpt_path, False),
        (vae, "vae", None, vae_src.path if vae_src else ckpt_path, vae_src.flat if vae_src else False),
    ):
        if module is None:
            continue
        for key, kdt in state_dtypes(module, dt, keep_fp32).items():
            stored = keymap[key] if keymap else key
            reads.setdefault(path, {})[_file_key(part, stored, flat)] = (module, key, kdt)
    del parts
    states: dict[int, dict[str, torch.Tensor]] = {}
    for path, wanted in reads.items():
        tensors = stream_tensors(path, {fk: w[2] for fk, w in wanted.items()}, device=device,
                                 chunk_bytes=chunk_bytes, hint=LAYOUT)
        for fk, (module, key, _) in wanted.items():
            states.setdefault(id(module), {})[key] = tensors.pop(fk)
    for m in (dit, cond, vae):
        if m is None:
            continue
        m.load_state_dict(states.pop(id(m)), strict=True, assign=True)
        if m is vae:
            rebuild_buffers(vae, device)
        if any(t.is_meta for t in list(m.parameters()) + list(m.buffers())):  # pragma: no cover - defensive
            raise WeightsError(f"{ckpt_path}: some tensors were not loaded; {LAYOUT}")
        apply_precision(m, dt, keep_fp32)
        m.eval().requires_grad_(False)
    rpg = dict(config.get("rpg") or {})
    scale = float(getattr(vae, "scale_factor", 1.0) if vae is not None
                  else _params(config, "vae", cfg_path).get("scale_factor", 1.0))
    return ShapeModel(
        dit=dit, conditioner=cond, vae=vae, config=config, scale_factor=scale,
        max_views=_max_views(rpg, multiview, cfg_path), multiview=multiview, folder=folder,
        files=tuple(files), rpg=rpg, dtype=NAMES[dt],
    )


def inspect_pretrained(folder: Union[str, os.PathLike] = DEFAULT_WEIGHTS) -> dict[str, Any]:
    """Key check without loading tensors (headers / mmap only), for `rpg info`.

    Returns {"folder", "checkpoint", "multiview", "max_views", "scale_factor", "rpg",
    "parts": {"dit" | "vae" | "conditioner": {"params", "expected_params", "tensors", "missing",
    "unexpected", "mismatched"}}, "ok"}.
    """
    folder, sub, cfg_path, config = _resolve(folder)
    ckpt_path = _find_checkpoint(sub)
    parts = read_checkpoint(ckpt_path, lazy=True)
    parts["conditioner"] = canonical_dinov2_keys(parts["conditioner"])
    multiview = "ray_proj.weight" in parts["conditioner"]
    vae_src = _vae_source(folder, sub, parts, config, ckpt_path)
    config = copy.deepcopy(config)
    config["vae"] = {**config.get("vae", {}), "params": vae_src.params}
    dit, cond, vae = build_modules(config, multiview, device="meta", config_path=cfg_path)
    out_parts = {}
    for name, module, sd in (("vae", vae, vae_src.index), ("dit", dit, parts["model"]),
                             ("conditioner", cond, parts["conditioner"])):
        rep = compare_state_dict(module.state_dict(), sd)
        out_parts[name] = {
            "params": int(sum(math.prod(_shape_dtype(t)[0]) for t in sd.values())),
            "expected_params": int(sum(p.numel() for p in module.parameters())),
            "tensors": len(sd),
            **rep,
        }
    rpg = dict(config.get("rpg") or {})
    return {
        "folder": str(folder),
        "checkpoint": str(ckpt_path),
        "multiview": multiview,
        "max_views": _max_views(rpg, multiview, cfg_path),
        "scale_factor": float(vae_src.params.get("scale_factor", 1.0)),
        "rpg": rpg,
        "parts": out_parts,
        "ok": not any(any(p[k] for k in ("missing", "unexpected", "mismatched")) for p in out_parts.values()),
    }


# --------------------------------------------------------------------------------------------- saving


def _state(obj: Union[nn.Module, Mapping[str, torch.Tensor], None], dtype: Optional[torch.dtype]) -> dict:
    if obj is None:
        return {}
    sd = obj.state_dict() if isinstance(obj, nn.Module) else obj
    out = {}
    for k, v in sd.items():
        v = v.detach().cpu()
        if dtype is not None and v.is_floating_point():
            v = v.to(dtype)
        out[k] = v.clone().contiguous()
    return out


def save_pretrained(
    modules: Union[ShapeModel, Mapping[str, Any]],
    folder: Union[str, os.PathLike],
    config: Optional[Mapping[str, Any]] = None,
    fmt: str = "safetensors",
    dtype: Optional[torch.dtype] = None,
    vae_folder: bool = False,
    vae_in_dit: bool = True,
) -> Path:
    """Write `<folder>/hunyuan3d-dit-v2-1/{config.yaml, model.safetensors | model.fp16.ckpt}`.

    Args:
        modules: a `ShapeModel`, or a mapping {"model" (or "dit"), "vae", "conditioner"} of modules or
            state dicts.
        config: the config.yaml dict (`make_config`); defaults to the bundle's.
        fmt: "safetensors" (flat `model.*`/`vae.*`/`conditioner.*` keys) or "ckpt" (torch dict of the
            three state dicts, named `model.fp16.ckpt` when `dtype` is float16, else `model.ckpt`).
        dtype: cast floating tensors (e.g. torch.float16) before writing.
        vae_folder: also write `hunyuan3d-vae-v2-1/` with the VAE params and flat VAE keys.
        vae_in_dit: keep the `vae.*` part in the DiT checkpoint (as released); False leaves the VAE only
            in `hunyuan3d-vae-v2-1/` (needs `vae_folder`).

    Returns the DiT subfolder path.
    """
    if isinstance(modules, ShapeModel):
        mods = {"model": modules.dit, "vae": modules.vae, "conditioner": modules.conditioner}
        config = config if config is not None else modules.config
    else:
        mods = {"model": modules.get("model", modules.get("dit")), "vae": modules.get("vae"),
                "conditioner": modules.get("conditioner")}
    if config is None:
        raise InputError("config: save_pretrained needs the config.yaml dict (see make_config)")
    if fmt not in ("safetensors", "ckpt"):
        raise InputError(f"fmt: expected 'safetensors' or 'ckpt', got {fmt!r}")
    sds = {k: _state(v, dtype) for k, v in mods.items()}
    if not vae_in_dit and not vae_folder:
        raise InputError("vae_in_dit: False needs vae_folder=True (the VAE must be written somewhere)")
    dit_sds = sds if vae_in_dit else {**sds, "vae": {}}
    sub = Path(folder) / DIT_SUBFOLDER
    sub.mkdir(parents=True, exist_ok=True)
    for name in CHECKPOINT_NAMES:  # one checkpoint per folder, so the reader's choice is unambiguous
        (sub / name).unlink(missing_ok=True)
    (sub / "config.yaml").write_text(yaml.safe_dump(_plain(config), sort_keys=False))
    if fmt == "safetensors":
        from safetensors.torch import save_file

        flat = {f"{p}.{k}": v for p, sd in dit_sds.items() for k, v in sd.items()}
        save_file(flat, str(sub / "model.safetensors"), metadata={"format": "pt"})
    else:
        name = "model.fp16.ckpt" if dtype == torch.float16 else "model.ckpt"
        torch.save({p: dit_sds[p] for p in PARTS}, sub / name)
    if vae_folder and sds["vae"]:
        from safetensors.torch import save_file

        vdir = Path(folder) / VAE_SUBFOLDER
        vdir.mkdir(parents=True, exist_ok=True)
        vparams = dict(config["vae"]["params"])
        (vdir / "config.yaml").write_text(yaml.safe_dump(
            _plain({"target": config["vae"].get("target", "hy3dshape.models.autoencoders.ShapeVAE"),
                    "params": vparams}), sort_keys=False))
        save_file(sds["vae"], str(vdir / "model.safetensors"), metadata={"format": "pt"})
    return sub


def _plain(obj: Any) -> Any:
    """Config -> plain YAML-safe types (tuples to lists)."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj
