"""Train ShapeVAE-tiny (the exact `rpg_cli.models.hunyuan.vae.ShapeVAE`, config `tiny_common.VAE_PARAMS`).

Data: `runs/data/train/geo_*.npz` (tools/make_tiny_data.py), reloaded as shards appear.
Per step one batch of `--batch` shapes in one of three modes:
  full      pc_size surface rows drawn from the 16k samples, T = num_latents FPS queries (random start);
            supervision: near-surface + uniform points of the whole shape.
  partial   rows visible from 1-4 random camera directions (z-buffer + back-face test), resampled to
            pc_size; Q = T/2 (or T) FPS queries from start 0 as the pipeline does; supervision: near-surface
            samples of the visible points and uniform points within 0.15 of them.
Loss: L1 between the decoder output and clamp(10 * sdf, -1, 1) (positive inside) + kl_weight * KL
(posterior sampled during training). Time-based cosine LR over `--minutes`. Resumable: runs/vae/ckpt.pt.
At the end (and every `--export-every` s) the weights go to runs/vae/export.pt with scale_factor =
1 / std of the posterior means of training shapes (full clouds), and `tools/ship_tiny.py` is run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

import tiny_common as C
from rpg_cli.models.hunyuan.vae import ShapeVAE

LOG = C.RUNS / "logs" / "train_vae.log"
CKPT = C.RUNS / "vae" / "ckpt.pt"
EXPORT = C.RUNS / "vae" / "export.pt"


def make_batch(data: C.GeoData, rng: np.random.Generator, batch: int, mode: str, n_sup: int,
               pc: int, T: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> surface [B, pc, 7], queries [B, Q, 7], xyz [B, M, 3], target [B, M]."""
    D = data.cat
    ids = rng.integers(0, len(data), batch)
    q_count = T if mode in ("full", "partial_T") else T // 2
    surfs, queries, xyzs, targets = [], [], [], []
    n_near = n_sup * 2 // 3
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
            xyz = np.concatenate([near[j], vol[k]])
            sdf = np.concatenate([near_sdf[j], vol_sdf[k]])
        else:
            nv = int(rng.integers(1, 5))
            centers = C.random_view_dirs(nv, rng) * rng.uniform(2.5, 4.0)
            vis = np.flatnonzero(C.visible_mask(surf[:, :3], surf[:, 3:], centers))
            if vis.size < 64:
                vis = np.arange(surf.shape[0])
            rows = surf[rng.choice(vis, pc, replace=vis.size < pc)]
            start = 0
            j = rng.choice(vis, n_near, replace=vis.size < n_near)
            pool = rng.choice(vol.shape[0], 2048, replace=False)
            dmin, _ = cKDTree(surf[vis[:: max(1, vis.size // 1024)], :3]).query(vol[pool], k=1)
            keep = pool[dmin < 0.15]
            cand_sdf_idx = keep if keep.size else None
            if cand_sdf_idx is None:
                k = rng.choice(vis, n_vol, replace=True)
                xyz = np.concatenate([near[j], near[k]])
                sdf = np.concatenate([near_sdf[j], near_sdf[k]])
            else:
                k = rng.choice(cand_sdf_idx, n_vol, replace=cand_sdf_idx.size < n_vol)
                xyz = np.concatenate([near[j], vol[k]])
                sdf = np.concatenate([near_sdf[j], vol_sdf[k]])
        rows_t = C.surface_rows(rows)
        surfs.append(rows_t)
        queries.append(C.fps_rows(rows_t, q_count, start))
        xyzs.append(torch.from_numpy(xyz))
        targets.append(torch.from_numpy(sdf))
    return torch.stack(surfs), torch.stack(queries), torch.stack(xyzs), torch.stack(targets)


@torch.no_grad()
def latent_std(vae: ShapeVAE, data: C.GeoData, n: int = 48, seed: int = 123) -> float:
    """Std of posterior means over `n` training shapes (full clouds, FPS from index 0)."""
    rng = np.random.default_rng(seed)
    vae.eval()
    zs = []
    for _ in range(max(1, n // 8)):
        s, q, _, _ = make_batch(data, rng, 8, "full", 8, vae.config.pc_size, vae.config.num_latents)
        zs.append(vae.encode(s, q))
    vae.train()
    return float(torch.cat(zs).std())


FROZEN_SCALE: list[float] = []
"""Set in --decoder-only mode: the encoder is frozen, so the shipped scale_factor (and with it the DiT's
latent space) must stay exactly the one the DiT was trained with."""


BASE_META: dict = {}
"""--decoder-only: the metadata of the full-VAE training the fine-tune starts from."""


def export(vae: ShapeVAE, data: C.GeoData, meta: dict) -> None:
    if BASE_META:
        meta = dict(meta, base=dict(BASE_META))
    std = 1.0 / FROZEN_SCALE[0] if FROZEN_SCALE else latent_std(vae, data)
    params = dict(C.VAE_PARAMS, scale_factor=1.0 / std)
    C.save_ckpt(EXPORT, params=params, state_dict=vae.state_dict(), meta=dict(meta, latent_std=std))
    C.log(LOG, f"exported step {meta['step']} latent_std {std:.4f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=25.0)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--n-sup", type=int, default=1536)
    ap.add_argument("--lr", type=float, default=6e-4)
    ap.add_argument("--kl-weight", type=float, default=1e-5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--export-every", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--decoder-only", action="store_true",
                    help="fine-tune post_kl + transformer + geo_decoder on posterior means from runs/vae/export.pt "
                         "with the encoder frozen (latents, scale_factor and the DiT stay valid)")
    ap.add_argument("--init-from", default=None, help="warm-start weights (a ckpt.pt); optimizer starts fresh")
    ap.add_argument("--logvar-bias", type=float, default=-8.0,
                    help="initial pre_kl log-variance bias: a small posterior std from the start, so the "
                         "sampled latents carry the encoder's signal (sigma = 1 at init drowns it)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    LOG.parent.mkdir(parents=True, exist_ok=True)
    vae = ShapeVAE(**C.VAE_PARAMS)
    global CKPT
    if args.decoder_only:
        x = torch.load(EXPORT, weights_only=False)
        vae.load_state_dict(x["state_dict"])
        FROZEN_SCALE.append(float(x["params"]["scale_factor"]))
        BASE_META.update({k: v for k, v in x["meta"].items() if k != "base"})
        CKPT = C.RUNS / "vae" / "ckpt_decoder.pt"
        for mod in (vae.encoder, vae.pre_kl):
            mod.requires_grad_(False)
    elif args.init_from:
        vae.load_state_dict(torch.load(args.init_from, weights_only=False)["model"])
    with torch.no_grad():
        e = vae.config.embed_dim
        if not args.decoder_only:
            vae.pre_kl.weight[e:] *= 0.01
            vae.pre_kl.bias[e:] = args.logvar_bias
    opt = torch.optim.AdamW([p for p in vae.parameters() if p.requires_grad], lr=args.lr, weight_decay=0.0)
    step, elapsed = 0, 0.0
    if CKPT.exists():
        st = torch.load(CKPT, weights_only=False)
        vae.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        step, elapsed = st["step"], st["elapsed"]
        C.log(LOG, f"resumed at step {step}, {elapsed:.0f}s")
    data = C.GeoData("train")
    while len(data) < 8:
        time.sleep(10)
        data.refresh()
    rng = np.random.default_rng(args.seed + step)
    budget = args.minutes * 60
    t_start = time.time() - elapsed
    last_export = time.time()
    ema = None
    pc, T = vae.config.pc_size, vae.config.num_latents
    while True:
        elapsed = time.time() - t_start
        if elapsed >= budget:
            break
        if step % 100 == 0:
            data.refresh()
        for g in opt.param_groups:
            g["lr"] = C.lr_at(elapsed / budget, args.lr)
        mode = rng.choice(["full", "partial_half", "partial_T"], p=[0.5, 0.35, 0.15])
        surf, q, xyz, sdf = make_batch(data, rng, args.batch, mode, args.n_sup, pc, T)
        if args.decoder_only:
            with torch.no_grad():
                mean, logvar = vae.encode_moments(surf, q)
            z = mean
        else:
            mean, logvar = vae.encode_moments(surf, q)
            z = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean)
        pred = vae.query_sdf(xyz, vae.decode(z))
        target = (sdf * C.SDF_SCALE).clamp(-1, 1)
        rec = (pred - target).abs().mean()
        kl = 0.5 * (mean.square() + logvar.exp() - 1 - logvar).mean()
        loss = rec + args.kl_weight * kl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
        opt.step()
        step += 1
        ema = rec.item() if ema is None else 0.95 * ema + 0.05 * rec.item()
        if step % 20 == 0:
            sign_acc = ((pred > 0) == (target > 0)).float().mean().item()
            C.log(LOG, f"step {step} t {elapsed:.0f}s mode {mode} rec {rec.item():.4f} ema {ema:.4f} "
                       f"kl {kl.item():.3f} sign {sign_acc:.3f} lr {opt.param_groups[0]['lr']:.2e} shapes {len(data)}")
        if step % 100 == 0:
            C.save_ckpt(CKPT, model=vae.state_dict(), opt=opt.state_dict(), step=step, elapsed=time.time() - t_start)
        if time.time() - last_export > args.export_every:
            export(vae, data, dict(step=step, elapsed=elapsed, rec_ema=ema, shapes=len(data)))
            last_export = time.time()
    C.save_ckpt(CKPT, model=vae.state_dict(), opt=opt.state_dict(), step=step, elapsed=time.time() - t_start)
    export(vae, data, dict(step=step, elapsed=time.time() - t_start, rec_ema=ema, shapes=len(data), final=True))
    C.log(LOG, "done")


if __name__ == "__main__":
    main()
