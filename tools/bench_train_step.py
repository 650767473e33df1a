"""Benchmark: seconds per training step of the v2 DiT (the trainer's own loss and optimiser step), fp32 vs bf16 autocast.

Random inputs at the trainer's shapes (batch, views, 112 px, the VAE's tokens), `tools/train_dit_v2.py`'s
`flow_loss` + `train_common.optimizer_step`; prints the median of `--repeats` steps after one warm-up. On a
CPU without native bf16 (AVX2 only) bf16 autocast is emulated and far slower, which is why the trainers
fall back to fp32 there (`train_common.use_bf16_autocast`).

`--init-from FOLDER` times the pair of a shipped shape model (e.g. src/rpg_cli/weights/rpg-tiny: its DiT,
its conditioner and its VAE's tokens) instead of a `--size` preset; `--hidden/--depth/--heads` override the
DiT's width, depth and heads of either, to time sizes between the presets.

Usage: python tools/bench_train_step.py [--size s | --init-from FOLDER] [--hidden H --depth D --heads N]
                                        [--dtype fp32,bf16] [--views 4] [--batch 16] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_common as T  # noqa: E402
import train_dit_v2 as D  # noqa: E402
from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner  # noqa: E402
from rpg_cli.models.hunyuan.dit import ShapeDiT  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=sorted(D.SIZES), default="s")
    ap.add_argument("--vae", type=Path, default=T.CHECKPOINTS / "vae_v2-s" / "best.pt")
    ap.add_argument("--dtype", default="fp32,bf16")
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--init-from", type=Path, default=None, help="a shipped shape model folder")
    ap.add_argument("--hidden", type=int, default=None)
    ap.add_argument("--depth", type=int, default=None)
    ap.add_argument("--heads", type=int, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.init_from is not None:
        from rpg_cli.errors import RpgError
        from rpg_cli.models.hunyuan.loader import from_pretrained

        try:
            m = from_pretrained(a.init_from)
        except (RpgError, OSError) as e:
            ap.error(f"--init-from {a.init_from}: {e}")
        params = dict(m.config["model"]["params"])
        dino = dict(m.config["conditioner"]["params"]["main_image_encoder"]["kwargs"]["config"])
        vp = {"num_latents": params["input_size"], "embed_dim": params["in_channels"]}
        name = a.init_from.name
    else:
        vp = torch.load(a.vae, weights_only=False)["params"]
        params, dino, name = D.dit_params(a.size, vp), D.DINO_V2, f"v2-{a.size}"
    for key, value in (("hidden_size", a.hidden), ("depth", a.depth), ("num_heads", a.heads)):
        if value is not None:
            params[key] = value
    g = torch.Generator().manual_seed(0)
    B, V, S = a.batch, a.views, D.IMAGE_SIZE
    imgs = torch.randn(B, V, 3, S, S, generator=g)
    rays = torch.randn(B, V, (S // D.DINO_V2["patch_size"]) ** 2, 6, generator=g)
    x1 = torch.randn(B, vp["num_latents"], vp["embed_dim"], generator=g)
    x0, t, drop = torch.randn(x1.shape, generator=g), torch.rand(B, generator=g), torch.zeros(B, dtype=torch.bool)
    for dtype in a.dtype.split(","):
        torch.manual_seed(0)
        model = D.Pair(ShapeDiT(**params), MultiViewConditioner(dino, multiview=True))
        n_dit = sum(p.numel() for p in model.dit.parameters()) / 1e6
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        times = []
        for i in range(a.repeats + 1):
            t0 = time.perf_counter()
            loss = D.flow_loss(model.dit, model.cond, imgs, rays, x1, x0, t, drop, dtype == "bf16")
            T.optimizer_step(opt, loss, model.parameters())
            if i:
                times.append(time.perf_counter() - t0)
        print(f"DiT {name} (hidden {params['hidden_size']}, depth {params['depth']}, {n_dit:.2f} M) batch {B} "
              f"views {V} threads {a.threads} {dtype}: "
              f"{statistics.median(times):.2f} s/step", flush=True)


if __name__ == "__main__":
    main()
