"""Write the rpg-tiny weights in the official layouts from the training exports under runs/.

    src/rpg_cli/weights/rpg-tiny/hunyuan3d-dit-v2-1/{config.yaml, model.safetensors}   (model.*, vae.*, conditioner.*)
    src/rpg_cli/weights/rpg-tiny/ca-vggt/{config.json, model.safetensors}              (facebook/VGGT-1B layout)

`ship_shape()` needs runs/vae/export.pt; without runs/dit/export.pt the DiT and conditioner are written
at their (seeded) initialisation and `rpg.dit_trained` is false. `ship_vggt()` needs runs/vggt/export.pt.
Both go through the loaders' `save_pretrained` and are re-read with `from_pretrained` as a check.
Training metadata goes in the `rpg:` block of config.yaml / config.json; `training.json` beside each
holds the same plus the eval figures written by tools/eval_tiny.py.
`ship_shape_v2()` writes the v2 pair (tools/train_vae_v2.py and tools/train_dit_v2.py best exports).
Usage: python tools/ship_tiny.py [shape|vggt|all]
       python tools/ship_tiny.py shape-v2 runs/vae_v2-m/best.pt runs/dit_v2-m/best.pt [OUT] [--set guidance=3 ...]
       python tools/ship_tiny.py shape-vae runs/vae_v1-dec-world/best.pt [OUT] [--base DIR]   (decoder fine-tune,
                                                                         DIR's DiT kept; default the package's)
       python tools/ship_tiny.py shape-dit runs/dit_v1-world/ema_final.pt [OUT]  (DiT fine-tune, VAE kept)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

import tiny_common as C
from rpg_cli.corpus import LEGACY_CATEGORIES
from train_common import moved_encoder_keys

SHAPE_DIR = C.WEIGHTS
VGGT_DIR = C.WEIGHTS / "ca-vggt"
CORPUS = {"corpus": "rpg_cli.corpus", "train_split": "train", "val_split": "val",
          "test_split_never_trained": "test", "category_rule": "LEGACY_CATEGORIES[seed % len(LEGACY_CATEGORIES)]",
          "categories": list(LEGACY_CATEGORIES)}


def _merge_training_json(path, key: str, value: dict) -> None:
    data = json.loads(path.read_text()) if path.exists() else {}
    data[key] = value
    C.write_json(path, data)


def ship_shape() -> None:
    from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner
    from rpg_cli.models.hunyuan.dit import ShapeDiT
    from rpg_cli.models.hunyuan.loader import from_pretrained, make_config, save_pretrained
    from rpg_cli.models.hunyuan.vae import ShapeVAE

    vae_x = torch.load(C.RUNS / "vae" / "export.pt", weights_only=False)
    vae = ShapeVAE(**vae_x["params"])
    vae.load_state_dict(vae_x["state_dict"])
    dit_path = C.RUNS / "dit" / "export.pt"
    if dit_path.exists():
        dx = torch.load(dit_path, weights_only=False)
        dit = ShapeDiT(**dx["dit_params"])
        dit.load_state_dict(dx["dit"])
        cond = MultiViewConditioner(dx["dino_config"], multiview=True)
        cond.load_state_dict(dx["conditioner"])
        dit_meta, dit_params, dino = dx["meta"], dx["dit_params"], dx["dino_config"]
    else:
        torch.manual_seed(0)
        dit_params, dino = C.dit_params(vae_x["params"]), C.DINO_CONFIG
        dit = ShapeDiT(**dit_params)
        cond = MultiViewConditioner(dino, multiview=True)
        dit_meta = None
    vae_meta = {k: (float(v) if isinstance(v, float) else v) for k, v in vae_x["meta"].items()}
    rpg = {
        "multiview": True,
        "max_views": 4,
        "image_size": C.DIT_IMAGE_SIZE,
        "sdf_target": f"clamp({C.SDF_SCALE:g} * sdf, -1, 1), positive inside",
        "dit_trained": dit_meta is not None,
        "training": {
            **CORPUS,
            "vae": {"steps": int(vae_meta["step"]) + int(vae_meta.get("base", {}).get("step", 0)),
                    "decoder_only_finetune_steps": int(vae_meta["step"]) if "base" in vae_meta else 0,
                    "wall_s": round(float(vae_meta["elapsed"]) + float(vae_meta.get("base", {}).get("elapsed", 0)), 1),
                    "final_l1_ema": round(float(vae_meta["rec_ema"]), 5), "shapes": int(vae_meta["shapes"]),
                    "latent_std": round(float(vae_meta["latent_std"]), 5),
                    "loss": "L1 to clamp(10 sdf, -1, 1) + 1e-5 KL; half full clouds, half 1-4-view partial clouds"},
            "dit": None if dit_meta is None else {
                "steps": int(dit_meta["step"]), "wall_s": round(float(dit_meta["elapsed"]), 1),
                "final_mse_ema": round(float(dit_meta["loss_ema"]), 5), "shapes": int(dit_meta["shapes"]),
                "views_per_sample": "1-4", "cond_dropout": 0.1},
            "renders": "tools/make_tiny_data.py views: 6 per shape, directions uniform on the sphere, "
                       "look-at the origin, focal chosen so the object spans 85 % of the 112 px image about "
                       "the centre (principal point centred), z-buffer splatting of 80k surface samples, "
                       "Lambert shading of the corpus part colours on white",
        },
    }
    old_cfg = SHAPE_DIR / "hunyuan3d-dit-v2-1" / "config.yaml"
    if old_cfg.exists():  # keep rpg keys others added (e.g. pipeline defaults); ours take precedence
        import yaml

        prev = (yaml.safe_load(old_cfg.read_text()) or {}).get("rpg") or {}
        rpg = {**{k: v for k, v in prev.items() if k not in rpg}, **rpg}
    cfg = make_config(dit_params, vae_x["params"], dino, rpg=rpg, image_size=C.DIT_IMAGE_SIZE)
    cfg["image_processor"]["params"] = {"size": C.DIT_IMAGE_SIZE, "border_ratio": 0.15}
    save_pretrained({"model": dit, "vae": vae, "conditioner": cond}, SHAPE_DIR, config=cfg)
    m = from_pretrained(SHAPE_DIR)
    assert m.multiview and m.vae is not None
    _merge_training_json(SHAPE_DIR / "hunyuan3d-dit-v2-1" / "training.json", "training", rpg["training"])


def ship_shape_v2(vae_best: Path, dit_best: Path, out: Path = SHAPE_DIR, dtype: torch.dtype | None = None,
                  rpg_extra: dict | None = None, data: Path | None = None) -> Path:
    """The v2 shape model (tools/train_vae_v2.py + tools/train_dit_v2.py best exports) in the official layout.

    `out` is the Hunyuan3D-2.1 folder's parent (the shipped rpg-tiny by default; any folder for `--weights`
    when benchmarking before shipping). The config's `rpg` block records the lineage of both networks;
    `rpg_extra` adds measured pipeline defaults (cpu_dtype, guidance, decode_band); `data` is the
    tools/make_world_data.py folder the DiT trained on (its train plan names the families; default: runs/world2,
    else runs/world).
    """
    from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner
    from rpg_cli.models.hunyuan.dit import ShapeDiT
    from rpg_cli.models.hunyuan.loader import from_pretrained, make_config, save_pretrained
    from rpg_cli.models.hunyuan.vae import ShapeVAE

    vx = torch.load(vae_best, weights_only=False)
    dx = torch.load(dit_best, weights_only=False)
    if dx["meta"].get("vae_tag") and dx["meta"]["vae_tag"] != _tag(vae_best):
        raise SystemExit(f"{dit_best} was trained on VAE {dx['meta']['vae_tag']}, not {vae_best} ({_tag(vae_best)})")
    vae = ShapeVAE(**vx["params"])
    vae.load_state_dict(vx["state_dict"])
    dit = ShapeDiT(**dx["dit_params"])
    dit.load_state_dict(dx["dit"])
    cond = MultiViewConditioner(dx["dino_config"], multiview=True)
    cond.load_state_dict(dx["conditioner"])
    size = int(dx["image_size"])
    vm, dm = vx["meta"], dx["meta"]
    plans = [Path(data) / "train" / "plan.json"] if data else [C.RUNS / w / "train" / "plan.json" for w in ("world2", "world")]
    plan = next((json.loads(f.read_text()) for f in plans if f.exists()), {})
    rpg = {
        **(rpg_extra or {}),
        "multiview": True, "max_views": 4, "image_size": size,
        "sdf_target": f"clamp({C.SDF_SCALE:g} * sdf, -1, 1), positive inside",
        "dit_trained": True,
        "training": {
            "generation": "v2",
            "corpus": "rpg_cli.corpus (shape world)", "data": "tools/make_world_data.py plan.json",
            "families": plan.get("families"), "train_split": "train", "val_split": "val",
            "test_split_never_trained": "test",
            "vae": {"trainer": "tools/train_vae_v2.py",
                    # a warm start keeps the architecture of the VAE it began from: that folder, not a --size
                    "size": vm.get("size") or f"rpg-tiny (width {vx['params']['width']}, "
                                              f"{vx['params']['num_latents']} x {vx['params']['embed_dim']} tokens)",
                    **({"init_from": vm["init_from"]} if vm.get("init_from") else {}),
                    "steps": int(vm["step"]),
                    "wall_s": round(float(vm["wall_s"]), 1), "shapes": int(vm["shapes"]),
                    "val_l1": {k: round(float(v), 5) for k, v in vm["val"].items()},
                    "latent_std": round(float(vm["latent_std"]), 5), "bf16_autocast": bool(vm.get("bf16", True)),
                    "loss": "L1 to clamp(10 sdf, -1, 1) + 1e-5 KL; full and 1-4-view partial clouds; "
                            "half near-surface, half uniform volume supervision"},
            "dit": {"trainer": "tools/train_dit_v2.py", "size": dm.get("size"), "steps": int(dm["step"]),
                    "wall_s": round(float(dm["wall_s"]), 1),
                    # under --family-repeat an epoch draws some shapes more than once: its rows, not its shapes
                    ("rows_per_epoch" if (dm.get("recipe") or {}).get("family_repeat") else "shapes"): int(dm["shapes"]),
                    "val_mse": round(float(dm["val"]), 5), "views_per_sample": dm.get("views_per_sample"),
                    "cond_dropout": dm.get("cond_dropout"), "bf16_autocast": bool(dm.get("bf16", True)),
                    "vae_tag": dm.get("vae_tag"),
                    **({"val_step": dm["val_step"]} if dm.get("val_step") is not None else {}),
                    # a warm start: the shipped pair it began from, and whether it learned another VAE's space
                    **({"init_from": dm["init_from"], "new_latent_space": bool(dm.get("new_latent_space"))}
                       if dm.get("init_from") else {}),
                    **({"recipe": dm["recipe"]} if dm.get("recipe") else {})},
            "renders": "tools/make_world_data.py --views --appearance: bench camera protocol, seeded appearance, "
                       "112 px object crops; DINO inputs by the pipeline's preprocess_image (mask = depth > 0)",
        },
    }
    cfg = make_config(dx["dit_params"], vx["params"], dx["dino_config"], rpg=rpg, image_size=size)
    cfg["image_processor"]["params"] = {"size": size, "border_ratio": 0.15}
    save_pretrained({"model": dit, "vae": vae, "conditioner": cond}, out, config=cfg, dtype=dtype)
    m = from_pretrained(out)
    assert m.multiview and m.vae is not None
    _merge_training_json(out / "hunyuan3d-dit-v2-1" / "training.json", "training", rpg["training"])
    return out


def carry_comments(old_text: str, new_text: str) -> str:
    """`new_text` (a YAML dump) with the end-of-line comments of `old_text` put back on the lines that are still the
    same (`key: value`, compared without the comment): a config's measured defaults keep the figures behind them."""
    comments = {}
    for line in old_text.splitlines():
        body, sep, comment = line.partition("  # ")
        if sep and body.strip():
            comments[body.rstrip()] = comment
    return "".join(f"{line}  # {comments[line]}\n" if line in comments else f"{line}\n"
                   for line in new_text.splitlines())


