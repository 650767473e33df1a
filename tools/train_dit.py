"""Train DiT-tiny multi-view (`ShapeDiT` + `MultiViewConditioner` with a small DINOv2-layout ViT, jointly).

Flow matching in the ShapeVAE-tiny latent space (latents x scale_factor), Hunyuan3D-2.1 convention:
x_t = t * x1 + (1 - t) * x0 with x0 ~ N(0, I) noise, x1 data, target v = x1 - x0, t ~ U[0, 1] given raw.
Condition: 1-4 rendered views per sample (one count per batch), each through `preprocess_image`
(0.15 border crop, ImageNet normalisation) with its intrinsics moved to the crop (`crop_intrinsics`),
Plücker rays per DINO patch in the relative canonical frame: the world (shape and cameras) is rotated
about Y by the method.md §4 rule w.r.t. the sample's first view, so the target latents are those of the
rotated shape (precomputed for the 4 quarter turns with the trained VAE, posterior means, full clouds,
FPS from index 0). 10 % condition dropout (the whole context zeroed) for CFG.
Resumable (runs/dit/ckpt.pt); exports runs/dit/export.pt periodically and at the end, then ships.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

import tiny_common as C
from rpg_cli.geometry.cameras import rot_y_quarter, camera_centers, canonical_yaw_k, transform_cameras
from rpg_cli.geometry.plucker import patch_ray_embedding
from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner, crop_intrinsics, preprocess_image
from rpg_cli.models.hunyuan.dit import ShapeDiT
from rpg_cli.models.hunyuan.vae import ShapeVAE

LOG = C.RUNS / "logs" / "train_dit.log"
CKPT = C.RUNS / "dit" / "ckpt.pt"
EXPORT = C.RUNS / "dit" / "export.pt"
CACHE = C.RUNS / "dit" / "cache.pt"

IMAGE_SIZE = C.DIT_IMAGE_SIZE
DINO_CONFIG = C.DINO_CONFIG
dit_params = C.dit_params


def load_views(split: str = "train") -> dict[str, np.ndarray]:
    files = sorted(p for p in (C.DATA / split).glob("views_*.npz") if ".tmp" not in p.name)
    parts = [dict(np.load(p)) for p in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def cond_inputs(rgba: np.ndarray, K: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """One render `[H, W, 4]` uint8 + K -> (DINO image [3, S, S], intrinsics of that image [3, 3])."""
    img, box = preprocess_image(rgba[..., :3], rgba[..., 3], size=IMAGE_SIZE)
    return img, crop_intrinsics(torch.from_numpy(K).float(), box, IMAGE_SIZE)


IMG_CACHE = C.RUNS / "dit" / "cache_images.pt"


@torch.no_grad()
def build_image_cache() -> dict:
    """DINO inputs (fp16) and their intrinsics for every training view; independent of the VAE."""
    if IMG_CACHE.exists():
        return torch.load(IMG_CACHE, weights_only=False)
    views = load_views("train")
    imgs, Ks = [], []
    for vi in range(views["rgba"].shape[0]):
        vi_imgs, vi_K = [], []
        for v in range(views["rgba"].shape[1]):
            img, Kc = cond_inputs(views["rgba"][vi, v], views["K"][vi, v])
            vi_imgs.append(img.half())
            vi_K.append(Kc)
        imgs.append(torch.stack(vi_imgs))
        Ks.append(torch.stack(vi_K))
    out = dict(imgs=torch.stack(imgs), K=torch.stack(Ks), w2c=torch.from_numpy(views["w2c"]).float(),
               seed=torch.from_numpy(views["seed"]))
    C.save_ckpt(IMG_CACHE, **out)
    return out


@torch.no_grad()
def build_cache(vae: ShapeVAE, scale: float) -> dict:
    """Latents of the 4 quarter-turn rotations of every shape with views + the image cache."""
    geo = C.GeoData("train")
    img = build_image_cache()
    seed_to_geo = {int(s): i for i, s in enumerate(geo.cat["seed"])}
    keep = [i for i, s in enumerate(img["seed"].tolist()) if int(s) in seed_to_geo]
    pc, T = vae.config.pc_size, vae.config.num_latents
    lat = []
    for vi in keep:
        seed = int(img["seed"][vi])
        surf = geo.cat["surf"][seed_to_geo[seed]].astype(np.float32)
        rng = np.random.default_rng(seed)
        rows = C.surface_rows(surf[rng.choice(surf.shape[0], pc, replace=False)])
        per = []
        for j in range(4):
            R = rot_y_quarter(j)
            r = rows.clone()
            r[:, :3] = rows[:, :3] @ R.T
            r[:, 3:6] = rows[:, 3:6] @ R.T
            q = C.fps_rows(r, T, 0)
            per.append(vae.encode(r[None], q[None])[0] * scale)
        lat.append(torch.stack(per))
    k = torch.tensor(keep)
    return dict(lat=torch.stack(lat), imgs=img["imgs"][k], K=img["K"][k], w2c=img["w2c"][k], seed=img["seed"][k])


def sample_condition(cache: dict, idx: np.ndarray, n_views: int, rng: np.random.Generator
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> images [B, V, 3, S, S], rays [B, V, P, 6], target latents [B, T, C] in the canonical frame."""
    imgs, rays, lats = [], [], []
    nv_total = cache["imgs"].shape[1]
    for i in idx:
        vs = rng.choice(nv_total, n_views, replace=False)
        w2c = cache["w2c"][i, vs]
        k = canonical_yaw_k(camera_centers(w2c[0]))
        j = (-k) % 4
        S = torch.eye(4)
        S[:3, :3] = rot_y_quarter(j)
        w2c_c = transform_cameras(w2c, S)
        rays.append(patch_ray_embedding(cache["K"][i, vs], w2c_c, IMAGE_SIZE, IMAGE_SIZE, 14))
        imgs.append(cache["imgs"][i, vs].float())
        lats.append(cache["lat"][i, j])
    return torch.stack(imgs), torch.stack(rays), torch.stack(lats)


