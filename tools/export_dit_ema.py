"""Export a DiT v2 trainer run's weight EMA (run/ema.pt over run/ckpt.pt, the same step) as a
tools/eval_dit_v2.py export, so the EMA's samples can be scored at any step the run stopped at.

Usage: python tools/export_dit_ema.py checkpoints/dit_v2-s-pair checkpoints/vae_v2-s/best.pt runs/dit_v2-s-pair/ema.pt
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_dit_v2 as D  # noqa: E402


def main() -> None:
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    run, vae, out = (Path(x) for x in sys.argv[1:])
    ckpt = torch.load(run / "ckpt.pt", weights_only=False)
    ema = torch.load(run / D.EMA_FILE, weights_only=False)
    step = ckpt["run"]["step"]
    if ema["step"] != step:
        raise SystemExit(f"{run}: the EMA is of step {ema['step']}, the checkpoint of step {step}")
    weights = dict(ckpt["model"])
    weights.update({k: v.to(weights[k].dtype) for k, v in ema["shadow"].items()})
    vx = torch.load(vae, weights_only=False)
    size = ckpt["run"]["args"]["size"]
    torch.save({"dit_params": D.dit_params(size, vx["params"]),
                "dino_config": D.DINO_V2, "image_size": D.IMAGE_SIZE,
                "dit": {k[4:]: v for k, v in weights.items() if k.startswith("dit.")},
                "conditioner": {k[5:]: v for k, v in weights.items() if k.startswith("cond.")},
                "meta": {"step": step, "val": float("nan"), "weights": "ema", "vae_tag": D.vae_tag(vae)}}, out)
    print(f"{out}: EMA weights at step {step}")


if __name__ == "__main__":
    main()
