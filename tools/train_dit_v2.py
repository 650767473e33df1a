"""Train the rpg-tiny v2 multi-view DiT (`ShapeDiT` + `MultiViewConditioner`, jointly) on the shape world.

Flow matching in the latent space of a trained v2 ShapeVAE (`--vae runs/vae_v2-<size>/best.pt`, latents
times its scale_factor), Hunyuan3D-2.1 convention: x_t = t x1 + (1 - t) x0, x0 ~ N(0, I) noise, x1 data,
target v = x1 - x0, t ~ U[0, 1] (or logit-normal, `--t-sampling`); `--pair-tokens` reorders each target
latent's tokens onto its noise tokens (`pair_tokens`: the same set, an optimal-transport coupling within it).

Data (tools/make_world_data.py, one plan): `geo_*.npz` for the shapes and `views_*.npz` (`--views V
--appearance`) for their renders, joined on the plan item.
- Condition: 1-4 views per sample (one count per batch). Each view goes through the pipeline's own
  `preprocess_image` (mask = rendered depth > 0, 0.15 border, ImageNet normalisation) with its intrinsics
  moved to the crop (`crop_intrinsics`), exactly as the segment stage prepares a user's images.
  Plücker rays per DINO patch in the relative canonical frame: the world is turned about Y by the
  method.md §4 rule w.r.t. the sample's first view (`canonical_yaw_k`), so the target latents are those
  of the turned shape.
- Targets: posterior means of the full cloud (pc_size surface rows, FPS queries from index 0) for the
  4 quarter turns of every shape, computed once per VAE and cached (`--latents`, default
  runs/dit_v2_latents/<split>/<vae tag>/lat_<item>.pt, fp16), shared by every run on the same VAE file.
- 10 % condition dropout (the context zeroed) for classifier-free guidance.
- Validation: the flow-matching MSE on the first `--val-shapes` val items at fixed draws (noise, t on a
  grid, 4 views), so runs of different sizes compare at equal wall time. A `--pair-tokens` run validates
  with its targets paired too (`val_paired`, `val_ema_paired`, `val_ema_paired_uncond` in the curve) and
  chooses its best weights by that; a run that turns pairing on starts its best anew (logged).

`--init-from FOLDER` starts a new run from a shipped shape model's DiT and conditioner (their sizes, recorded in the
run; `--size` is then unused), in that model's latent space: `--vae` must encode as FOLDER's VAE does, e.g. the
decoder fine-tune `train_vae_v2.py --init-from FOLDER --freeze-encoder` exports (`shipped_start`). With
`--new-latent-space` the pair is a warm start for another VAE's space of the same tokens x channels (a VAE trained
afresh, e.g. `train_vae_v2.py --size xs`): its image features and attention carry over, the DiT relearns the tokens.

Resumable as the other v2 trainers (tools/train_common.py): `checkpoints/dit_v2-<size>/ckpt.pt` + curve;
the best weights by validation loss go to runs/dit_v2-<size>/best.pt with the VAE's lineage; tools/ship_tiny.py
ships the pair.

Usage: python tools/train_dit_v2.py --size m --vae runs/vae_v2-m/best.pt --minutes 60 --total-steps 20000
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tiny_common as C  # noqa: E402
import train_common as T  # noqa: E402
from rpg_cli.geometry.cameras import camera_centers, canonical_yaw_k, rot_y_quarter, transform_cameras  # noqa: E402
from rpg_cli.geometry.plucker import patch_ray_embedding  # noqa: E402
from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner, crop_intrinsics, preprocess_image  # noqa: E402
from rpg_cli.models.hunyuan.dit import ShapeDiT  # noqa: E402
from rpg_cli.models.hunyuan.vae import ShapeVAE  # noqa: E402

IMAGE_SIZE = 112
MAX_VIEWS = 4
EMA_FILE = "ema.pt"
DINO_V2: dict = dict(C.DINO_CONFIG, hidden_size=128, num_hidden_layers=4, num_attention_heads=4,
                     image_size=IMAGE_SIZE)
SIZES: dict[str, dict] = {
    "s": dict(hidden_size=192, depth=6, num_heads=6),
    "m": dict(hidden_size=256, depth=8, num_heads=8),
    "l": dict(hidden_size=320, depth=10, num_heads=8),
}


def dit_params(size: str, vae_params: dict, patch_size: int = DINO_V2["patch_size"]) -> dict:
    """The DiT of preset `size` on `vae_params`' tokens, its context the conditioner's: 1 + (S / patch)² tokens of
    DINO_V2's width per view, MAX_VIEWS views."""
    patches = (IMAGE_SIZE // patch_size) ** 2
    return dict(input_size=vae_params["num_latents"], in_channels=vae_params["embed_dim"],
                context_dim=DINO_V2["hidden_size"], mlp_ratio=4.0, norm_type="layer", qk_norm_type="rms",
                qk_norm=True, text_len=MAX_VIEWS * (1 + patches), qkv_bias=False, with_decoupled_ca=False,
                use_pos_emb=False, use_attention_pooling=False, guidance_cond_proj_dim=None, num_moe_layers=0,
                num_experts=2, moe_top_k=1, **SIZES[size])


class WorldViews(T.ShardSet):
    """The views shards of one split, as DINO inputs: images [n, V, 3, S, S] fp16, K of the crop, w2c.

    The preprocessed arrays are cached beside each shard (`dino112_views_*.npz`, a regenerable cache)."""

    kind = "views"

    def arrays(self, npz) -> dict[str, np.ndarray]:
        T.require_item_cameras(npz)
        cache = self.dir / f"dino{IMAGE_SIZE}_{Path(npz.fid.name).name}" if hasattr(npz, "fid") else None
        if cache is not None and cache.exists():
            with np.load(cache) as c:
                return {k: c[k] for k in c.files}
        out = self._dino_inputs(npz)
        if cache is not None:
            tmp = cache.with_name(cache.stem + ".tmp.npz")
            np.savez(tmp, **out)
            tmp.replace(cache)
        return out

    @staticmethod
    def _dino_inputs(npz) -> dict[str, np.ndarray]:
        rgba, depth, K = npz["rgba"], npz["depth"], npz["K"]
        n, v = rgba.shape[:2]
        imgs = np.zeros((n, v, 3, IMAGE_SIZE, IMAGE_SIZE), np.float16)
        Ks = np.zeros((n, v, 3, 3), np.float32)
        for i in range(n):
            for j in range(v):
                img, Kc = cond_inputs(rgba[i, j, ..., :3], depth[i, j] > 0, K[i, j])
                imgs[i, j], Ks[i, j] = img.half().numpy(), Kc.numpy()
        return {"imgs": imgs, "K": Ks, "w2c": npz["w2c"], "item": npz["item"]}


class GeoSurface(T.ShardSet):
    """Only the surface samples (and plan item, seed) of the geo shards: what the latents are encoded from."""

    kind = "geo"

    def arrays(self, npz) -> dict[str, np.ndarray]:
        return {k: npz[k] for k in ("surf", "seed", "item")}


def cond_inputs(rgb: np.ndarray, mask: np.ndarray, K: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """One rendered view (uint8 RGB, foreground mask, intrinsics) -> (DINO input [3, S, S], its intrinsics)."""
    if not mask.any():  # an empty render (never expected): the whole image
        mask = np.ones_like(mask)
    img, box = preprocess_image(rgb, mask, size=IMAGE_SIZE)
    return img, crop_intrinsics(torch.from_numpy(np.asarray(K, np.float32)), box, IMAGE_SIZE)


def vae_tag(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


@torch.no_grad()
def quarter_turn_latents(vae: ShapeVAE, surf: np.ndarray, seed: int, scale: float, bf16: bool,
                         tokens: int | None = None) -> torch.Tensor:
    """One shape's surface samples [S, 6] -> posterior means of its 4 quarter turns about Y [4, T, C] * scale,
    T = `tokens` farthest-point queries (default the VAE's num_latents; half of it is what the pipeline's
    pad/interp encode and invert)."""
    pc, T_ = vae.config.pc_size, tokens or vae.config.num_latents
    rng = np.random.default_rng(seed)
    rows = C.surface_rows(surf[rng.choice(surf.shape[0], pc, replace=False)].astype(np.float32))
    turned, queries = [], []
    for j in range(4):
        R = rot_y_quarter(j)
        r = rows.clone()
        r[:, :3], r[:, 3:6] = rows[:, :3] @ R.T, rows[:, 3:6] @ R.T
        turned.append(r)
        queries.append(C.fps_rows(r, T_, 0))
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        z = vae.encode(torch.stack(turned), torch.stack(queries))
    return z.float() * scale


def latent_table(vae: ShapeVAE, vae_file: Path, scale: float, geo: GeoSurface, cache_dir: Path, bf16: bool,
                 log: Path, only: set[int] | None = None, tokens: int | None = None) -> dict[int, torch.Tensor]:
    """item -> [4, T, C] latents for the geo items (those in `only`, if given), computed in chunks of 50 and
    cached (fp16) in cache_dir/<vae tag>/ (cache_dir/<vae tag>-t<tokens>/ for another token count)."""
    out: dict[int, torch.Tensor] = {}
    d = cache_dir / (vae_tag(vae_file) + (f"-t{tokens}" if tokens else ""))
    items, seeds, surf = geo.cat["item"], geo.cat["seed"], geo.cat["surf"]
    order = np.argsort(items)
    if only is not None:
        order = np.asarray([i for i in order if int(items[i]) in only], np.int64)
    t0 = time.time()
    for s0 in range(0, len(order), 50):
        idx = order[s0:s0 + 50]
        path = d / f"lat_{int(items[idx[0]]):07d}.pt"
        if path.exists():
            blob = torch.load(path, weights_only=True)
            if blob["items"].tolist() == items[idx].tolist():
                out.update({int(i): z for i, z in zip(blob["items"].tolist(), blob["lat"])})
                continue
        lat = torch.stack([quarter_turn_latents(vae, surf[i], int(seeds[i]), scale, bf16, tokens) for i in idx]).half()
        T.atomic_save({"items": torch.from_numpy(items[idx]), "lat": lat}, path)
        out.update({int(i): z for i, z in zip(items[idx].tolist(), lat)})
        C.log(log, f"latents: {len(out)}/{len(order)} shapes, {time.time() - t0:.0f} s")
    return out


def view_condition(views: dict, row: int, vs: np.ndarray, patch_size: int = DINO_V2["patch_size"]
                   ) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Views `vs` of one row -> images [V, 3, S, S], rays [V, P, 6] (one per `patch_size` patch) in the relative
    canonical frame of the first view, and the quarter turn j about Y that takes the world there (latent turn j is
    the matching target)."""
    w2c = torch.from_numpy(views["w2c"][row, vs])
    j = (-canonical_yaw_k(camera_centers(w2c[0]))) % 4
    S = torch.eye(4)
    S[:3, :3] = rot_y_quarter(j)
    rays = patch_ray_embedding(torch.from_numpy(views["K"][row, vs]), transform_cameras(w2c, S),
                               IMAGE_SIZE, IMAGE_SIZE, patch_size)
    return torch.from_numpy(views["imgs"][row, vs].astype(np.float32)), rays, int(j)


def sample_condition(views: dict, rows: np.ndarray, lat: dict[int, torch.Tensor], n_views: int,
                     rng: np.random.Generator, patch_size: int = DINO_V2["patch_size"]
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> images [B, V, 3, S, S], rays [B, V, P, 6], target latents [B, T, C] in the relative canonical frame."""
    imgs, rays, lats = [], [], []
    total = views["imgs"].shape[1]
    for r in rows:
        vs = np.sort(rng.choice(total, n_views, replace=False)) if n_views < total else np.arange(total)
        vs = rng.permutation(vs)
        img, ray, j = view_condition(views, r, vs, patch_size)
        imgs.append(img)
        rays.append(ray)
        lats.append(lat[int(views["item"][r])][j].float())
    return torch.stack(imgs), torch.stack(rays), torch.stack(lats)


def draw_t(n: int, gen: torch.Generator, mode: str = "uniform", mean: float = 0.0, std: float = 1.0) -> torch.Tensor:
    """Flow times of one batch `[n]`: U[0, 1] (`uniform`), or `logit-normal` as SD3 draws them, sigmoid(N(mean,
    std)): a negative mean puts more of them near the noise end (t = 0), where a sample's shape is decided."""
    if mode == "uniform":
        return torch.rand(n, generator=gen)
    if mode == "logit-normal":
        return torch.sigmoid(mean + std * torch.randn(n, generator=gen))
    raise ValueError(f"t sampling {mode!r}: uniform or logit-normal")


VAL_KEYS = ("val", "val_ema", "val_ema_uncond")  # curve keys: raw, weight EMA, weight EMA with the context zeroed
VAL_KEYS_PAIRED = ("val_paired", "val_ema_paired", "val_ema_paired_uncond")  # the same, targets paired
HALF_SUFFIX = "_half"  # the weight EMA's conditional MSE on half-token latents (`--half-tokens` runs)


def pair_tokens(x1: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
    """Data latents `[B, T, C]` with each sample's tokens reordered onto the noise tokens `x0` they are paired
    with: the assignment of least total squared distance (scipy's linear_sum_assignment, float64).

    A latent is a set: the VAE decoder and the DiT (no position embedding) treat any order of its tokens alike,
    so the reordered latent is the same shape. Paired so, the straight path from each noise token runs to a
    near data token (optimal-transport coupling within one set) instead of a random one, and the velocity
    target near t = 0 says which token goes where rather than only the set's mean token."""
    from scipy.optimize import linear_sum_assignment

    out = torch.empty_like(x1)
    for b in range(x1.shape[0]):
        cost = torch.cdist(x0[b].double(), x1[b].double()).square().numpy()
        rows, cols = linear_sum_assignment(cost)
        out[b, torch.from_numpy(rows)] = x1[b, torch.from_numpy(cols)]
    return out


def flow_loss(dit: ShapeDiT, cond: MultiViewConditioner, imgs, rays, x1, x0, t, drop, bf16: bool) -> torch.Tensor:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        ctx = cond(imgs, rays)
        ctx = torch.where(drop[:, None, None], torch.zeros_like(ctx), ctx)
        xt = t[:, None, None] * x1 + (1 - t[:, None, None]) * x0
        v = dit(xt, t, ctx).float()
    return (v - (x1 - x0)).square().mean()


@torch.no_grad()
def validate(dit, cond, views: dict, lat: dict, n: int, bf16: bool, uncond: bool = False,
             paired: bool = False) -> float | tuple[float, float]:
    """Flow MSE on the first n val items: 4 views, t on a fixed grid, fixed noise. With `uncond`, also the
    MSE of the same draws with the context zeroed (CFG's unconditional branch) -> (conditional, unconditional):
    their difference is what the images and rays buy the DiT. With `paired`, each target's tokens are first
    reordered onto their noise (`pair_tokens`), the objective a `--pair-tokens` run trains: it compares only
    with other paired values."""
    dit.eval()
    cond.eval()
    rng = np.random.default_rng(4321)
    gen = torch.Generator().manual_seed(4321)
    rows = [r for r in range(len(views["item"])) if int(views["item"][r]) in lat][:n]
    losses, losses_u = [], []
    for s0 in range(0, len(rows), 8):
        rr = np.asarray(rows[s0:s0 + 8])
        imgs, rays, x1 = sample_condition(views, rr, lat, MAX_VIEWS, rng, cond.patch_size)
        for t_val in (0.2, 0.5, 0.8):
            x0 = torch.randn(x1.shape, generator=gen)
            target = pair_tokens(x1, x0) if paired else x1
            t = torch.full((len(rr),), t_val)
            drop = torch.zeros(len(rr), dtype=torch.bool)
            losses.append(flow_loss(dit, cond, imgs, rays, target, x0, t, drop, bf16).item() * len(rr))
            if uncond:
                losses_u.append(flow_loss(dit, cond, imgs, rays, target, x0, t, ~drop, bf16).item() * len(rr))
    dit.train()
    cond.train()
    den = 3 * max(len(rows), 1)
    return (sum(losses) / den, sum(losses_u) / den) if uncond else sum(losses) / den


def joined(views: T.ShardSet, lat: dict) -> np.ndarray:
    """Rows of the views set whose shape has latents."""
    return np.asarray([r for r in range(len(views)) if int(views.cat["item"][r]) in lat], np.int64)


class StartError(ValueError):
    """`--init-from` cannot start this run (a folder that is not a usable shape model, or a VAE of another space)."""


def repatched_embedding(weight: torch.Tensor, patch: int) -> torch.Tensor:
    """A patch embedding `[D, C, p, p]` for `patch` px patches whose tokens of a patch resized to p px equal the
    old ones (FlexiViT's pseudo-inverse resize): with B the bilinear resize p -> `patch` (antialiased when
    smaller) as a matrix, w' = pinv(Bᵀ) w, so that <x, w> = <B x, w'> for every patch x B preserves exactly."""
    d, c, p, _ = weight.shape
    if patch == p:
        return weight.clone()
    basis = torch.eye(p * p, dtype=torch.float64).reshape(p * p, 1, p, p)
    resized = F.interpolate(basis, size=(patch, patch), mode="bilinear", align_corners=False, antialias=patch < p)
    b = resized.reshape(p * p, patch * patch).T  # [patch², p²]: x' = B x
    w = weight.double().reshape(d * c, p * p).T  # [p², D·C]
    return (torch.linalg.pinv(b.T) @ w).T.reshape(d, c, patch, patch).to(weight.dtype)


def repatched_positions(pos: torch.Tensor, side: int) -> torch.Tensor:
    """Position embeddings `[1, 1 + s², D]` resampled bicubically to a `side` x `side` grid (the rule of
    `Dinov2Embeddings.interpolate_pos_encoding`, so a model given the new grid's image sees what it did)."""
    n, dim = pos.shape[1] - 1, pos.shape[-1]
    s = int(round(n**0.5))
    grid = pos[:, 1:].reshape(1, s, s, dim).permute(0, 3, 1, 2).float()
    grid = F.interpolate(grid, size=(side, side), mode="bicubic", align_corners=False)
    return torch.cat([pos[:, :1].float(), grid.permute(0, 2, 3, 1).reshape(1, side * side, dim)], 1).to(pos.dtype)


def shipped_start(folder: Path, vx: dict, new_space: bool = False, patch_size: int | None = None
                  ) -> tuple[dict, dict, dict[str, torch.Tensor]]:
    """A shipped shape model (official layout, e.g. src/rpg_cli/weights/rpg-tiny) as the start of a new run:
    -> (its DiT params, its DINO config, a `Pair` state dict of its DiT and conditioner).

    `patch_size` other than the folder's cuts the conditioner's views finer (or coarser): its patch embedding is
    resized by `repatched_embedding`, its position embeddings by `repatched_positions`, and the DiT's context
    length follows; everything else carries over as it is.

    By default the run fine-tunes that pair in its own latent space, so the `--vae` export `vx` must encode
    exactly as the folder's VAE does (encoder side and scale_factor equal to the bit; a `train_vae_v2.py
    --init-from FOLDER --freeze-encoder` export qualifies). With `new_space` the pair is only a warm start for
    the latent space of another VAE of the same token shape (tokens x channels): the conditioner's image
    features and the DiT's attention carry over, the DiT relearns what the tokens mean. Anything else is a
    StartError naming what differs."""
    from rpg_cli.errors import RpgError
    from rpg_cli.models.hunyuan.loader import from_pretrained

    try:
        m = from_pretrained(folder)
    except (RpgError, OSError) as e:
        raise StartError(f"--init-from {folder}: {e}") from None
    if not m.multiview or m.vae is None:
        raise StartError(f"--init-from {folder}: a multi-view shape model with its VAE is needed")
    dino = dict(m.config["conditioner"]["params"]["main_image_encoder"]["kwargs"]["config"])
    params = dict(m.config["model"]["params"])
    patches = (IMAGE_SIZE // DINO_V2["patch_size"]) ** 2
    if (dino.get("image_size"), dino.get("patch_size")) != (IMAGE_SIZE, DINO_V2["patch_size"]) \
            or params.get("text_len") != MAX_VIEWS * (1 + patches):
        raise StartError(f"--init-from {folder}: its conditioner reads {dino.get('image_size')} px images in "
                         f"{dino.get('patch_size')} px patches, context {params.get('text_len')}; this trainer "
                         f"feeds {IMAGE_SIZE} px, {DINO_V2['patch_size']} px patches, {MAX_VIEWS} views")
    shape = (int(vx["params"]["num_latents"]), int(vx["params"]["embed_dim"]))
    if shape != (int(params["input_size"]), int(params["in_channels"])):
        raise StartError(f"--vae: its latents are {shape[0]} tokens x {shape[1]} channels, {folder}'s DiT reads "
                         f"{params['input_size']} x {params['in_channels']}")
    if not new_space:  # a fine-tune in the folder's own space: the encoder must be its, to the bit
        moved = T.moved_encoder_keys(m.vae.state_dict(), vx["state_dict"])
        if moved or float(vx["params"]["scale_factor"]) != float(m.scale_factor):
            raise StartError(f"--vae: its encoder ({', '.join(moved[:3]) or 'scale_factor'}) differs from {folder}'s, "
                             "so the DiT would train on latents of another space (export one with train_vae_v2.py "
                             f"--init-from {folder} --freeze-encoder)")
    state = {f"dit.{k}": v.detach().float().clone() for k, v in m.dit.state_dict().items()}
    state.update({f"cond.{k}": v.detach().float().clone() for k, v in m.conditioner.state_dict().items()})
    if patch_size is not None and patch_size != dino["patch_size"]:
        emb = "cond.main_image_encoder.model.embeddings."
        state[emb + "patch_embeddings.projection.weight"] = repatched_embedding(
            state[emb + "patch_embeddings.projection.weight"], patch_size)
        state[emb + "position_embeddings"] = repatched_positions(state[emb + "position_embeddings"],
                                                                 IMAGE_SIZE // patch_size)
        dino = dict(dino, patch_size=patch_size)
        params = dict(params, text_len=MAX_VIEWS * (1 + (IMAGE_SIZE // patch_size) ** 2))
    return params, dino, state


class Pair(torch.nn.Module):
    """The DiT and its conditioner as one module, so one optimiser and one checkpoint hold both."""

    def __init__(self, dit: ShapeDiT, cond: MultiViewConditioner) -> None:
        super().__init__()
        self.dit, self.cond = dit, cond


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=sorted(SIZES), default="m")
    ap.add_argument("--vae", type=Path, default=None, help="a v2 VAE export (runs/vae_v2-<size>/best.pt)")
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--total-steps", type=int, default=20000, help="schedule length (kept from the checkpoint)")
    ap.add_argument("--extend-to", type=int, default=None,
                    help="lengthen a resumed run's schedule to this many steps (the cosine is recomputed from here)")
    ap.add_argument("--tail", type=int, default=None, metavar="STEPS",
                    help="end a resumed run's schedule early: a cosine from its current lr to the floor over STEPS "
                         "more steps")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--patch-size", type=int, default=DINO_V2["patch_size"],
                    help="a new run's DINO patch (pixels of the 112 px input): 14 gives 64 patches per view, 8 gives "
                         "196 (kept from the checkpoint)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=None,
                    help="base learning rate: a new run 4e-4; a resumed run keeps its own unless given (then recorded)")
    ap.add_argument("--cond-dropout", type=float, default=0.1)
    ap.add_argument("--val-every", type=int, default=200)
    ap.add_argument("--val-shapes", type=int, default=48)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fp32", action="store_true")
    ap.add_argument("--data", type=Path, default=C.RUNS / "world")
    ap.add_argument("--run", type=Path, default=None, help="checkpoint folder (default checkpoints/dit_v2-<size>)")
    ap.add_argument("--latents", type=Path, default=C.RUNS / "dit_v2_latents",
                    help="latent cache (<split>/<vae tag>/lat_*.pt), shared by runs on the same VAE")
    ap.add_argument("--export", type=Path, default=None, help="best.pt and train.log folder (default runs/<run name>)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ema-decay", type=float, default=0.999,
                    help="weight EMA for sampling (run/ema.pt; validated beside the raw weights, the better is exported)")
    ap.add_argument("--max-items", type=int, default=None,
                    help="train on the plan's first items only (the shards starting below this item)")
    ap.add_argument("--init-conditioner", type=Path, default=None,
                    help="once per run: replace the conditioner's weights (and reset their optimiser moments and "
                         "weight EMA) with a tools/pretrain_conditioner_v2.py export")
    ap.add_argument("--freeze-conditioner-steps", type=int, default=0,
                    help="with --init-conditioner: keep the loaded conditioner fixed for this many steps after it "
                         "was loaded, so the DiT's cross-attention learns to read a fixed target first")
    ap.add_argument("--t-sampling", choices=["uniform", "logit-normal"], default=None,
                    help="how flow times are drawn (`draw_t`; a run keeps its own, uniform before this option)")
    ap.add_argument("--t-logit-mean", type=float, default=None, help="logit-normal mean (0; < 0 toward noise)")
    ap.add_argument("--t-logit-std", type=float, default=None, help="logit-normal std (1)")
    ap.add_argument("--pair-tokens", action="store_const", const=True, default=None,
                    help="reorder each target latent's tokens onto its noise tokens (`pair_tokens`; a run keeps "
                         "its own). The val flow MSE stays unpaired: compare such runs by their samples")
    ap.add_argument("--half-tokens", type=float, default=None,
                    help="the share of steps whose targets are latents of half the tokens (the first T/2 farthest "
                         "points), as the pipeline's pad/interp encode and invert them; a run keeps its own (0 "
                         "before this option)")
    ap.add_argument("--family-repeat", action="append", default=None, metavar="NAME=K",
                    help="draw the train shapes of a family or family group (e.g. legacy) K times per epoch "
                         "(repeatable; the run keeps its own)")
    ap.add_argument("--init-from", type=Path, default=None,
                    help="a new run starts from this shipped shape model's DiT and conditioner (their sizes, not "
                         "--size's), in its latent space: --vae must share its encoder (`shipped_start`)")
    ap.add_argument("--new-latent-space", action="store_true",
                    help="with --init-from: the folder's pair is a warm start only; --vae may encode otherwise if its "
                         "latents have the same tokens x channels (the run records it)")
    ap.add_argument("--prepare-views", action="store_true", help="only build the DINO-input caches, then exit")
    ap.add_argument("--prepare", action="store_true", help="only build the DINO-input and latent caches, then exit")
    a = ap.parse_args()
    if a.tail is not None and a.tail < 1:
        ap.error(f"--tail {a.tail}: a tail is at least one step")
    if a.new_latent_space and a.init_from is None:
        ap.error("--new-latent-space: only with --init-from")
    if a.half_tokens is not None and not 0.0 <= a.half_tokens <= 1.0:
        ap.error(f"--half-tokens: a share in [0, 1], got {a.half_tokens}")
    family_repeat = T.parse_family_repeats(a.family_repeat) if a.family_repeat is not None else None  # before any work
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    run = a.run or T.CHECKPOINTS / (f"dit_v2-from-{a.init_from.name}" if a.init_from else f"dit_v2-{a.size}")
    ckpt = run / "ckpt.pt"
    prev = T.run_args(ckpt)
    vx, params, dino, start = None, None, DINO_V2, None
    if not a.prepare_views:  # the architecture is settled before anything is written: bad input is one line, exit 2
        if a.vae is None or not a.vae.is_file():
            ap.error(f"--vae {a.vae}: a tools/train_vae_v2.py best.pt is required")
        vx = torch.load(a.vae, weights_only=False)
        if a.init_from is not None and ckpt.exists() and prev.get("init_from") != str(a.init_from):
            ap.error(f"--init-from: {run} already holds a run (from {prev.get('init_from') or 'scratch'}); a run is "
                     "initialised once, when it begins")
        if a.patch_size < 1 or IMAGE_SIZE % a.patch_size:
            ap.error(f"--patch-size {a.patch_size}: it must divide the {IMAGE_SIZE} px DINO input")
        if prev.get("dit_params"):  # the architecture the run recorded when it began (and its size's name)
            params, dino = prev["dit_params"], prev["dino_config"]
            a.size = prev.get("size") or a.size
        elif a.init_from is not None:
            try:
                params, dino, start = shipped_start(a.init_from, vx, new_space=a.new_latent_space,
                                                    patch_size=a.patch_size)
            except StartError as e:
                ap.error(str(e))
        else:
            dino = dict(DINO_V2, patch_size=a.patch_size)
            params = dit_params(a.size, vx["params"], a.patch_size)
        if a.init_from is not None or prev.get("init_from"):
            a.size = prev.get("size") or f"{a.init_from.name} (hidden {params['hidden_size']}, depth {params['depth']})"
    export_dir = a.export or C.RUNS / run.name
    export_dir.mkdir(parents=True, exist_ok=True)
    log = export_dir / "train.log"
    bf16 = a.bf16 = T.use_bf16_autocast(a.fp32, log)
    if a.prepare_views:  # independent of the VAE
        views, val_views = WorldViews(a.data, "train", a.max_items), WorldViews(a.data, "val")
        C.log(log, f"DINO inputs cached for {len(views)} train and {len(val_views)} val shapes")
        return
    vae = ShapeVAE(**vx["params"]).eval()
    vae.load_state_dict(vx["state_dict"])
    scale = float(vx["params"]["scale_factor"])
    torch.manual_seed(a.seed)
    model = Pair(ShapeDiT(**params), MultiViewConditioner(dino, multiview=True))
    if start is not None:
        model.load_state_dict(start)
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr or T.DEFAULT_LR, weight_decay=0.01)
    np_rng = np.random.default_rng(a.seed)
    if ckpt.exists():
        st = T.load_checkpoint(ckpt, model, opt, np_rng)
        a.lr, note = T.sitting_lr(a.lr, st)
        if note:
            C.log(log, note)
        C.log(log, f"resumed at step {st.step} ({st.elapsed:.0f} s trained)")
        if st.args.get("vae_tag") != vae_tag(a.vae):
            raise SystemExit(f"{ckpt}: trained on VAE {st.args.get('vae_tag')}, but {a.vae} is {vae_tag(a.vae)}")
        if a.extend_to and a.extend_to > st.total:
            C.log(log, f"schedule extended from {st.total} to {a.extend_to} steps")
            st.total = a.extend_to
        if a.tail is not None:
            C.log(log, T.start_tail(st, a.tail, a.lr, st.args.get("warmup", 500)))
    else:
        st = T.RunState(total=a.total_steps, args={**vars(a), "data": str(a.data), "run": str(run),
                                                   "vae": str(a.vae), "vae_tag": vae_tag(a.vae),
                                                   "init_from": str(a.init_from) if a.init_from else None,
                                                   "dit_params": params, "dino_config": dino})
        a.lr, _ = T.sitting_lr(a.lr, st)
        if a.init_from is not None:
            C.log(log, f"starting from {a.init_from}'s DiT and conditioner")
    views, val_views = WorldViews(a.data, "train", a.max_items), WorldViews(a.data, "val")
    with_views = set(views.cat["item"].tolist()) if len(views) else set()
    # only the geometry of shapes with renders (the world's renders lag its geometry: 5,100 of 20,000 shapes)
    geo = GeoSurface(a.data, "train", limit=max(with_views, default=-1) + 1)
    val_geo = GeoSurface(a.data, "val")
    lat = latent_table(vae, a.vae, scale, geo, a.latents / "train", bf16, log, with_views)
    val_with_views = set(val_views.cat["item"][: a.val_shapes].tolist()) if len(val_views) else set()
    val_lat = latent_table(vae, a.vae, scale, val_geo, a.latents / "val", bf16, log, val_with_views)
    half = int(vx["params"]["num_latents"]) // 2
    lat_half = val_lat_half = None
    if a.half_tokens is None:  # a run keeps its own share (0 before the option)
        a.half_tokens = st.args.get("half_tokens") or 0.0
    if a.half_tokens > 0:
        lat_half = latent_table(vae, a.vae, scale, geo, a.latents / "train", bf16, log, with_views, tokens=half)
        val_lat_half = latent_table(vae, a.vae, scale, val_geo, a.latents / "val", bf16, log, val_with_views,
                                    tokens=half)
    del vae, geo, val_geo  # the surfaces were only needed for the latents
    if a.prepare:
        C.log(log, f"prepared: {len(lat)} train and {len(val_lat)} val shapes' latents")
        return
    rows = joined(views, lat)
    n_shapes = len(rows)
    if a.family_repeat is not None:  # a run keeps its own weighting (none before the option)
        st.args["family_repeat"] = family_repeat
    repeats = st.args.get("family_repeat") or {}
    if repeats:
        plan_families = json.loads((a.data / "train" / "plan.json").read_text())["families"]
        rows = T.repeated_rows(rows, views.cat["item"], plan_families, repeats)
        C.log(log, f"family repeats {repeats}: {n_shapes} shapes drawn as {len(rows)} per epoch")
    ema_w = T.WeightEMA(model, a.ema_decay)
    if ema_w.load(run / EMA_FILE, st.step):
        C.log(log, f"weight EMA resumed ({ema_w.updates} updates)")
    else:
        C.log(log, f"weight EMA starts at step {st.step} (decay {a.ema_decay})")
    if a.init_conditioner is not None and st.args.get("init_conditioner") != str(a.init_conditioner):
        C.log(log, init_conditioner(model, opt, ema_w, a.init_conditioner, dino))
        st.args["init_conditioner"] = str(a.init_conditioner)
        st.args["init_conditioner_step"] = st.step
    frozen_until = st.args.get("init_conditioner_step", 0) + a.freeze_conditioner_steps if a.freeze_conditioner_steps else 0
    cursor = T.Cursor(**st.cursor) if st.cursor else T.Cursor(n=len(rows), seed=a.seed)
    cursor.n = len(rows)  # shards written since the last sitting join here (the data set is fixed within one)
    C.log(log, f"size {a.size}: DiT {sum(p.numel() for p in model.dit.parameters()) / 1e6:.2f} M, conditioner "
               f"{sum(p.numel() for p in model.cond.parameters()) / 1e6:.2f} M; {n_shapes} train shapes with views, "
               f"{len(joined(val_views, val_lat)) if len(val_views) else 0} val; bf16 {bf16}")
    for k, default in (("t_sampling", "uniform"), ("t_logit_mean", 0.0), ("t_logit_std", 1.0), ("pair_tokens", False),
                       ("half_tokens", 0.0)):
        if getattr(a, k) is None:  # a run keeps its own (runs before the option: uniform)
            setattr(a, k, default if st.args.get(k) is None else st.args[k])
        st.args[k] = getattr(a, k)
    t_draw = (a.t_sampling, a.t_logit_mean, a.t_logit_std)
    # the validation a run is judged by: a paired run's unpaired MSE keeps the random coupling's floor (the
    # velocity near t = 0 can only point at the mean token), so it says nothing of what the run learns
    val_keys = VAL_KEYS_PAIRED if a.pair_tokens else VAL_KEYS
    if st.args.get("best_metric", VAL_KEYS[0]) != val_keys[0] and st.best_step >= 0:
        C.log(log, f"best weights now chosen by {val_keys[0]} (the earlier best, {st.best_val:.4f} at step "
                   f"{st.best_step} by {st.args.get('best_metric', VAL_KEYS[0])}, does not compare)")
        st.best_val, st.best_step = float("inf"), -1
    st.args["best_metric"] = val_keys[0]
    C.log(log, f"flow times: {a.t_sampling}" + (f" (mean {a.t_logit_mean}, std {a.t_logit_std})"
                                               if a.t_sampling != "uniform" else "")
          + ("; data tokens paired with the noise tokens" if a.pair_tokens else "")
          + (f"; {a.half_tokens:.0%} of the steps on {half}-token latents" if a.half_tokens else ""))
    gen = torch.Generator().manual_seed(a.seed * 1000 + st.step)
    stop, timer = T.StopFlag(), T.Timer(a.minutes * 60, st.elapsed)
    title = f"DiT v2-{a.size}: flow-matching MSE"
    ema = None
    while st.step < st.total and not stop.stop and not timer.over():
        for g in opt.param_groups:
            g["lr"] = T.scheduled_lr(st, a.lr, st.args.get("warmup", 500))
        model.cond.requires_grad_(st.step >= frozen_until)  # no gradient: AdamW leaves it (and its decay) alone
        nv = int(np_rng.integers(1, MAX_VIEWS + 1))
        short = bool(a.half_tokens) and float(np_rng.random()) < a.half_tokens
        imgs, rays, x1 = sample_condition(views.cat, rows[cursor.take(a.batch)], lat_half if short else lat, nv, np_rng,
                                          model.cond.patch_size)
        x0 = torch.randn(x1.shape, generator=gen)
        if a.pair_tokens:
            x1 = pair_tokens(x1, x0)
        t = draw_t(a.batch, gen, *t_draw)
        drop = torch.rand(a.batch, generator=gen) < a.cond_dropout
        loss = flow_loss(model.dit, model.cond, imgs, rays, x1, x0, t, drop, bf16)
        T.optimizer_step(opt, loss, model.parameters())
        ema_w.update(model)
        st.step += 1
        ema = T.running_mean(ema, loss.item())
        if st.step % 25 == 0:
            C.log(log, f"step {st.step} views {nv} tokens {x1.shape[1]} loss {loss.item():.4f} ema {ema:.4f} "
                       f"lr {opt.param_groups[0]['lr']:.2e} {timer.elapsed():.0f}s")
        if st.step % a.val_every == 0 or st.step == st.total:
            entry = {"step": st.step, "wall_s": round(timer.elapsed(), 1), "train": ema}
            if val_lat:
                k_raw, k_ema, k_unc = val_keys
                entry[k_raw] = validate(model.dit, model.cond, val_views.cat, val_lat, a.val_shapes, bf16,
                                        paired=a.pair_tokens)
                averaged = copy.deepcopy(model)
                averaged.load_state_dict(ema_w.state_dict_for(model))
                entry[k_ema], entry[k_unc] = validate(averaged.dit, averaged.cond, val_views.cat, val_lat,
                                                      a.val_shapes, bf16, uncond=True, paired=a.pair_tokens)
                if val_lat_half:  # monitored, not the best's criterion (full sets are what `random` generates)
                    entry[k_ema + HALF_SUFFIX] = validate(averaged.dit, averaged.cond, val_views.cat, val_lat_half,
                                                          a.val_shapes, bf16, paired=a.pair_tokens)
                best, which = min((entry[k_raw], model), (entry[k_ema], averaged), key=lambda x: x[0])
                if best < st.best_val:
                    st.best_val, st.best_step = best, st.step
                    export(which, params, dino, export_dir / "best.pt", a, vx, st, timer, n_shapes,
                           weights="ema" if which is averaged else "raw")
                del averaged
            st.history.append(entry)
            C.log(log, f"eval {entry}")
            st.elapsed, st.cursor = timer.elapsed(), cursor.state()
            save(run, model, opt, st, np_rng, title, ema_w)
    st.elapsed, st.cursor = timer.elapsed(), cursor.state()
    save(run, model, opt, st, np_rng, title, ema_w)
    C.log(log, T.stopped_line(st, stop, timer))


def init_conditioner(model: Pair, opt: torch.optim.Optimizer, ema_w: T.WeightEMA, path: Path, dino: dict) -> str:
    """Load a pretrained conditioner into `model.cond`; its parameters' AdamW moments are dropped (they belong
    to the old weights) and their weight-EMA entries restart at the new weights. -> a log line."""
    px = torch.load(path, weights_only=False)
    if px.get("dino_config") != dino:
        raise SystemExit(f"{path}: conditioner config {px.get('dino_config')} is not this run's {dino}")
    model.cond.load_state_dict(px["conditioner"])
    for p in model.cond.parameters():
        opt.state.pop(p, None)
    for k, v in model.state_dict().items():
        if k.startswith("cond.") and k in ema_w.shadow:
            ema_w.shadow[k] = v.detach().float().clone()
    m = px.get("meta", {})
    return f"conditioner initialised from {path} (pretrained step {m.get('step')}, val {m.get('val')})"


def save(run: Path, model: Pair, opt, st: T.RunState, np_rng, title: str, ema_w: T.WeightEMA) -> None:
    """The run folder: ckpt.pt + optim.pt + curves, and ema.pt (tagged with the same step)."""
    ema_w.save(run / EMA_FILE, st.step)
    T.save_run(run, model, opt, st, np_rng, title, keys=("train",) + VAL_KEYS + VAL_KEYS_PAIRED
               + tuple(k + HALF_SUFFIX for k in (VAL_KEYS[1], VAL_KEYS_PAIRED[1])))


def export(model: Pair, params: dict, dino: dict, path: Path, a, vx: dict, st: T.RunState, timer: T.Timer,
           shapes: int, weights: str = "raw") -> None:
    T.atomic_save({"dit_params": params, "dino_config": dino, "image_size": IMAGE_SIZE,
                   "dit": model.dit.state_dict(), "conditioner": model.cond.state_dict(),
                   "meta": {"step": st.step, "val": st.best_val, "size": a.size, "wall_s": timer.elapsed(),
                            "shapes": shapes, "weights": weights, "bf16": a.bf16, "cond_dropout": a.cond_dropout,
                            "views_per_sample": f"1-{MAX_VIEWS}", "vae": str(a.vae), "vae_tag": vae_tag(a.vae),
                            "vae_meta": vx.get("meta", {}), "init_from": st.args.get("init_from"),
                            "new_latent_space": bool(st.args.get("new_latent_space", False))}}, path)


if __name__ == "__main__":
    main()