def export(dit, cond, vae_export: dict, meta: dict) -> None:
    C.save_ckpt(EXPORT, dit_params=dit_params(vae_export["params"]), dino_config=DINO_CONFIG,
                dit=dit.state_dict(), conditioner=cond.state_dict(), meta=meta, image_size=IMAGE_SIZE)
    C.log(LOG, f"exported step {meta['step']}")
    if os.environ.get("RPG_NO_SHIP"):  # keep the shipped weights fixed while training; ship later
        return
    try:
        import ship_tiny

        ship_tiny.ship_shape()
    except Exception as e:  # keep training; the ship step is retried at the next export
        C.log(LOG, f"ship failed: {type(e).__name__}: {e}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=35.0)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--export-every", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-cache-only", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    if args.image_cache_only:
        build_image_cache()
        return
    vae_export = torch.load(C.RUNS / "vae" / "export.pt", weights_only=False)
    vae = ShapeVAE(**vae_export["params"]).eval()
    vae.load_state_dict(vae_export["state_dict"])
    scale = float(vae_export["params"]["scale_factor"])
    if CACHE.exists():
        cache = torch.load(CACHE, weights_only=False)
    else:
        t0 = time.time()
        cache = build_cache(vae, scale)
        C.save_ckpt(CACHE, **cache)
        C.log(LOG, f"cache: {cache['lat'].shape[0]} shapes, {time.time() - t0:.0f}s, latent std "
                   f"{float(cache['lat'].std()):.3f}")
    dit = ShapeDiT(**dit_params(vae_export["params"]))
    cond = MultiViewConditioner(DINO_CONFIG, multiview=True)
    params = list(dit.parameters()) + list(cond.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.01)
    step, elapsed = 0, 0.0
    if CKPT.exists():
        st = torch.load(CKPT, weights_only=False)
        dit.load_state_dict(st["dit"])
        cond.load_state_dict(st["cond"])
        opt.load_state_dict(st["opt"])
        step, elapsed = st["step"], st["elapsed"]
        C.log(LOG, f"resumed at step {step}")
    C.log(LOG, f"dit params {sum(p.numel() for p in dit.parameters())}, conditioner "
               f"{sum(p.numel() for p in cond.parameters())}, shapes {cache['lat'].shape[0]}")
    rng = np.random.default_rng(args.seed + step)
    gen = torch.Generator().manual_seed(args.seed + step)
    budget = args.minutes * 60
    t_start = time.time() - elapsed
    last_export = time.time()
    ema = None
    n = cache["lat"].shape[0]
    while True:
        elapsed = time.time() - t_start
        if elapsed >= budget:
            break
        for g in opt.param_groups:
            g["lr"] = C.lr_at(elapsed / budget, args.lr)
        nv = int(rng.integers(1, 5))
        idx = rng.integers(0, n, args.batch)
        imgs, rays, x1 = sample_condition(cache, idx, nv, rng)
        ctx = cond(imgs, rays)
        drop = torch.rand(args.batch, generator=gen) < 0.1
        ctx = torch.where(drop[:, None, None], torch.zeros_like(ctx), ctx)
        x0 = torch.randn(x1.shape, generator=gen)
        t = torch.rand(args.batch, generator=gen)
        xt = t[:, None, None] * x1 + (1 - t[:, None, None]) * x0
        v = dit(xt, t, ctx)
        loss = (v - (x1 - x0)).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        step += 1
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        if step % 20 == 0:
            C.log(LOG, f"step {step} t {elapsed:.0f}s views {nv} loss {loss.item():.4f} ema {ema:.4f} "
                       f"lr {opt.param_groups[0]['lr']:.2e}")
        if step % 100 == 0:
            C.save_ckpt(CKPT, dit=dit.state_dict(), cond=cond.state_dict(), opt=opt.state_dict(), step=step,
                        elapsed=time.time() - t_start)
        if time.time() - last_export > args.export_every:
            export(dit, cond, vae_export, dict(step=step, elapsed=elapsed, loss_ema=ema, shapes=n))
            last_export = time.time()
    C.save_ckpt(CKPT, dit=dit.state_dict(), cond=cond.state_dict(), opt=opt.state_dict(), step=step,
                elapsed=time.time() - t_start)
    export(dit, cond, vae_export, dict(step=step, elapsed=time.time() - t_start, loss_ema=ema, shapes=n, final=True))
    C.log(LOG, "done")


if __name__ == "__main__":
    main()
