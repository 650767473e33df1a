"""Train the rpg-tiny v2 ShapeVAE (the exact `rpg_cli.models.hunyuan.vae.ShapeVAE`) on the shape world.

Data: `runs/world/<split>/geo_*.npz` from tools/make_world_data.py (train for training, val for the
validation loss); shards are read as they appear, so training can start while the generator runs.
Each step draws `--batch` shapes at the data cursor in one of three modes (as v1):
  full          pc_size surface rows (random subset), T FPS queries from a random start; supervision: half
                near-surface, half uniform volume points (the uniform half teaches the decoder to saturate at
                +-1 away from the surface, which is what lets hierarchical decoding skip the far field);
  partial_half  rows visible from 1-4 random directions, Q = T/2 FPS queries from index 0 (as the pipeline
  partial_T     encodes), or Q = T; supervision near the visible part.
Loss: L1 between the decoder output and clamp(10 sdf, -1, 1) (positive inside) + kl_weight * KL; bf16
autocast with fp32 master weights (`--fp32` to compare). Schedule by step (tools/train_common.py).

Resumable: `checkpoints/vae_v2-<size>/ckpt.pt` (model, optimiser with bf16 moments, step, schedule total,
data cursor, RNG states) + curve.json/png; `--minutes` bounds this sitting, SIGTERM saves and exits.
The best weights by validation L1 are exported to runs/vae_v2-<size>/best.pt (with scale_factor = 1 / std
of posterior means over training shapes); tools/ship_tiny.py ships from there.

`--init-from WEIGHTS --freeze-encoder` fine-tunes a shipped VAE's decoder side instead (its encoder, pre_kl and
scale_factor kept, so the DiT trained on its latents still applies; the run keeps both flags, and a resumed sitting
reads the architecture from WEIGHTS again); tools/ship_tiny.py shape-vae ships the result under that DiT.

Usage: python tools/train_vae_v2.py --size m --minutes 150 --total-steps 40000
       python tools/train_vae_v2.py --init-from src/rpg_cli/weights/rpg-tiny --freeze-encoder --run checkpoints/X
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tiny_common as C  # noqa: E402
import train_common as T  # noqa: E402
from rpg_cli.models.hunyuan.vae import ShapeVAE  # noqa: E402

BASE = dict(
    embed_dim=32, pc_sharpedge_size=0, point_feats=4, downsample_ratio=8, geo_decoder_downsample_ratio=1,
    geo_decoder_mlp_expand_ratio=4, geo_decoder_ln_post=True, num_freqs=8, include_pi=False, qkv_bias=False,
    qk_norm=True, label_type="binary", drop_path_rate=0.0, scale_factor=1.0, use_ln_post=True,
    num_encoder_layers=1,
)
SIZES: dict[str, dict] = {
    "xs": dict(BASE, num_latents=128, embed_dim=16, width=64, heads=4, num_decoder_layers=2, pc_size=1024),  # v1's
    "s": dict(BASE, num_latents=256, width=128, heads=4, num_decoder_layers=4, pc_size=4096),
    "m": dict(BASE, num_latents=512, width=256, heads=8, num_decoder_layers=4, pc_size=4096),
    "l": dict(BASE, num_latents=512, width=384, heads=8, num_decoder_layers=6, pc_size=4096),
}
KEEP_SURFACE, KEEP_VOLUME = 8192, 4096  # samples per shape kept in memory


class WorldGeo(T.ShardSet):
    """The geo shards of one split in memory (float16, subsampled to KEEP_*), in plan-item order."""

    kind = "geo"

    def arrays(self, npz) -> dict[str, np.ndarray]:
        out = {}
        for k in npz.files:
            v = npz[k]
            if k in ("surf", "near", "near_sdf"):  # every other sample: near[j] stays the jitter of surf[j]
                v = v[:, :: max(1, v.shape[1] // KEEP_SURFACE)]  # and both noise levels are kept
            elif k in ("vol", "vol_sdf"):
                v = v[:, :KEEP_VOLUME]
            out[k] = v
        return out


def make_batch(D: dict, ids: np.ndarray, rng: np.random.Generator, mode: str, n_sup: int, pc: int, T_: int):
    """-> surface rows [B, pc, 7], queries [B, Q, 7], xyz [B, M, 3], sdf [B, M]."""
    q_count = T_ if mode in ("full", "partial_T") else T_ // 2
    surfs, queries, xyzs, sdfs = [], [], [], []
    n_near = n_sup // 2
    n_vol = n_sup - n_near
    for i in ids:
        surf = D["surf"][i].astype(np.float32)
        near, near_sdf = D["near"][i].astype(np.float32), D["near_sdf"][i].astype(np.float32)
        vol, vol_sdf = D["vol"][i].astype(np.float32), D["vol_sdf"][i].astype(np.float32)
        if mode == "full":
            rows = surf[rng.choice(surf.shape[0], pc, replace=False)]
            start = int(rng.integers(0, pc))
            j = rng.choice(near.shape[0], n_near, replace=False)
            k = rng.choice(vol.shape[0], n_vol, replace=False)
            xyz, sdf = np.concatenate([near[j], vol[k]]), np.concatenate([near_sdf[j], vol_sdf[k]])
        else:
            centers = C.random_view_dirs(int(rng.integers(1, 5)), rng) * rng.uniform(2.5, 4.0)
            vis = np.flatnonzero(C.visible_mask(surf[:, :3], surf[:, 3:], centers))
            if vis.size < 64:
                vis = np.arange(surf.shape[0])
            rows = surf[rng.choice(vis, pc, replace=vis.size < pc)]
            start = 0
            # near samples were drawn around surf[j] in order (the first halves match): keep those of visible points
            nvis = vis[vis < near.shape[0]]
            j = rng.choice(nvis, n_near, replace=nvis.size < n_near) if nvis.size else rng.choice(near.shape[0], n_near)
            dmin, _ = cKDTree(surf[vis[:: max(1, vis.size // 1024)], :3]).query(vol, k=1)
            pool = np.flatnonzero(dmin < 0.15)
            if pool.size == 0:
                pool = j
                xyz_v, sdf_v = near, near_sdf
            else:
                xyz_v, sdf_v = vol, vol_sdf
            k = rng.choice(pool, n_vol, replace=pool.size < n_vol)
            xyz, sdf = np.concatenate([near[j], xyz_v[k]]), np.concatenate([near_sdf[j], sdf_v[k]])
        rows_t = C.surface_rows(rows)
        surfs.append(rows_t)
        queries.append(C.fps_rows(rows_t, q_count, start))
        xyzs.append(torch.from_numpy(xyz))
        sdfs.append(torch.from_numpy(sdf))
    return torch.stack(surfs), torch.stack(queries), torch.stack(xyzs), torch.stack(sdfs)


def forward_loss(vae: ShapeVAE, batch, kl_weight: float, sample: bool, bf16: bool,
                 latent_noise: torch.Tensor | None = None, gen: torch.Generator | None = None):
    """`latent_noise` [B] (latent units): each shape's latent gets that much extra Gaussian noise (drawn from `gen`)
    before decoding."""
    surf, q, xyz, sdf = batch
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        mean, logvar = vae.encode_moments(surf, q)
        mean, logvar = mean.float(), logvar.float()
        z = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean) if sample else mean
        if latent_noise is not None:
            z = z + latent_noise.view(-1, 1, 1) * torch.randn(z.shape, generator=gen)
        pred = vae.query_sdf(xyz, vae.decode(z)).float()
    target = (sdf * C.SDF_SCALE).clamp(-1, 1)
    rec = (pred - target).abs().mean()
    kl = 0.5 * (mean.square() + logvar.exp() - 1 - logvar).mean()
    sign = ((pred > 0) == (target > 0)).float().mean()
    return rec + kl_weight * kl, rec, kl, sign


@torch.no_grad()
def validate(vae: ShapeVAE, val: WorldGeo, n: int, pc: int, T_: int, bf16: bool,
             noised: float = 0.0) -> dict[str, float]:
    """Posterior-mean L1 and sign accuracy on the first `n` val shapes, full and partial, fixed draws; with
    `noised` > 0 also "full_noised": full clouds whose latents get that much Gaussian noise (fixed seed)."""
    vae.eval()
    out = {}
    for mode in ("full", "partial_half") + (("full_noised",) if noised > 0 else ()):
        rng = np.random.default_rng(1234)
        gen = torch.Generator().manual_seed(4321)
        recs, signs = [], []
        for s0 in range(0, min(n, len(val)), 8):
            ids = np.arange(s0, min(s0 + 8, n, len(val)))
            sigma = torch.full((len(ids),), noised) if mode == "full_noised" else None
            batch = make_batch(val.cat, ids, rng, mode.removesuffix("_noised"), 4096, pc, T_)
            _, rec, _, sign = forward_loss(vae, batch, 0.0, False, bf16, sigma, gen)
            recs.append(rec.item() * len(ids))
            signs.append(sign.item() * len(ids))
        m = min(n, len(val))
        out[mode] = sum(recs) / m
        out[mode + "_sign"] = sum(signs) / m
    vae.train()
    return out


@torch.no_grad()
def latent_std(vae: ShapeVAE, data: WorldGeo, pc: int, T_: int, bf16: bool, n: int = 64) -> float:
    vae.eval()
    rng = np.random.default_rng(99)
    zs = []
    for s0 in range(0, n, 8):
        ids = np.arange(s0, s0 + 8) % len(data)
        s, q, _, _ = make_batch(data.cat, ids, rng, "full", 8, pc, T_)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            zs.append(vae.encode(s, q).float())
    vae.train()
    return float(torch.cat(zs).std())


DECODER_PARTS = ("post_kl", "transformer", "geo_decoder")
"""The modules after the latent: what `--freeze-encoder` trains."""


def decoder_parameters(vae: ShapeVAE) -> list[torch.nn.Parameter]:
    """The decoder side's parameters; the encoder side (fourier embedder, encoder, pre_kl) gets requires_grad off."""
    out = []
    for name, module in vae.named_children():
        keep = name in DECODER_PARTS
        for p in module.parameters():
            p.requires_grad_(keep)
            if keep:
                out.append(p)
    return out


