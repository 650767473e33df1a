"""Pretrain the rpg-tiny v2 multi-view conditioner on a supervised image-to-shape task (issue 14).

Why: trained jointly with the DiT from random initialisation, the conditioner's tokens barely steer the DiT
(tools/eval_dit_v2.py --unconditional: samples with the context zeroed score almost as well). Hunyuan3D-2.1
conditions on a pretrained DINOv2; rpg-tiny has no such network, so this tool makes one that is trained to
see shape: the conditioner (`MultiViewConditioner`, the DiT trainer's DINO_V2 preset, Plücker rays in the
relative canonical frame of the first view, exactly as tools/train_dit_v2.py feeds it) is followed by a head
that is never shipped (`--head`):
  latent  `LatentHead`: T learned queries cross-attend to the context tokens (pre-norm transformer decoder
          layers) and emit a VAE latent [T, C], which the frozen v2 VAE decodes at the query points. The head
          must produce latents the DiT's own decoder reads.
  point   `PointHead`: each query point (Fourier features) cross-attends to the context tokens directly and
          reads out its field value (PIFu-style): the conditioner must expose, per token, what lies where
          along its patch's rays, which is what the DiT's cross-attention asks of it.
The loss is the VAE trainer's: L1 between the field and clamp(10 sdf, -1, 1) at the shape's near-surface and
uniform volume points (geo shards), turned into the frame of the first view. The images and rays are the
only source of the shape.

Data: the DiT trainer's (`--data`, views shards with per-item cameras + their DINO-input caches, geo shards).
Validation: the L1 and the sign accuracy on the first `--val-shapes` val shapes with 4 views at fixed points,
and the L1 with the context zeroed (what the head predicts from no images: the gap is what the conditioner
sees). Resumable as the other v2 trainers (`checkpoints/cond_v2/ckpt.pt` + curve); the best conditioner goes
to runs/cond_v2/best.pt ({dino_config, conditioner, meta}), which `train_dit_v2.py --init-conditioner` loads.

Usage: python tools/pretrain_conditioner_v2.py --vae checkpoints/vae_v2-s/best.pt --data runs/world2 --minutes 60
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tiny_common as C  # noqa: E402
import train_common as T  # noqa: E402
import train_dit_v2 as D  # noqa: E402
from rpg_cli.geometry.cameras import rot_y_quarter  # noqa: E402
from rpg_cli.models.hunyuan.conditioner import MultiViewConditioner  # noqa: E402
from rpg_cli.models.hunyuan.vae import ShapeVAE  # noqa: E402

VAL_VIEWS = (0, 2, 4, 6)


class LatentHead(nn.Module):
    """Context tokens [B, L, D] -> VAE latent [B, T, C]: T learned queries through pre-norm decoder layers
    (self-attention, cross-attention to the context, MLP), then LayerNorm and Linear(D -> C)."""

    def __init__(self, tokens: int, channels: int, width: int, layers: int = 2, heads: int = 4) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(tokens, width) * 0.02)
        self.blocks = nn.ModuleList(nn.TransformerDecoderLayer(width, heads, 4 * width, dropout=0.0, batch_first=True,
                                                               norm_first=True) for _ in range(layers))
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, channels)

    def forward(self, context: torch.Tensor) -> torch.Tensor:
        q = self.queries.expand(context.shape[0], -1, -1)
        for block in self.blocks:
            q = block(q, context)
        return self.out(self.norm(q))


class PointHead(nn.Module):
    """(context [B, L, D], points [B, M, 3]) -> field [B, M]: Fourier features of each point (`freqs` octaves),
    Linear to D, then `layers` x (pre-norm cross-attention to the context, MLP), LayerNorm, Linear(D -> 1).
    Points do not attend to each other: each value is read from the images alone."""

    def __init__(self, width: int, layers: int = 2, heads: int = 4, freqs: int = 8) -> None:
        super().__init__()
        self.register_buffer("bands", (2.0 ** torch.arange(freqs)) * torch.pi, persistent=False)
        self.embed = nn.Linear(3 + 6 * freqs, width)
        self.norms = nn.ModuleList(nn.LayerNorm(width) for _ in range(2 * layers))
        self.attn = nn.ModuleList(nn.MultiheadAttention(width, heads, batch_first=True) for _ in range(layers))
        self.mlps = nn.ModuleList(nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))
                                  for _ in range(layers))
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, 1)

    def forward(self, context: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        a = points[..., None] * self.bands  # [B, M, 3, F]
        h = self.embed(torch.cat([points, a.sin().flatten(-2), a.cos().flatten(-2)], -1))
        for i, (attn, mlp) in enumerate(zip(self.attn, self.mlps)):
            q = self.norms[2 * i](h)
            h = h + attn(q, context, context, need_weights=False)[0]
            h = h + mlp(self.norms[2 * i + 1](h))
        return self.out(self.norm(h))[..., 0]


class ConditionerPretrain(nn.Module):
    """The conditioner and its head as one module (one optimiser, one checkpoint)."""

    def __init__(self, cond: MultiViewConditioner, head: LatentHead | PointHead) -> None:
        super().__init__()
        self.cond, self.head = cond, head


class GeoSDF(T.ShardSet):
    """The SDF samples of the geo shards: near-surface and uniform volume points with their SDF (positive inside)."""

    kind = "geo"

    def arrays(self, npz) -> dict[str, np.ndarray]:
        return {k: npz[k] for k in ("near", "near_sdf", "vol", "vol_sdf", "item")}


def sdf_points(geo: dict, row: int, turn: int, n_near: int, n_vol: int,
               rng: np.random.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """One geo row -> points [n_near + n_vol, 3] turned by quarter turn `turn` about Y, SDF [n] (random rows by
    `rng`, or the first ones when None)."""
    near, vol = geo["near"][row], geo["vol"][row]
    i = rng.choice(len(near), n_near, replace=False) if rng is not None else np.arange(n_near)
    k = rng.choice(len(vol), n_vol, replace=False) if rng is not None else np.arange(n_vol)
    xyz = torch.from_numpy(np.concatenate([near[i], vol[k]]).astype(np.float32)) @ rot_y_quarter(turn).T
    sdf = torch.from_numpy(np.concatenate([geo["near_sdf"][row][i], geo["vol_sdf"][row][k]]).astype(np.float32))
    return xyz, sdf


def make_batch(views: dict, geo: dict, geo_row: dict[int, int], rows: np.ndarray, n_views: int, n_near: int,
               n_vol: int, rng: np.random.Generator | None) -> tuple[torch.Tensor, ...]:
    """Views rows -> images [B, V, 3, S, S], rays [B, V, P, 6], points [B, M, 3], SDF [B, M] (one frame per sample:
    the relative canonical frame of its first view). `rng` None: views VAL_VIEWS and the first points."""
    imgs, rays, xyzs, sdfs = [], [], [], []
    total = views["imgs"].shape[1]
    for r in rows:
        if rng is None:
            vs = np.asarray([v for v in VAL_VIEWS if v < total][:n_views])
        else:
            vs = rng.permutation(rng.choice(total, n_views, replace=False))
        img, ray, j = D.view_condition(views, int(r), vs)
        xyz, sdf = sdf_points(geo, geo_row[int(views["item"][r])], j, n_near, n_vol, rng)
        imgs.append(img)
        rays.append(ray)
        xyzs.append(xyz)
        sdfs.append(sdf)
    return torch.stack(imgs), torch.stack(rays), torch.stack(xyzs), torch.stack(sdfs)


def field_loss(vae: ShapeVAE, model: ConditionerPretrain, imgs, rays, xyz, sdf, bf16: bool,
               zero_context: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (L1 of the decoded field against clamp(SDF_SCALE sdf, -1, 1), sign accuracy)."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        ctx = model.cond(imgs, rays)
        if zero_context:
            ctx = torch.zeros_like(ctx)
        if isinstance(model.head, PointHead):
            pred = model.head(ctx, xyz).float()
        else:
            pred = vae.query_sdf(xyz, vae.decode(model.head(ctx))).float()
    target = (sdf * C.SDF_SCALE).clamp(-1, 1)
    return (pred - target).abs().mean(), ((pred > 0) == (target > 0)).float().mean()


@torch.no_grad()
def validate(vae, model, views: dict, geo: dict, geo_row: dict[int, int], n: int, n_near: int, n_vol: int,
             bf16: bool) -> dict[str, float]:
    model.eval()
    rows = [r for r in range(len(views["item"])) if int(views["item"][r]) in geo_row][:n]
    l1, sign, l1_zero, count = 0.0, 0.0, 0.0, 0
    for s0 in range(0, len(rows), 8):
        rr = np.asarray(rows[s0:s0 + 8])
        b = make_batch(views, geo, geo_row, rr, len(VAL_VIEWS), n_near, n_vol, None)
        a, s = field_loss(vae, model, *b, bf16)
        z, _ = field_loss(vae, model, *b, bf16, zero_context=True)
        l1, sign, l1_zero, count = l1 + a.item() * len(rr), sign + s.item() * len(rr), l1_zero + z.item() * len(rr), \
            count + len(rr)
    model.train()
    c = max(count, 1)
    return {"val": l1 / c, "val_sign": sign / c, "val_zero_context": l1_zero / c}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vae", type=Path, required=True, help="the v2 VAE export the DiT is trained on")
    ap.add_argument("--data", type=Path, default=C.RUNS / "world2")
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--total-steps", type=int, default=6000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=None,
                    help="base learning rate: a new run 4e-4; a resumed run keeps its own unless given (then recorded)")
    ap.add_argument("--near", type=int, default=1024, help="near-surface points per shape and step")
    ap.add_argument("--vol", type=int, default=512, help="uniform volume points per shape and step")
    ap.add_argument("--head", choices=("latent", "point"), default="latent", help="the pretext head (module doc)")
    ap.add_argument("--head-layers", type=int, default=2)
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--val-shapes", type=int, default=48)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fp32", action="store_true")
    ap.add_argument("--run", type=Path, default=T.CHECKPOINTS / "cond_v2")
    ap.add_argument("--export", type=Path, default=None, help="best.pt and train.log folder (default runs/<run name>)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    export_dir = a.export or C.RUNS / a.run.name
    export_dir.mkdir(parents=True, exist_ok=True)
    log = export_dir / "train.log"
    a.bf16 = T.use_bf16_autocast(a.fp32, log)
    vx = torch.load(a.vae, weights_only=False)
    vae = ShapeVAE(**vx["params"]).eval()
    vae.load_state_dict(vx["state_dict"])
    vae.requires_grad_(False)
    cond = MultiViewConditioner(D.DINO_V2, multiview=True)
    head = (LatentHead(vae.config.num_latents, vae.config.embed_dim, cond.context_dim, a.head_layers)
            if a.head == "latent" else PointHead(cond.context_dim, a.head_layers))
    model = ConditionerPretrain(cond, head)
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr or T.DEFAULT_LR, weight_decay=0.01)
    np_rng = np.random.default_rng(a.seed)
    ckpt = a.run / "ckpt.pt"
    if ckpt.exists():
        st = T.load_checkpoint(ckpt, model, opt, np_rng)
        a.lr, note = T.sitting_lr(a.lr, st)
        if note:
            C.log(log, note)
        C.log(log, f"resumed at step {st.step} ({st.elapsed:.0f} s trained)")
        if st.args.get("head", "latent") != a.head:
            raise SystemExit(f"{ckpt}: a --head {st.args.get('head', 'latent')} run, not --head {a.head}")
        if st.args.get("vae_tag") != D.vae_tag(a.vae):
            raise SystemExit(f"{ckpt}: trained on VAE {st.args.get('vae_tag')}, but {a.vae} is {D.vae_tag(a.vae)}")
    else:
        st = T.RunState(total=a.total_steps, args={**vars(a), "data": str(a.data), "run": str(a.run),
                                                   "vae": str(a.vae), "vae_tag": D.vae_tag(a.vae)})
        a.lr, _ = T.sitting_lr(a.lr, st)
    views, val_views = D.WorldViews(a.data, "train"), D.WorldViews(a.data, "val")
    geo, val_geo = GeoSDF(a.data, "train"), GeoSDF(a.data, "val")
    geo_row = {int(i): r for r, i in enumerate(geo.cat["item"])}
    val_geo_row = {int(i): r for r, i in enumerate(val_geo.cat["item"])} if len(val_geo) else {}
    rows = np.asarray([r for r in range(len(views)) if int(views.cat["item"][r]) in geo_row], np.int64)
    if len(rows) < a.batch:
        raise SystemExit(f"{a.data}: {len(rows)} train shapes with views and geo, fewer than --batch {a.batch}")
    cursor = T.Cursor(**st.cursor) if st.cursor else T.Cursor(n=len(rows), seed=a.seed)
    C.log(log, f"conditioner {sum(p.numel() for p in cond.parameters()) / 1e6:.2f} M + head "
               f"{sum(p.numel() for p in head.parameters()) / 1e6:.2f} M (not shipped); {len(rows)} train shapes, "
               f"bf16 {a.bf16}")
    stop, timer = T.StopFlag(), T.Timer(a.minutes * 60, st.elapsed)
    title = "conditioner pretraining: L1 of the decoded field"
    ema = None

    def save() -> None:
        st.elapsed, st.cursor = timer.elapsed(), cursor.state()
        T.save_run(a.run, model, opt, st, np_rng, title, keys=("train", "val", "val_zero_context"))

    while st.step < st.total and not stop.stop and not timer.over():
        for g in opt.param_groups:
            g["lr"] = T.lr_at_step(st.step, st.total, a.lr, st.args.get("warmup", 200))
        nv = int(np_rng.integers(1, D.MAX_VIEWS + 1))
        b = make_batch(views.cat, geo.cat, geo_row, rows[cursor.take(a.batch)], nv, a.near, a.vol, np_rng)
        loss, _ = field_loss(vae, model, *b, a.bf16)
        T.optimizer_step(opt, loss, model.parameters())
        st.step += 1
        ema = T.running_mean(ema, loss.item())
        if st.step % 25 == 0:
            C.log(log, f"step {st.step} views {nv} loss {loss.item():.4f} ema {ema:.4f} "
                       f"lr {opt.param_groups[0]['lr']:.2e} {timer.elapsed():.0f}s")
        if st.step % a.val_every == 0 or st.step == st.total:
            entry = {"step": st.step, "wall_s": round(timer.elapsed(), 1), "train": ema}
            if val_geo_row:
                entry.update(validate(vae, model, val_views.cat, val_geo.cat, val_geo_row, a.val_shapes, a.near,
                                      a.vol, a.bf16))
                if entry["val"] < st.best_val:
                    st.best_val, st.best_step = entry["val"], st.step
                    T.atomic_save({"dino_config": D.DINO_V2, "image_size": D.IMAGE_SIZE,
                                   "conditioner": model.cond.state_dict(),
                                   "meta": {"step": st.step, "head": a.head, "val": entry["val"],
                                            "val_sign": entry["val_sign"],
                                            "val_zero_context": entry["val_zero_context"], "vae": str(a.vae),
                                            "vae_tag": D.vae_tag(a.vae), "shapes": len(rows),
                                            "wall_s": timer.elapsed()}}, export_dir / "best.pt")
            st.history.append(entry)
            C.log(log, f"eval {entry}")
            save()
    save()
    C.log(log, T.stopped_line(st, stop, timer))


if __name__ == "__main__":
    main()