def ship_decoder_finetune(vae_best: Path, base: Path = SHAPE_DIR, out: Path = SHAPE_DIR) -> Path:
    """A shape model whose VAE decoder was fine-tuned with the encoder frozen (`train_vae_v2.py --init-from BASE
    --freeze-encoder`): `base`'s DiT, conditioner, encoder and config, the export's decoder, written to `out`.

    Refused (SystemExit) unless the export's encoder side and scale_factor equal `base`'s to the bit: any other
    VAE would hand the DiT latents from another space. The config's `rpg.training.vae` gains a
    `decoder_finetune` entry (data, steps, wall time, validation); the other keys and defaults stay.
    """
    from rpg_cli.models.hunyuan.loader import from_pretrained, read_config, save_pretrained

    vx = torch.load(vae_best, weights_only=False)
    if not isinstance(vx, dict) or not {"params", "state_dict", "meta"} <= set(vx):
        raise SystemExit(f"{vae_best}: not a tools/train_vae_v2.py export (expected params, state_dict and meta)")
    base_model = from_pretrained(base)
    cfg = read_config(Path(base) / "hunyuan3d-dit-v2-1" / "config.yaml")
    old = base_model.vae.state_dict()
    new = vx["state_dict"]
    if set(old) != set(new):
        raise SystemExit(f"{vae_best}: its VAE has other parameters than {base}'s")
    moved = moved_encoder_keys(old, new)
    if moved or float(vx["params"]["scale_factor"]) != float(base_model.scale_factor):
        raise SystemExit(f"{vae_best}: its encoder ({', '.join(moved[:3]) or 'scale_factor'}) differs from {base}'s, "
                         "so the DiT would see latents from another space (train with --freeze-encoder --init-from)")
    m = vx["meta"]
    entry = {"trainer": "tools/train_vae_v2.py --freeze-encoder", "init_from": str(m.get("init_from")),
             "data": "tools/make_world_data.py (shape world) train split", "shapes": int(m["shapes"]),
             "steps": int(m["step"]), "wall_s": round(float(m["wall_s"]), 1),
             "val_l1": {k: round(float(v), 5) for k, v in m["val"].items()},
             "trained": "post_kl, transformer, geo_decoder"}
    rpg = dict(cfg.get("rpg") or {})
    training = dict(rpg.get("training") or {})
    training["vae"] = {**(training.get("vae") or {}), "decoder_finetune": entry}
    rpg["training"] = training
    cfg["rpg"] = rpg
    base_model.vae.load_state_dict(new)
    modules = {"model": base_model.dit, "vae": base_model.vae, "conditioner": base_model.conditioner}
    old_text = (Path(base) / "hunyuan3d-dit-v2-1" / "config.yaml").read_text()
    save_pretrained(modules, out, config=cfg)
    path = Path(out) / "hunyuan3d-dit-v2-1" / "config.yaml"
    path.write_text(carry_comments(old_text, path.read_text()))
    shipped = from_pretrained(out)
    assert shipped.vae is not None and read_config(path)["rpg"] == cfg["rpg"]
    _merge_training_json(Path(out) / "hunyuan3d-dit-v2-1" / "training.json", "training", training)
    return Path(out)