def make_vae(a) -> tuple[ShapeVAE, dict]:
    """A fresh `--size` VAE (posterior std small from the start), or `--init-from`'s VAE with its own weights."""
    if a.init_from is not None:
        from rpg_cli.models.hunyuan.loader import from_pretrained, read_config

        folder = Path(a.init_from)
        sub = folder / "hunyuan3d-dit-v2-1" if (folder / "hunyuan3d-dit-v2-1").is_dir() else folder
        params = dict(read_config(sub / "config.yaml")["vae"]["params"])
        vae = ShapeVAE(**params)
        vae.load_state_dict(from_pretrained(folder).vae.state_dict())
        return vae, params
    params = SIZES[a.size]
    vae = ShapeVAE(**params)
    with torch.no_grad():  # a small posterior std from the start, so sampled latents carry the signal
        e = params["embed_dim"]
        vae.pre_kl.weight[e:] *= 0.01
        vae.pre_kl.bias[e:] = a.logvar_bias
    return vae, params


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=sorted(SIZES), default="m")
    ap.add_argument("--minutes", type=float, default=30.0, help="wall time of this sitting")
    ap.add_argument("--total-steps", type=int, default=40000, help="schedule length (kept from the checkpoint)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--n-sup", type=int, default=4096)
    ap.add_argument("--lr", type=float, default=None,
                    help="base learning rate: a new run 4e-4; a resumed run keeps its own unless given (then recorded)")
    ap.add_argument("--extend-to", type=int, default=None,
                    help="lengthen a resumed run's schedule to this many steps (a warm restart of the cosine)")
    ap.add_argument("--tail", type=int, default=None, metavar="STEPS",
                    help="end a resumed run's schedule early: a cosine from its current lr to the floor over STEPS "
                         "more steps")
    ap.add_argument("--warmup", type=int, default=200, help="linear warm-up steps (kept from the checkpoint)")
    ap.add_argument("--kl-weight", type=float, default=1e-5)
    ap.add_argument("--logvar-bias", type=float, default=-8.0)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--val-shapes", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fp32", action="store_true", help="no bf16 autocast")
    ap.add_argument("--data", type=Path, default=C.RUNS / "world")
    ap.add_argument("--run", type=Path, default=None, help="checkpoint folder (default checkpoints/vae_v2-<size>)")
    ap.add_argument("--export", type=Path, default=None, help="best.pt and train.log folder (default runs/<run name>)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init-from", type=Path, default=None, metavar="WEIGHTS",
                    help="a new run starts from this Hunyuan3D-2.1 folder's VAE (its architecture and weights, e.g. "
                         "the shipped rpg-tiny v1) instead of a fresh --size one (the run keeps it)")
    ap.add_argument("--latent-noise", type=float, default=0.0, metavar="SIGMA",
                    help="decoder robustness: each training latent gets Gaussian noise of std U(0, SIGMA) in the DiT's "
                         "units (scale_factor * z has unit std), so latents a DiT samples slightly off decode to whole "
                         "shapes; the best weights are then picked on val latents noised at SIGMA / 2 (the run keeps it)")
    ap.add_argument("--freeze-encoder", action="store_true",
                    help="train the decoder side only (post_kl, transformer, geo_decoder): the latent space, hence "
                         "any DiT trained on it and the scale_factor, stays as it was (the run keeps it)")
    a = ap.parse_args()
    if a.tail is not None and a.tail < 1:
        ap.error(f"--tail {a.tail}: a tail is at least one step")
    if a.latent_noise > 0 and not (a.freeze_encoder and a.init_from is not None):
        # its units are a shipped DiT's, and a trained encoder would just grow its latents past the noise
        ap.error("--latent-noise needs --init-from WEIGHTS --freeze-encoder (a decoder for that folder's DiT)")
    if a.init_from is not None:  # checked before any work: a missing or wrong folder is one line, exit 2
        from rpg_cli.errors import WeightsError
        from rpg_cli.models.hunyuan.loader import from_pretrained

        try:
            if from_pretrained(a.init_from).vae is None:
                raise WeightsError(f"{a.init_from}: the folder has no VAE")
        except WeightsError as e:
            ap.error(f"--init-from: {e}")
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    run = a.run or T.CHECKPOINTS / f"vae_v2-{a.size}"
    export_dir = a.export or C.RUNS / run.name
    log = export_dir / "train.log"
    export_dir.mkdir(parents=True, exist_ok=True)
    a.bf16 = T.use_bf16_autocast(a.fp32, log)
    ckpt = run / "ckpt.pt"
    if ckpt.exists():  # a resumed run keeps how it started
        kept = torch.load(ckpt, weights_only=False, map_location="cpu")["run"]["args"]
        a.init_from = Path(kept["init_from"]) if kept.get("init_from") else None
        a.freeze_encoder = bool(kept.get("freeze_encoder", False))
        a.latent_noise = float(kept.get("latent_noise", 0.0))
    vae, params = make_vae(a)
    trained = decoder_parameters(vae) if a.freeze_encoder else list(vae.parameters())
    opt = torch.optim.AdamW(trained, lr=a.lr or T.DEFAULT_LR, weight_decay=0.0)
    np_rng = np.random.default_rng(a.seed)
    title = f"ShapeVAE v2-{a.size}: L1 to clamp(10 sdf)" if a.init_from is None else (
        f"ShapeVAE from {a.init_from.name}{' (decoder only)' if a.freeze_encoder else ''}: L1 to clamp(10 sdf)")
    if ckpt.exists():
        st = T.load_checkpoint(ckpt, vae, opt, np_rng)
        a.lr, note = T.sitting_lr(a.lr, st)
        if note:
            C.log(log, note)
        C.log(log, f"resumed at step {st.step} ({st.elapsed:.0f} s trained)")
        if a.extend_to and a.extend_to > st.total:
            C.log(log, f"schedule extended from {st.total} to {a.extend_to} steps")
            st.total = a.extend_to
        if a.tail is not None:
            C.log(log, T.start_tail(st, a.tail, a.lr, st.args.get("warmup", 500)))
    else:
        st = T.RunState(total=a.total_steps, args={**vars(a), "data": str(a.data), "run": str(run),
                                                   "init_from": str(a.init_from) if a.init_from else None})
        a.lr, _ = T.sitting_lr(a.lr, st)
    data, val = WorldGeo(a.data, "train"), WorldGeo(a.data, "val")
    while len(data) < a.batch:
        time.sleep(20)
        data.refresh()
    cursor = T.Cursor(**st.cursor) if st.cursor else T.Cursor(n=len(data), seed=a.seed)
    n_params = sum(p.numel() for p in vae.parameters())
    what = f"size {a.size}" if a.init_from is None else f"from {a.init_from}"
    C.log(log, f"{what}: {n_params / 1e6:.2f} M parameters"
               f"{f' ({sum(p.numel() for p in trained) / 1e6:.2f} M trained: the decoder side)' if a.freeze_encoder else ''}, "
               f"{len(data)} train / {len(val)} val shapes, bf16 {a.bf16}")
    pc, T_ = params["pc_size"], params["num_latents"]
    stop, timer = T.StopFlag(), T.Timer(a.minutes * 60, st.elapsed)
    ema = None
    while st.step < st.total and not stop.stop and not timer.over():
        if st.step % 200 == 0 and data.refresh() != cursor.n:  # more shards: the cursor covers them from the next epoch
            cursor.n = len(data)
        for g in opt.param_groups:
            g["lr"] = T.scheduled_lr(st, a.lr, st.args.get("warmup", 500))
        mode = np_rng.choice(["full", "partial_half", "partial_T"], p=[0.5, 0.35, 0.15])
        batch = make_batch(data.cat, cursor.take(a.batch), np_rng, mode, a.n_sup, pc, T_)
        sigma = torch.rand(a.batch) * (a.latent_noise / params["scale_factor"]) if a.latent_noise > 0 else None
        loss, rec, kl, sign = forward_loss(vae, batch, a.kl_weight, True, a.bf16, sigma)
        T.optimizer_step(opt, loss, vae.parameters())
        st.step += 1
        ema = T.running_mean(ema, rec.item())
        if st.step % 25 == 0:
            C.log(log, f"step {st.step} {mode} rec {rec.item():.4f} ema {ema:.4f} kl {kl.item():.3f} "
                       f"sign {sign.item():.3f} lr {opt.param_groups[0]['lr']:.2e} {timer.elapsed():.0f}s")
        if st.step % a.val_every == 0 or st.step == st.total:
            entry = {"step": st.step, "wall_s": round(timer.elapsed(), 1), "train": ema}
            if len(val):
                v = validate(vae, val, a.val_shapes, pc, T_, a.bf16, a.latent_noise / 2 / params["scale_factor"])
                picked = v["full_noised"] if a.latent_noise > 0 else v["full"]
                entry.update(val=picked, **{f"val_{k}": x for k, x in v.items()})
                if picked < st.best_val:
                    st.best_val, st.best_step = picked, st.step
                    std = latent_std(vae, data, pc, T_, a.bf16)
                    # a frozen encoder keeps the latent space, and with it the scale its DiT was trained at
                    scale = params["scale_factor"] if a.freeze_encoder else 1.0 / std
                    T.atomic_save({"params": dict(params, scale_factor=scale), "state_dict": vae.state_dict(),
                                   "meta": {"step": st.step, "val": v, "latent_std": std,
                                            "size": a.size if a.init_from is None else None,
                                            "init_from": str(a.init_from) if a.init_from else None,
                                            "freeze_encoder": a.freeze_encoder,
                                            "shapes": len(data), "wall_s": timer.elapsed(), "bf16": a.bf16}},
                                  export_dir / "best.pt")
            st.history.append(entry)
            C.log(log, f"eval {entry}")
            st.elapsed, st.cursor = timer.elapsed(), cursor.state()
            T.save_run(run, vae, opt, st, np_rng, title)
    st.elapsed, st.cursor = timer.elapsed(), cursor.state()
    T.save_run(run, vae, opt, st, np_rng, title)
    C.log(log, T.stopped_line(st, stop, timer))


if __name__ == "__main__":
    main()
