"""Train CA-VGGT-tiny: the exact `rpg_cli.models.vggt.VGGT` with a small config, from 1-6 rendered views,
predicting point maps, depth, cameras (absT_quaR_FoV) and confidence in the relative canonical space.

Relative canonical space (method.md §4): objects are Y-up in the canonical cube; per sample the world
(points and cameras) is rotated about Y by rot_Y(-k * 90 deg), k = round(phi0 / 90 deg) of the sample's
first view, so that view's azimuth lies in [-45, 45] deg.
Targets per valid (foreground) pixel: depth = camera z, point = the unprojected depth in that frame.
Losses (VGGT's aleatoric form, alpha = 0.2): conf * |err| - alpha * log(conf) for depth and points,
+ 5 x L1 on the pose encoding with the rotation as a matrix (`camera_loss`; all 4 refinement
iterations, later ones weighted more).
Images: the white-composited renders in [0, 1] (as the "crop" preprocessing leaves a square 112 px image).
Resumable (runs/vggt/ckpt.pt); exports runs/vggt/export.pt periodically and at the end, then ships.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

import tiny_common as C
from rpg_cli.geometry.cameras import camera_centers, canonical_yaw_k, rot_y_quarter, transform_cameras
from rpg_cli.models.vggt.pose_enc import extri_intri_to_pose_encoding, quat_to_mat
from rpg_cli.models.vggt.vggt import VGGT

LOG = C.RUNS / "logs" / "train_vggt.log"
CKPT = C.RUNS / "vggt" / "ckpt.pt"
EXPORT = C.RUNS / "vggt" / "export.pt"
IMAGE_SIZE = C.VGGT_IMAGE_SIZE
ALPHA = 0.2

CONFIG: dict = {
    "img_size": IMAGE_SIZE, "patch_size": 14, "embed_dim": 64,
    "enable_camera": True, "enable_depth": True, "enable_point": True, "enable_track": False,
    "aggregator": {"img_size": IMAGE_SIZE, "patch_size": 14, "embed_dim": 64, "depth": 4, "num_heads": 4,
                   "mlp_ratio": 4.0, "num_register_tokens": 4, "qkv_bias": True, "proj_bias": True,
                   "ffn_bias": True, "patch_embed": "conv", "aa_order": ["frame", "global"],
                   "aa_block_size": 1, "qk_norm": True, "rope_freq": 100, "init_values": 0.01},
    "camera_head": {"dim_in": 128, "trunk_depth": 1, "pose_encoding_type": "absT_quaR_FoV", "num_heads": 4,
                    "mlp_ratio": 2, "init_values": 0.01, "trans_act": "linear", "quat_act": "linear",
                    "fl_act": "relu"},
    "point_head": {"dim_in": 128, "patch_size": 14, "output_dim": 4, "activation": "inv_log",
                   "conf_activation": "expp1", "features": 16, "out_channels": [8, 16, 24, 32],
                   "intermediate_layer_idx": [0, 1, 2, 3], "pos_embed": True, "feature_only": False,
                   "down_ratio": 1},
    "depth_head": {"dim_in": 128, "patch_size": 14, "output_dim": 2, "activation": "exp",
                   "conf_activation": "expp1", "features": 16, "out_channels": [8, 16, 24, 32],
                   "intermediate_layer_idx": [0, 1, 2, 3], "pos_embed": True, "feature_only": False,
                   "down_ratio": 1},
}


DATA = C.DATA


def load_views(split: str = "train") -> dict[str, np.ndarray]:
    files = sorted(p for p in (DATA / split).glob("views_*.npz") if ".tmp" not in p.name)
    if not files:
        return {}
    parts = [dict(np.load(p)) for p in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def canonical_sample(rgba: np.ndarray, depth: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> dict[str, torch.Tensor]:
    """Views of one object `[S, H, W, 4]`, `[S, H, W]`, `[S, 3, 3]`, `[S, 4, 4]` (canonical world) ->
    images [S, 3, H, W] in [0, 1], depth [S, H, W], points [S, H, W, 3], valid [S, H, W], pose_enc [S, 9],
    all in the relative canonical frame of view 0."""
    w2c_t = torch.from_numpy(w2c).float()
    k = canonical_yaw_k(camera_centers(w2c_t[0]))
    Sm = torch.eye(4)
    Sm[:3, :3] = rot_y_quarter(-k)
    w2c_c = transform_cameras(w2c_t, Sm)
    a = torch.from_numpy(rgba).float() / 255.0
    img = a[..., :3] * a[..., 3:] + (1 - a[..., 3:])
    d = torch.from_numpy(depth.astype(np.float32))
    valid = d > 0
    Kt = torch.from_numpy(K).float()
    H, W = d.shape[1:]
    vv, uu = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1)  # [H, W, 3]
    rays = torch.einsum("sij,hwj->shwi", torch.linalg.inv(Kt), pix)
    cam = rays * d[..., None]
    R, t = w2c_c[:, :3, :3], w2c_c[:, :3, 3]
    world = torch.einsum("sji,shwj->shwi", R, cam - t[:, None, None, :])
    pose = extri_intri_to_pose_encoding(w2c_c[None, :, :3], Kt[None], (H, W))[0]
    return dict(images=img.permute(0, 3, 1, 2).contiguous(), depth=d, points=world, valid=valid, pose=pose)


def batch(views: dict, idx: np.ndarray, n_views: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    items = []
    for i in idx:
        vs = rng.choice(views["rgba"].shape[1], n_views, replace=False)
        items.append(canonical_sample(views["rgba"][i, vs], views["depth"][i, vs], views["K"][i, vs],
                                      views["w2c"][i, vs]))
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def camera_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L1 on the pose encoding with the rotation compared as matrices, not quaternions: q and -q are
    one rotation, and cameras all around an object put many targets where the quaternion branch
    flips sign, which an L1 on quaternions cannot learn (the first CA-VGGT-tiny's camera head did not:
    median rotation error about 94 deg even on its training views). Mean over 3 + 9 + 2 entries."""
    r_pred = quat_to_mat(torch.nn.functional.normalize(pred[..., 3:7], dim=-1, eps=1e-6))
    r_gt = quat_to_mat(target[..., 3:7])
    parts = [(pred[..., :3] - target[..., :3]).abs(), (r_pred - r_gt).abs().flatten(-2),
             (pred[..., 7:] - target[..., 7:]).abs()]
    return torch.cat(parts, -1).mean()