def ship_dit_finetune(dit_best: Path, base: Path = SHAPE_DIR, out: Path = SHAPE_DIR, data: Path | None = None) -> Path:
    """A DiT and conditioner fine-tuned from `base` (`train_dit_v2.py --init-from BASE`, a best.pt or an
    export_dit_ema.py file) under `base`'s VAE and config, written to `out`.

    Refused (SystemExit) unless the export has `base`'s DiT and DINO architecture and the VAE it trained on (the
    file its meta names) encodes as `base`'s does: the latents it learned are then the ones `base`'s VAE decodes.
    The config's `rpg.training.dit` gains a `finetune` entry (data, families, steps, wall time, validation,
    recipe); the other keys, defaults and their comments stay."""
    from rpg_cli.models.hunyuan.loader import from_pretrained, read_config, save_pretrained

    dx = torch.load(dit_best, weights_only=False)
    if not isinstance(dx, dict) or not {"dit_params", "dino_config", "dit", "conditioner", "meta"} <= set(dx):
        raise SystemExit(f"{dit_best}: not a tools/train_dit_v2.py export (expected dit_params, dino_config, dit, "
                         "conditioner and meta)")
    cfg_path = Path(base) / "hunyuan3d-dit-v2-1" / "config.yaml"
    cfg = read_config(cfg_path)
    base_model = from_pretrained(base)
    dino = cfg["conditioner"]["params"]["main_image_encoder"]["kwargs"]["config"]
    if dict(dx["dit_params"]) != dict(cfg["model"]["params"]) or dict(dx["dino_config"]) != dict(dino):
        raise SystemExit(f"{dit_best}: its DiT or conditioner has another architecture than {base}'s "
                         "(train with train_dit_v2.py --init-from)")
    m = dx["meta"]
    vae_file = Path(m.get("vae") or "")
    if not vae_file.is_file():
        raise SystemExit(f"{dit_best}: the VAE it trained on ({m.get('vae')}) is not there to check its latent space")
    vx = torch.load(vae_file, weights_only=False)
    moved = moved_encoder_keys(base_model.vae.state_dict(), vx["state_dict"])
    if moved or float(vx["params"]["scale_factor"]) != float(base_model.scale_factor):
        raise SystemExit(f"{dit_best}: its VAE {vae_file} encodes unlike {base}'s ({', '.join(moved[:3]) or 'scale_factor'})")
    recipe = m.get("recipe") or {}
    plans = [Path(data) / "train" / "plan.json"] if data else [C.RUNS / w / "train" / "plan.json" for w in ("world2", "world")]
    plan = next((json.loads(f.read_text()) for f in plans if f.exists()), {})
    entry = {"trainer": "tools/train_dit_v2.py --init-from", "init_from": str(m.get("init_from")),
             "data": "tools/make_world_data.py (shape world) train split, --views --appearance renders",
             "families": plan.get("families"),
             ("rows_per_epoch" if recipe.get("family_repeat") else "shapes"): int(m["shapes"]),
             "steps": int(m["step"]), "wall_s": round(float(m["wall_s"]), 1), "weights": m.get("weights"),
             "val_mse": round(float(m["val"]), 5), "views_per_sample": m.get("views_per_sample"),
             "cond_dropout": m.get("cond_dropout"), "latents_from": f"{vae_file.name} ({m.get('vae_tag')}; encoder "
                                                                  f"equal to the shipped VAE's)",
             **({"recipe": recipe} if recipe else {})}
    rpg = dict(cfg.get("rpg") or {})
    training = dict(rpg.get("training") or {})
    training["dit"] = {**(training.get("dit") or {}), "finetune": entry}
    rpg["training"] = training
    cfg["rpg"] = rpg
    base_model.dit.load_state_dict(dx["dit"])
    base_model.conditioner.load_state_dict(dx["conditioner"])
    modules = {"model": base_model.dit, "vae": base_model.vae, "conditioner": base_model.conditioner}
    old_text = cfg_path.read_text()
    save_pretrained(modules, out, config=cfg)
    path = Path(out) / "hunyuan3d-dit-v2-1" / "config.yaml"
    path.write_text(carry_comments(old_text, path.read_text()))
    shipped = from_pretrained(out)
    assert shipped.vae is not None and read_config(path)["rpg"]["training"]["dit"]["finetune"]["steps"] == entry["steps"]
    _merge_training_json(path.parent / "training.json", "training", training)
    return Path(out)


