"""Export a DiT v2 trainer run's weight EMA (run/ema.pt over run/ckpt.pt, the same step) as a
tools/eval_dit_v2.py export, so the EMA's samples can be scored at any step the run stopped at; `--raw`
exports the checkpoint's own weights instead (a run that changed its objective a few hundred steps ago: the
EMA, decay 0.999, still holds most of the weights from before).

Usage: python tools/export_dit_ema.py [--raw] checkpoints/dit_v2-s-pair checkpoints/vae_v2-s/best.pt runs/dit_v2-s-pair/ema.pt
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_dit_v2 as D  # noqa: E402


def main() -> None:
    args = sys.argv[1:]
    raw = "--raw" in args
    args = [x for x in args if x != "--raw"]
    if len(args) != 3:
        raise SystemExit(__doc__)
    run, vae, out = (Path(x) for x in args)
    ckpt = torch.load(run / "ckpt.pt", weights_only=False)
    step = ckpt["run"]["step"]
    weights = dict(ckpt["model"])
    if not raw:
        ema = torch.load(run / D.EMA_FILE, weights_only=False)
        if ema["step"] != step:
            raise SystemExit(f"{run}: the EMA is of step {ema['step']}, the checkpoint of step {step}")
        weights.update({k: v.to(weights[k].dtype) for k, v in ema["shadow"].items()})
    vx = torch.load(vae, weights_only=False)
    args = ckpt["run"]["args"]  # a run records its architecture (older runs only their size preset)
    torch.save({"dit_params": args.get("dit_params") or D.dit_params(args["size"], vx["params"]),
                "dino_config": args.get("dino_config") or D.DINO_V2, "image_size": D.IMAGE_SIZE,
                "dit": {k[4:]: v for k, v in weights.items() if k.startswith("dit.")},
                "conditioner": {k[5:]: v for k, v in weights.items() if k.startswith("cond.")},
                "meta": {**_meta(ckpt["run"], step, D.vae_tag(vae), raw), "vae": str(vae)}}, out)
    print(f"{out}: {'raw' if raw else 'EMA'} weights at step {step}")


def _meta(run: dict, step: int, vae_tag: str, raw: bool = False) -> dict:
    """The export's lineage, as a best.pt of the trainer records it (ship_tiny.py reads it): the weights' latest
    validation at or before this step (`val_step` says which; NaN where the run never validated), the rows an
    epoch draws (`shapes`; more than the distinct shapes under `--family-repeat`) and the run's recipe."""
    args = run.get("args", {})
    validated = [h for h in run.get("history", []) if h.get("step", step + 1) <= step]
    keys = ("val_paired", "val") if raw else ("val_ema_paired", "val_ema")
    last = next((h for h in reversed(validated) if any(k in h for k in keys)), {})
    val = next((last[k] for k in keys if k in last), float("nan"))
    recipe = {k: args[k] for k in RECIPE_KEYS if args.get(k) is not None}
    return {"step": step, "val": float(val), "val_step": last.get("step"), "weights": "raw" if raw else "ema",
            "vae_tag": vae_tag, "wall_s": float(run.get("elapsed", 0.0)),
            "shapes": int(run.get("cursor", {}).get("n", 0)), "size": args.get("size"),
            "cond_dropout": args.get("cond_dropout"), "bf16": bool(args.get("bf16", False)),
            "pair_tokens": bool(args.get("pair_tokens", False)), "views_per_sample": f"1-{D.MAX_VIEWS}",
            "init_from": args.get("init_from"), "new_latent_space": bool(args.get("new_latent_space", False)),
            "recipe": recipe}


RECIPE_KEYS = ("batch", "t_sampling", "t_logit_mean", "t_logit_std", "pair_tokens", "half_tokens",
               "family_repeat")
"""The run arguments that shape what the weights learned (a resumed sitting keeps them), recorded on export."""


if __name__ == "__main__":
    main()
