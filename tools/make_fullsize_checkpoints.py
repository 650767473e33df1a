"""Random-weight checkpoints of the full official configurations, in the official layouts, for
measuring memory and speed at full size (issue 17). Never commit them: about 12.4 GB.

    python tools/make_fullsize_checkpoints.py DIR           # full size: 7.4 GB + 5.0 GB, peak RAM ≈ 9 GB
    python tools/make_fullsize_checkpoints.py DIR --tiny    # the same layouts at the golden tiny sizes (tests)

Writes

    DIR/hunyuan3d-2.1/hunyuan3d-dit-v2-1/config.yaml       Hunyuan3D-2.1's targets + params (model, vae, conditioner)
    DIR/hunyuan3d-2.1/hunyuan3d-dit-v2-1/model.fp16.ckpt   torch.save({"model": sd, "vae": sd, "conditioner": sd}),
                                                           float16 tensors, as upstream ships it
    DIR/VGGT-1B/config.json                                {"img_size": 518, "patch_size": 14, "embed_dim": 1024}
    DIR/VGGT-1B/model.safetensors                          float32, facebook/VGGT-1B's key set with track_head.*

Both models are built on the meta device and materialised one unit (a submodule of at most
`UNIT_PARAMS` parameters) at a time: a unit gets real memory, its constructor initialisation
(`reset_parameters` of every layer, PyTorch's defaults as in the upstream classes, and the explicit
rules of `_init_direct` for parameters the constructors set themselves), is written out (the shape
stack as float16 into the dict that is saved at the end, VGGT straight into the safetensors file
after a header computed up front) and freed. The track head, which rpg never builds, is written from
the shapes in ../shared/reference/vggt_keys.txt (norm weights 1, biases 0, other tensors N(0, 0.02)).
Prints the parameter counts against the reference totals (exit 1 on a mismatch).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import sys
from pathlib import Path
from typing import Iterator

import torch
import yaml
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
UNIT_PARAMS = 400_000_000

REFERENCE = {
    "dit": 3_050_758_720,
    "vae": 327_746_177,
    "conditioner": 304_368_640,
    "vggt_with_track": 1_256_537_516,
    "vggt_loaded": 1_190_596_120,
}
"""Parameter totals of the reference documents (hunyuan3d21.md §1.9, §3.8, keys file; vggt.md §6.3)."""


def shared() -> Path:
    for cand in (ROOT.parent / "shared", Path("/work/shared")):
        if cand.is_dir():
            return cand
    raise SystemExit("../shared not found (the reference documents)")


# --------------------------------------------------------------------------------------------- units


def units(module: nn.Module, prefix: str = "", limit: int = UNIT_PARAMS) -> Iterator[tuple[str, nn.Module, bool]]:
    """(prefix, module, whole) in state-dict order: whole submodules of ≤ `limit` parameters, and for a
    bigger one its own direct parameters (whole=False) followed by its children's units."""
    if sum(p.numel() for p in module.parameters()) <= limit:
        yield prefix, module, True
        return
    if any(True for _ in module.parameters(recurse=False)):
        yield prefix, module, False
    for name, child in module.named_children():
        yield from units(child, f"{prefix}{name}.", limit)


def _init_direct(qualname: str, module: nn.Module, name: str, p: torch.Tensor) -> None:
    """The initialisation the constructors give parameters they create themselves (upstream's)."""
    kind = type(module).__name__
    with torch.no_grad():
        if kind == "MoEGate":
            nn.init.kaiming_uniform_(p, a=math.sqrt(5))
        elif kind == "Dinov2Embeddings":  # transformers Dinov2: cls / position N(0, 0.02), mask 0
            p.zero_() if name == "mask_token" else p.normal_(0.0, 0.02)
        elif kind == "Dinov2LayerScale":
            p.fill_(1.0)  # layerscale_value of the DINOv2-L config
        elif kind == "LayerScale":  # VGGT: the ViT's init_values 1.0, aggregator / camera head 0.01
            p.fill_(1.0 if ".patch_embed." in f".{qualname}" else 0.01)
        elif kind == "Aggregator":  # camera / register tokens N(0, 1e-6)
            p.normal_(0.0, 1e-6)
        elif kind == "DinoVisionTransformer":  # upstream init_weights: pos_embed N(0, .02), tokens N(0, 1e-6)
            if name == "pos_embed":
                nn.init.trunc_normal_(p, std=0.02)
            elif name == "mask_token":
                p.zero_()
            else:
                p.normal_(0.0, 1e-6)
        elif kind == "CameraHead":  # empty_pose_tokens
            p.zero_()
        else:
            raise SystemExit(f"no initialisation rule for {kind}.{name} ({qualname}); add one to _init_direct")