def losses(out: dict, b: dict) -> dict[str, torch.Tensor]:
    valid = b["valid"]
    n = valid.sum().clamp(min=1)
    d_err = (out["depth"][..., 0] - b["depth"]).abs()
    d_conf = out["depth_conf"]
    l_depth = ((d_conf * d_err - ALPHA * torch.log(d_conf)) * valid).sum() / n
    p_err = (out["world_points"] - b["points"]).norm(dim=-1)
    p_conf = out["world_points_conf"]
    l_point = ((p_conf * p_err - ALPHA * torch.log(p_conf)) * valid).sum() / n
    its = out["pose_enc_list"]
    w = [0.6 ** (len(its) - 1 - i) for i in range(len(its))]
    l_cam = sum(wi * camera_loss(p, b["pose"]) for wi, p in zip(w, its)) / sum(w)
    return dict(depth=l_depth, point=l_point, camera=l_cam, total=l_depth + l_point + 5.0 * l_cam,
                depth_l1=(d_err * valid).sum() / n, point_l2=(p_err * valid).sum() / n)


META_EXTRA: dict = {}
"""Facts about the run that the shipped training metadata records (set when fine-tuning)."""


def export(model: VGGT, meta: dict) -> None:
    meta = {**meta, **META_EXTRA}
    C.save_ckpt(EXPORT, config=CONFIG, state_dict=model.state_dict(), meta=meta)
    C.log(LOG, f"exported step {meta['step']}")
    if os.environ.get("RPG_NO_SHIP"):  # keep the shipped weights fixed while training; ship later
        return
    try:
        import ship_tiny

        ship_tiny.ship_vggt(EXPORT)
    except Exception as e:
        C.log(LOG, f"ship failed: {type(e).__name__}: {e}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=40.0)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--export-every", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=C.DATA, help="views_*.npz under DATA/train (tools/make_vggt_data.py)")
    ap.add_argument("--run-dir", type=Path, default=C.RUNS / "vggt", help="ckpt.pt / export.pt live here")
    ap.add_argument("--init-from", type=Path, default=None,
                    help="fine-tune: start from this checkpoint's weights (fresh schedule) when RUN_DIR has none")
    args = ap.parse_args()
    global DATA, LOG, CKPT, EXPORT
    DATA, CKPT, EXPORT = args.data, args.run_dir / "ckpt.pt", args.run_dir / "export.pt"
    LOG = C.RUNS / "logs" / f"train_{args.run_dir.name}.log"
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model = VGGT.from_config(CONFIG)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=0.01)
    step, elapsed = 0, 0.0
    if CKPT.exists():
        st = torch.load(CKPT, weights_only=False)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        step, elapsed = st["step"], st["elapsed"]
        C.log(LOG, f"resumed at step {step}")
    if args.init_from is not None:
        init = torch.load(args.init_from, weights_only=False)
        if not CKPT.exists():  # a fresh fine-tune; a resumed one already holds its own weights
            model.load_state_dict(init["model"])
            C.log(LOG, f"fine-tuning from {args.init_from}")
        META_EXTRA["stages"] = {"init_from": f"{args.init_from.parent.name}/{args.init_from.name}",
                                "init_steps": int(init["step"]), "init_wall_s": round(float(init["elapsed"]), 1),
                                "data": str(args.data.name), "camera_loss": "rotation as matrix (camera_loss)"}
    views = load_views()
    while not views:
        time.sleep(15)
        views = load_views()
    C.log(LOG, f"params {sum(p.numel() for p in model.parameters())}, shapes {views['rgba'].shape[0]}")
    rng = np.random.default_rng(args.seed + step)
    budget = args.minutes * 60
    t_start = time.time() - elapsed
    last_export = time.time()
    ema = None
    while True:
        elapsed = time.time() - t_start
        if elapsed >= budget:
            break
        if step % 50 == 0:
            fresh = load_views()
            if fresh and fresh["rgba"].shape[0] > views["rgba"].shape[0]:
                views = fresh
        for g in opt.param_groups:
            g["lr"] = C.lr_at(elapsed / budget, args.lr)
        nv = int(rng.integers(1, 7))
        idx = rng.integers(0, views["rgba"].shape[0], args.batch)
        b = batch(views, idx, nv, rng)
        out = model(b["images"])
        L = losses(out, b)
        opt.zero_grad(set_to_none=True)
        L["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        ema = L["total"].item() if ema is None else 0.98 * ema + 0.02 * L["total"].item()
        if step % 10 == 0:
            C.log(LOG, f"step {step} t {elapsed:.0f}s views {nv} total {L['total'].item():.4f} ema {ema:.4f} "
                       f"depth_l1 {L['depth_l1'].item():.4f} point_l2 {L['point_l2'].item():.4f} "
                       f"cam {L['camera'].item():.4f} lr {opt.param_groups[0]['lr']:.2e} "
                       f"shapes {views['rgba'].shape[0]}")
        if step % 50 == 0:
            C.save_ckpt(CKPT, model=model.state_dict(), opt=opt.state_dict(), step=step, elapsed=time.time() - t_start)
        if time.time() - last_export > args.export_every:
            export(model, dict(step=step, elapsed=elapsed, loss_ema=ema, shapes=int(views["rgba"].shape[0])))
            last_export = time.time()
    C.save_ckpt(CKPT, model=model.state_dict(), opt=opt.state_dict(), step=step, elapsed=time.time() - t_start)
    export(model, dict(step=step, elapsed=time.time() - t_start, loss_ema=ema,
                       shapes=int(views["rgba"].shape[0]), final=True))
    C.log(LOG, "done")


if __name__ == "__main__":
    main()