RPG_DEFAULT_KEYS = ("guidance", "decode_band", "cpu_dtype", "candidates")
"""The measured pipeline defaults `shape-v2 --set` may record in the config's `rpg` block."""


def _shape_v2_args(argv: list[str]):
    """`shape-v2 VAE_BEST DIT_BEST [OUT] [--set guidance=3 --set decode_band=null --set cpu_dtype=fp32]`.

    Values are read as YAML (`null`, numbers, strings) and checked as the pipeline checks them; an unknown key, a
    value without `=` or a value the pipeline would refuse is an argparse error (exit 2)."""
    import argparse

    import yaml

    ap = argparse.ArgumentParser(prog="ship_tiny.py shape-v2")
    ap.add_argument("vae", type=Path)
    ap.add_argument("dit", type=Path)
    ap.add_argument("out", type=Path, nargs="?", default=SHAPE_DIR)
    ap.add_argument("--data", type=Path, default=None,
                    help="the make_world_data.py folder the DiT trained on (default: runs/world2, else runs/world)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help=f"a measured default for the config's rpg block, one of {', '.join(RPG_DEFAULT_KEYS)}")
    args = ap.parse_args(argv)
    for path in (args.vae, args.dit):
        if not path.is_file():
            ap.error(f"{path}: no such export (a tools/train_vae_v2.py / train_dit_v2.py best.pt or export_dit_ema.py file)")
    extra = {}
    for item in args.sets:
        key, eq, value = item.partition("=")
        if not eq or key not in RPG_DEFAULT_KEYS:
            ap.error(f"--set {item!r}: expected KEY=VALUE with KEY one of {', '.join(RPG_DEFAULT_KEYS)}")
        extra[key] = yaml.safe_load(value)
    try:  # the pipeline's own checks of these keys, before anything is written
        from rpg_cli.errors import WeightsError
        from rpg_cli.stages.model_configs import _candidates, _cpu_dtype, _decode_band

        if "guidance" in extra and (isinstance(extra["guidance"], bool) or not isinstance(extra["guidance"], (int, float))
                                    or not extra["guidance"] > 0):
            raise WeightsError(f"--set: rpg.guidance must be a positive number, got {extra['guidance']!r}")
        _decode_band(extra.get("decode_band"), Path("--set"))
        _cpu_dtype(extra.get("cpu_dtype"), Path("--set"))
        _candidates(extra.get("candidates", 1), Path("--set"))
    except WeightsError as e:
        ap.error(str(e))
    args.rpg_extra = extra or None
    return args


def _tag(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


def ship_vggt(export: Path | None = None, out: Path = VGGT_DIR) -> Path:
    """A CA-VGGT trainer export -> the official VGGT layout in `out` (default: the shipped rpg-tiny folder).
    v1 exports (tools/train_vggt.py) record the legacy corpus; v2 exports (tools/train_vggt_v2.py, their
    meta has `size`) the shape world and the run's own views per sample."""
    from rpg_cli.models.vggt.vggt import VGGT, from_pretrained, save_pretrained

    vx = torch.load(export or C.RUNS / "vggt" / "export.pt", weights_only=False)
    cfg = json.loads(json.dumps(vx["config"]))
    meta = vx["meta"]
    v2 = "size" in meta
    lineage = ({"generation": "v2", "corpus": "rpg_cli.corpus (shape world)", "trainer": "tools/train_vggt_v2.py",
                "data": "tools/make_world_data.py --views --appearance (bench protocol, cameras per item)",
                "size": meta["size"], "init_from": meta.get("init_from"),
                "val": {k: round(float(v), 4) for k, v in (meta.get("val") or {}).items()},
                "bf16_autocast": bool(meta.get("bf16", False))} if v2 else CORPUS)
    cfg["rpg"] = {**(cfg.get("rpg") or {}), "kind": "ca-vggt", "max_views": 8,
                  "image_size": int(cfg.get("img_size", C.VGGT_IMAGE_SIZE)), "preprocess_mode": "object",
                  "training": {**lineage, "steps": int(meta["step"]), "wall_s": round(float(meta["elapsed"]), 1),
                               "final_loss_ema": round(float(meta["loss_ema"]), 5), "shapes": int(meta["shapes"]),
                               "views_per_sample": str(meta.get("views_per_sample", "1-6")),
                               **meta.get("stages", {})}}
    out = Path(out)
    old_cfg = out / "config.json" if (out / "config.json").exists() else VGGT_DIR / "config.json"
    if old_cfg.exists():  # keep the rpg keys others added (point source, mask refine, dtype); ours take precedence
        prev = json.loads(old_cfg.read_text()).get("rpg") or {}
        cfg["rpg"] = {**{k: v for k, v in prev.items() if k not in cfg["rpg"]}, **cfg["rpg"]}
    model = VGGT.from_config(cfg)
    model.load_state_dict(vx["state_dict"])
    save_pretrained(model, out, config=cfg)
    m = from_pretrained(out)
    assert m.kind == "ca-vggt"
    _merge_training_json(out / "training.json", "training", cfg["rpg"]["training"])
    return out


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "all"
    finetunes = {"shape-vae": (ship_decoder_finetune, "VAE_BEST", "a train_vae_v2.py --freeze-encoder best.pt file"),
                 "shape-dit": (ship_dit_finetune, "DIT_BEST", "a train_dit_v2.py --init-from best.pt or "
                                                               "export_dit_ema.py file")}
    if what in finetunes:  # ship_tiny.py shape-vae|shape-dit EXPORT [OUT] [--base DIR]: one network fine-tuned
        ship_one, arg, what_file = finetunes[what]
        argv, base = list(sys.argv), SHAPE_DIR  # --base: the shape folder whose other networks are kept
        if "--base" in argv:
            i = argv.index("--base")
            base = Path(argv[i + 1]) if i + 1 < len(argv) else None
            del argv[i:i + 2]
        if len(argv) not in (3, 4) or not Path(argv[2]).is_file() or base is None or not Path(base).is_dir():
            print(f"usage: ship_tiny.py {what} {arg} [OUT] [--base DIR]  ({arg}: {what_file}; DIR: the shipped "
                  "shape folder it was fine-tuned from, default the package's)", file=sys.stderr)
            sys.exit(2)
        try:
            ship_one(Path(argv[2]), Path(base), Path(argv[3]) if len(argv) == 4 else SHAPE_DIR)
        except SystemExit as e:  # a refused export: one line, exit 2, nothing written (it is checked before writing)
            print(f"ship_tiny.py {what}: {e}", file=sys.stderr)
            sys.exit(2)
        sys.exit(0)
    if what == "shape-v2":  # ship_tiny.py shape-v2 VAE_BEST DIT_BEST [OUT] [--set KEY=VALUE ...]
        args = _shape_v2_args(sys.argv[2:])
        ship_shape_v2(args.vae, args.dit, args.out, rpg_extra=args.rpg_extra, data=args.data)
        sys.exit(0)
    if what in ("shape", "all"):
        ship_shape()
    vggt_export = Path(sys.argv[2]) if len(sys.argv) > 2 else C.RUNS / "vggt" / "export.pt"
    if what in ("vggt", "all") and vggt_export.exists():  # ship_tiny.py vggt EXPORT [OUT]
        ship_vggt(vggt_export, Path(sys.argv[3]) if len(sys.argv) > 3 else VGGT_DIR)