def materialise(prefix: str, module: nn.Module, whole: bool) -> dict[str, torch.Tensor]:
    """Give the unit CPU memory and its initial values; returns its state-dict entries (float32)."""
    module.to_empty(device="cpu", recurse=whole)
    mods = list(module.named_modules(prefix=prefix.rstrip("."))) if whole else [(prefix.rstrip("."), module)]
    for qual, m in mods:
        direct = list(m.named_parameters(recurse=False))
        if not direct:
            continue
        if hasattr(m, "reset_parameters"):
            m.reset_parameters()
        else:
            for name, p in direct:
                _init_direct(qual, m, name, p)
    sd = module.state_dict(prefix=prefix, keep_vars=False) if whole else {
        f"{prefix}{n}": p.detach() for n, p in module.named_parameters(recurse=False)}
    return sd


def release(module: nn.Module, whole: bool) -> None:
    module.to_empty(device="meta", recurse=whole)


# --------------------------------------------------------------------------------------------- Hunyuan


def hunyuan_config(tiny: bool) -> dict:
    from rpg_cli.models.hunyuan.loader import hunyuan21_config, make_config

    if not tiny:
        return hunyuan21_config()
    g = shared() / "reference" / "golden"
    vae = json.loads((g / "vae_tiny.json").read_text())
    vae.update(num_latents=32, pc_size=512)
    return make_config(json.loads((g / "dit_tiny.json").read_text()), vae,
                       json.loads((g / "dino_tiny.json").read_text()), image_size=56)


def write_hunyuan(folder: Path, tiny: bool) -> dict[str, int]:
    from rpg_cli.models.hunyuan.loader import _plain, build_modules

    cfg = hunyuan_config(tiny)
    dit, cond, vae = build_modules(cfg, multiview=False, device="meta")  # the released model: single view
    out: dict[str, dict[str, torch.Tensor]] = {"model": {}, "vae": {}, "conditioner": {}}
    counts = {}
    for part, module in (("model", dit), ("vae", vae), ("conditioner", cond)):
        n = 0
        for prefix, unit, whole in units(module):
            sd = materialise(prefix, unit, whole)
            for k, v in sd.items():
                if not torch.isfinite(v).all():
                    raise SystemExit(f"{part}.{k}: non-finite initial values")
                out[part][k] = v.to(torch.float16, copy=True)
                n += v.numel()
            release(unit, whole)
            del sd
        counts["dit" if part == "model" else part] = n
    sub = folder / "hunyuan3d-dit-v2-1"
    sub.mkdir(parents=True, exist_ok=True)
    (sub / "config.yaml").write_text(yaml.safe_dump(_plain(cfg), sort_keys=False))
    tmp = sub / "model.fp16.ckpt.tmp"
    torch.save(out, tmp)
    os.replace(tmp, sub / "model.fp16.ckpt")
    return counts


# --------------------------------------------------------------------------------------------- VGGT


def track_head_shapes(tiny: bool) -> dict[str, tuple[int, ...]]:
    if tiny:  # two stand-ins: enough to check that the loader skips them
        return {"track_head.feature_extractor.norm.weight": (16,), "track_head.tracker.query_ref_token": (1, 2, 12)}
    out = {}
    for line in (shared() / "reference" / "vggt_keys.txt").read_text().splitlines():
        if line.startswith("track_head."):
            name, shape = line.split("\t")
            out[name] = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
    return out


def _track_tensor(name: str, shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    if name.endswith(".bias"):
        return torch.zeros(shape)
    if name.endswith(".weight") and len(shape) == 1 and "norm" in name:
        return torch.ones(shape)
    return torch.randn(shape, generator=gen) * 0.02


def vggt_config(tiny: bool) -> dict:
    if not tiny:
        return {"img_size": 518, "patch_size": 14, "embed_dim": 1024}  # the 62-byte config of the release
    cfg = json.loads((shared() / "reference" / "golden" / "vggt_tiny.json").read_text())
    return {**cfg, "rpg": {"kind": "vggt", "image_size": 56}}


def write_vggt(folder: Path, tiny: bool, seed: int) -> dict[str, int]:
    """model.safetensors written in one pass: header from the meta model's shapes, then unit by unit."""
    from rpg_cli.models.vggt.vggt import VGGT

    cfg = vggt_config(tiny)
    with torch.device("meta"):
        model = VGGT.from_config(cfg)
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    track = track_head_shapes(tiny)
    header: dict[str, dict] = {"__metadata__": {"format": "pt"}}
    offset = 0
    for name, shape in list(shapes.items()) + list(track.items()):
        size = 4 * math.prod(shape)
        header[name] = {"dtype": "F32", "shape": list(shape), "data_offsets": [offset, offset + size]}
        offset += size
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # the format allows space padding; keeps the data 8-byte aligned
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(cfg, indent=2))
    tmp = folder / "model.safetensors.tmp"
    order = iter(list(shapes) + list(track))
    loaded = 0
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for prefix, unit, whole in units(model):
            sd = materialise(prefix, unit, whole)
            for k, v in sd.items():
                expected = next(order)
                if k != expected:
                    raise SystemExit(f"internal: wrote {k} where the header has {expected}")
                if not torch.isfinite(v).all():
                    raise SystemExit(f"{k}: non-finite initial values")
                f.write(memoryview(v.contiguous().float().numpy()).cast("B"))
                loaded += v.numel()
            release(unit, whole)
            del sd
        gen = torch.Generator().manual_seed(seed + 1)
        tracked = 0
        for name, shape in track.items():
            if next(order) != name:
                raise SystemExit("internal: track head order")
            t = _track_tensor(name, shape, gen)
            f.write(memoryview(t.numpy()).cast("B"))
            tracked += t.numel()
    os.replace(tmp, folder / "model.safetensors")
    return {"vggt_loaded": loaded, "vggt_with_track": loaded + tracked}


# --------------------------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path)
    ap.add_argument("--tiny", action="store_true", help="the golden tiny sizes, same layouts (seconds; for tests)")
    ap.add_argument("--only", default="hunyuan,vggt", help="comma list: hunyuan, vggt")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    parts = {p.strip() for p in args.only.split(",")}
    counts: dict[str, int] = {}
    if "hunyuan" in parts:
        counts.update(write_hunyuan(args.dir / "hunyuan3d-2.1", args.tiny))
        print(f"wrote {args.dir / 'hunyuan3d-2.1' / 'hunyuan3d-dit-v2-1'}", flush=True)
    if "vggt" in parts:
        counts.update(write_vggt(args.dir / "VGGT-1B", args.tiny, args.seed))
        print(f"wrote {args.dir / 'VGGT-1B'}", flush=True)
    labels = {"dit": "DiT", "vae": "VAE", "conditioner": "DINOv2-L", "vggt_with_track": "VGGT-1B with track head",
              "vggt_loaded": "VGGT-1B as loaded (no track head)"}
    bad = 0
    for key, n in counts.items():
        if args.tiny:
            print(f"{labels[key]:36s} {n:>15,d}  (tiny)")
            continue
        ok = n == REFERENCE[key]
        bad += not ok
        print(f"{labels[key]:36s} {n:>15,d}  reference {REFERENCE[key]:>15,d}  {'ok' if ok else 'MISMATCH'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
