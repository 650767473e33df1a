"""Train CA-VGGT-tiny v2 (the exact `rpg_cli.models.vggt.VGGT`) on the shape world's renders.

Data: `views_*.npz` shards of tools/make_world_data.py (`--views V --appearance`: the renders exactly as the
pipeline's segment stage cuts them, depth in canonical units, K in the cut image's pixels, w2c canonical
world) under `DATA/train` (training) and `DATA/val` (validation); shards are read as they appear. The
images must have the preset's size (`make_world_data.py --recon-size 140` for the 140 px presets).
Shapes that break the canonical frame's premise (Y-up, front along ±X/±Z; the world turns some solids
and assemblies by arbitrary rotations) are left out of training and validation: `yaw_alignment_ratio` of
the points the renders see > `--max-yaw-ratio` (1.1: 17.8 % of the 1,500 world train shapes). Their images
cannot show the frame, so their point maps have no answer to learn.
Each step draws `--batch` shapes at the data cursor and, per batch, a view count in `--views` (1-6),
the views of each shape drawn without replacement.

Frame (method.md §4): per sample the world (points and cameras) is rotated about Y by rot_Y(-k·90°),
k = round(φ₀ / 90°) of the first view's camera, so its azimuth lies in [-45°, 45°].
Targets per foreground pixel: depth = camera z, point = the unprojected depth in that frame.
Losses (VGGT's training/loss.py, default config): for depth and for points, the aleatoric term
conf·‖err‖ − α·log(conf) (α = 0.2; its optimum is conf = α / err, so confidence tracks the error) +
‖err‖, both over the foreground pixels with VGGT's outlier filter (values above the batch's 0.98
quantile dropped), + the multi-scale gradient term (4 scales, L1 of the error's finite differences);
+ 5 × the camera loss: L1 of translation (1.0) + rotation compared as MATRICES (1.0: q and −q are one
rotation) + field of view (0.5), over the camera head's 4 iterations weighted 0.6^(3−i), averaged.
`--distance aligned` (default `absolute`): translation, field of view and depth are compared after
`align_distance` moves each predicted camera to the GT camera's distance (the one quantity a cropped
render hardly shows), and 0.5 × |log-distance error| learns the distance on its own; `depthcam_aligned_err`
is the depth route's error so aligned. Measured (1,000 steps from v1, 1 thread): no gain in the point
error, and the distance, held only by the log term, drifts (val depth L1 7.5 -> 15.8): not the default.
bf16 autocast over the network with fp32 master weights (the heads run in fp32 inside the model);
`--fp32` to compare. Schedule by step (tools/train_common.py: warm-up + cosine).

Resumable: `checkpoints/vggt_v2-<size>/ckpt.pt` (model, AdamW with bf16 moments, step, schedule total,
data cursor, RNG states; < 50 MB for every preset) + curve.json/png; `--minutes` bounds this sitting,
SIGTERM/SIGINT saves and exits. Every `--val-every` steps: validation on the first `--val-shapes` val
shapes, 4 fixed views each (0, 3, 6, 9): `val` = ½ (point-head error + depth × predicted-camera error),
mean Euclidean distance to the GT points over foreground pixels, canonical units, no alignment (the
frame the VAE encodes in; `origin_err`, the mean distance of those GT points from the origin, is what a
point map of zeros would score); also depth L1, median absolute / relative rotation error (°), the median
error of the cameras' elevation above the canonical XZ plane (`elev_err_deg`: the up direction, which every
view shows, unlike the yaw of a symmetric shape) and the mean
Spearman ρ between confidence and −error. The best weights by `val` go to runs/vggt_v2-<size>/best.pt
({config with its rpg block, state_dict, meta}); `python tools/ship_tiny.py vggt runs/vggt_v2-<size>/best.pt`
ships them in the official layout.

`--init-from DIR|FILE` (fresh runs only): copy every tensor whose name and shape match from a VGGT-layout
folder (e.g. the shipped v1 weights, src/rpg_cli/weights/rpg-tiny/ca-vggt, which match preset `s`) or a
.pt (best.pt / export.pt / ckpt.pt); the count is logged and recorded.

Presets (parameters; shipped fp32 safetensors; s/step: batch 2 × 4 views, bf16 autocast, 1 thread, 90 s
runs, measured on the shared 2-core machine at load average ~4, so ±30 %):
    s     embed 64,  depth 4, 4 heads, 112 px, DPT 16 features   0.77 M   3.1 MB   0.30 s/step  (= v1's shapes)
    m     embed 96,  depth 6, 4 heads, 112 px, DPT 32 features   2.36 M   9.5 MB   0.52 s/step
    l     embed 128, depth 5, 4 heads, 112 px, DPT 32 features   3.52 M  14.1 MB   0.45 s/step
    l140  as l at 140 px (10 × 10 patches)                       3.52 M  14.1 MB   0.67 s/step
With 1-6 views per batch (the default) the means were 0.33 / 0.52 / 0.47 / 0.67 s/step. fp32 (`--fp32`) runs
l at the same speed (0.46 s/step): at these widths the step is not bound by matrix products.
Memory: 0.63 MB per training shape held (10 views at 112 px: RGB uint8 + depth float16), ×1.56 at 140 px.

Usage: python tools/make_world_data.py --split train --count 4000 --views 10 --appearance --out runs/world
       python tools/make_world_data.py --split val --count 110 --views 10 --appearance --out runs/world
       python tools/train_vggt_v2.py --size l --minutes 150 --total-steps 30000 --threads 2 --data runs/world
       (the same command resumes; `--init-from src/rpg_cli/weights/rpg-tiny/ca-vggt` with `--size s`)
"""

from __future__ import annotations

import argparse
import copy
import math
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
from rpg_cli.geometry.unproject import depth_to_world_points  # noqa: E402
from rpg_cli.models.vggt.pose_enc import extri_intri_to_pose_encoding, quat_to_mat  # noqa: E402
from rpg_cli.models.vggt.vggt import VGGT  # noqa: E402

ALPHA = 0.2
VALID_RANGE = 0.98
CAMERA_WEIGHT = 5.0
DISTANCE_WEIGHT = 0.5
VAL_VIEWS = (0, 3, 6, 9)


def preset_config(embed: int, depth: int, heads: int, img: int, features: int, out_channels: list[int],
                  layers: list[int]) -> dict:
    """A `config.json` for `VGGT.from_config` (the shipped v1 layout, scaled)."""
    dpt = {"dim_in": 2 * embed, "patch_size": 14, "features": features, "out_channels": out_channels,
           "intermediate_layer_idx": layers, "pos_embed": True, "feature_only": False, "down_ratio": 1,
           "conf_activation": "expp1"}
    return {
        "img_size": img, "patch_size": 14, "embed_dim": embed,
        "enable_camera": True, "enable_depth": True, "enable_point": True, "enable_track": False,
        "aggregator": {"img_size": img, "patch_size": 14, "embed_dim": embed, "depth": depth, "num_heads": heads,
                       "mlp_ratio": 4.0, "num_register_tokens": 4, "qkv_bias": True, "proj_bias": True,
                       "ffn_bias": True, "patch_embed": "conv", "aa_order": ["frame", "global"],
                       "aa_block_size": 1, "qk_norm": True, "rope_freq": 100, "init_values": 0.01},
        "camera_head": {"dim_in": 2 * embed, "trunk_depth": 1, "pose_encoding_type": "absT_quaR_FoV",
                        "num_heads": heads, "mlp_ratio": 2, "init_values": 0.01, "trans_act": "linear",
                        "quat_act": "linear", "fl_act": "relu"},
        "point_head": {**dpt, "output_dim": 4, "activation": "inv_log"},
        "depth_head": {**dpt, "output_dim": 2, "activation": "exp"},
        "rpg": {"kind": "ca-vggt", "max_views": 8, "image_size": img, "preprocess_mode": "object"},
    }


PRESETS: dict[str, dict] = {
    "s": preset_config(64, 4, 4, 112, 16, [8, 16, 24, 32], [0, 1, 2, 3]),  # = the shipped v1 shapes
    "m": preset_config(96, 6, 4, 112, 32, [16, 32, 48, 64], [1, 2, 4, 5]),
    "l": preset_config(128, 5, 4, 112, 32, [16, 32, 64, 96], [1, 2, 3, 4]),  # depth 6 would ship 15.7 MB
    "l140": preset_config(128, 5, 4, 140, 32, [16, 32, 64, 96], [1, 2, 3, 4]),
}


# ----------------------------------------------------------------------------------------------- data


class WorldViews(T.ShardSet):
    """The `views_*.npz` shards of one split in memory, in plan-item order: rgb [N, V, H, W, 3] uint8,
    depth [N, V, H, W] float16 (0 = background), K [N, V, 3, 3], w2c [N, V, 4, 4] (canonical world), family [N]."""

    kind = "views"

    def arrays(self, d) -> dict[str, np.ndarray]:
        T.require_item_cameras(d)
        K, w2c = d["K"].astype(np.float32), d["w2c"].astype(np.float32)
        ratio = np.array([yaw_alignment_ratio(visible_points(d["depth"][i], K[i], w2c[i]))
                          for i in range(len(d["item"]))], np.float32)
        return {"rgb": np.ascontiguousarray(d["rgba"][..., :3]), "depth": d["depth"], "K": K, "w2c": w2c,
                "item": d["item"], "family": d["family"], "yaw_ratio": ratio}

    @property
    def image_size(self) -> int:
        return int(self.cat["rgb"].shape[2])

    @property
    def views(self) -> int:
        return int(self.cat["rgb"].shape[1])


def visible_points(depth: np.ndarray, K: np.ndarray, w2c: np.ndarray, stride: int = 3) -> np.ndarray:
    """One shape's views (depth [V, H, W], K [V, 3, 3], w2c [V, 4, 4]) -> the world points of every
    `stride`-th foreground pixel of every view [N, 3]: the surface the renders see."""
    d = torch.from_numpy(depth.astype(np.float32))
    world = depth_to_world_points(d, torch.from_numpy(w2c), torch.from_numpy(K))
    keep = d > 0
    return world[:, ::stride, ::stride][keep[:, ::stride, ::stride]].double().numpy()


def yaw_alignment_ratio(points: np.ndarray, steps: int = 30) -> float:
    """Volume of the axis-aligned box of `points [N, 3]` as posed / the least such volume over turns about Y
    in [0°, 90°) (`steps` of them): 1 for a shape whose axes are the frame's or one symmetric about Y, above
    1 for a shape turned about Y by an angle that is not a quarter turn, or tilted. Such a shape breaks the
    canonical frame's premise (method.md §4: Y-up, front along ±X or ±Z): its images cannot show the frame,
    so its point-map targets have no answer."""
    if len(points) < 4:
        return 1.0
    c = points - points.mean(0)
    vol = lambda q: float(np.prod(q.max(0) - q.min(0)))  # noqa: E731
    best = min(vol(c @ np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]).T)
               for a in np.arange(steps) * (math.pi / 2 / steps))
    return vol(c) / max(best, 1e-12)


def canonical_rows(d: WorldViews, max_ratio: float) -> np.ndarray:
    """Rows of `d` whose shapes keep the canonical frame's premise (`yaw_ratio` <= max_ratio; 0 keeps all)."""
    r = d.cat["yaw_ratio"] if len(d) else np.zeros(0)
    return np.arange(len(r)) if max_ratio <= 0 else np.flatnonzero(r <= max_ratio)


def canonical_views(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> dict[str, torch.Tensor]:
    """One shape's views `[S, H, W, 3]` uint8, `[S, H, W]`, `[S, 3, 3]`, `[S, 4, 4]` (canonical world) ->
    images [S, 3, H, W] in [0, 1], depth [S, H, W], points [S, H, W, 3], valid [S, H, W], pose [S, 9],
    w2c [S, 4, 4], K [S, 3, 3], all in the relative canonical frame of view 0 (method.md §4)."""
    w2c_t = torch.from_numpy(w2c).float()
    k = canonical_yaw_k(camera_centers(w2c_t[0]))
    yaw = torch.eye(4)
    yaw[:3, :3] = rot_y_quarter(-k)
    w2c_c = transform_cameras(w2c_t, yaw).float()
    d = torch.from_numpy(depth.astype(np.float32))
    Kt = torch.from_numpy(K).float()
    H, W = d.shape[1:]
    vv, uu = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1)
    cam = torch.einsum("sij,hwj->shwi", torch.linalg.inv(Kt), pix) * d[..., None]
    R, t = w2c_c[:, :3, :3], w2c_c[:, :3, 3]
    world = torch.einsum("sji,shwj->shwi", R, cam - t[:, None, None, :])
    pose = extri_intri_to_pose_encoding(w2c_c[None, :, :3], Kt[None], (H, W))[0]
    img = torch.from_numpy(rgb).float().div_(255.0).permute(0, 3, 1, 2).contiguous()
    return dict(images=img, depth=d, points=world, valid=d > 0, pose=pose, w2c=w2c_c, K=Kt)


def make_batch(D: dict, ids: np.ndarray, n_views: int, rng: np.random.Generator | None,
               view_ids: tuple[int, ...] | None = None) -> dict[str, torch.Tensor]:
    """Shapes `ids`, each with `n_views` views drawn by `rng` (or the fixed `view_ids`) -> stacked batch."""
    items = []
    for i in ids:
        vs = np.asarray(view_ids) if view_ids is not None else rng.choice(D["rgb"].shape[1], n_views, replace=False)
        items.append(canonical_views(D["rgb"][i, vs], D["depth"][i, vs], D["K"][i, vs], D["w2c"][i, vs]))
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


# ---------------------------------------------------------------------------------------------- losses


def _quantile_filter(x: torch.Tensor, q: float = VALID_RANGE, min_elements: int = 1000, hard_max: float = 100.0):
    """VGGT's outlier filter: clamp at `hard_max`, keep the values below the `q` quantile (when enough remain)."""
    if x.numel() <= min_elements:
        return x
    x = x.clamp(max=hard_max)
    k = int(round(q * (x.numel() - 1))) + 1
    thr = torch.kthvalue(x.detach().reshape(-1), k).values
    keep = x < thr
    return x[keep] if int(keep.sum()) > min_elements else x


def gradient_loss(diff: torch.Tensor, valid: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """VGGT's "grad" term: L1 of the finite differences of the error map `diff [N, H, W, C]` between
    neighbouring valid pixels, per scale (every 2^s-th pixel), normalised by the valid count, mean over scales."""
    total = diff.new_zeros(())
    for s in range(scales):
        step = 2 ** s
        d = diff[:, ::step, ::step]
        m = valid[:, ::step, ::step, None].to(d.dtype)
        d = d * m
        gx = (d[:, :, 1:] - d[:, :, :-1]).abs() * (m[:, :, 1:] * m[:, :, :-1])
        gy = (d[:, 1:] - d[:, :-1]).abs() * (m[:, 1:] * m[:, :-1])
        n = m.sum() * d.shape[-1]
        if n > 0:
            total = total + (gx.clamp(max=100).sum() + gy.clamp(max=100).sum()) / n
    return total / scales


def regression_terms(pred: torch.Tensor, gt: torch.Tensor, conf: torch.Tensor, valid: torch.Tensor,
                     alpha: float = ALPHA) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """pred, gt `[B, S, H, W, C]`, conf, valid `[B, S, H, W]` -> (aleatoric term, plain error term,
    gradient term, per-pixel error `[B, S, H, W]`), as VGGT's `regression_loss`."""
    err = (pred - gt).norm(dim=-1)
    e, c = err[valid], conf[valid]
    if e.numel() == 0:
        z = pred.sum() * 0
        return z, z, z, err
    l_conf = _quantile_filter(c * e - alpha * torch.log(c)).mean()
    l_reg = _quantile_filter(e).mean()
    b, s, h, w, ch = pred.shape
    l_grad = gradient_loss((pred - gt).reshape(b * s, h, w, ch), valid.reshape(b * s, h, w))
    return l_conf, l_reg, l_grad, err


def rotation_matrices(pose: torch.Tensor) -> torch.Tensor:
    return quat_to_mat(F.normalize(pose[..., 3:7], dim=-1, eps=1e-6))


def camera_loss(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(translation L1, rotation-matrix L1, FoV L1) means of one iteration's encoding `[B, S, 9]`."""
    l_t = (pred[..., :3] - target[..., :3]).abs().clamp(max=100).mean()
    l_r = (rotation_matrices(pred) - quat_to_mat(target[..., 3:7])).abs().mean()
    l_f = (pred[..., 7:] - target[..., 7:]).abs().mean()
    return l_t, l_r, l_f


def align_distance(pose: torch.Tensor, depth: torch.Tensor | None, target: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Move each predicted camera along the line to the canonical origin to the GT camera's distance.

    After the object crop a view's distance D = ‖t‖ is nearly unobservable: a far camera with a long
    focal length sees the same image as a near one with a short focal length (the world's renders draw D
    from 2.4 to 20, the focal with it). Compared as they are, translation, field of view and depth carry
    an error of the size of D's spread that no image can reduce. Here the prediction is re-posed at the GT
    distance: t -> s·t, the field of view narrowed so that the object's image keeps its size (tan(fov/2)
    -> tan(fov/2) / s) and the depth shifted with the camera (z -> z + (s - 1)·t_z), s = ‖t_gt‖ / ‖t_pred‖
    (no gradient; clamped to [0.2, 5] for a fresh camera head). What stays is what the image shows: direction, rotation, the object's extent in view
    and its depth relief. `pose`, `target` `[B, S, 9]` (absT_quaR_FoV), depth `[B, S, H, W, 1]` or None."""
    t = pose[..., :3]
    s = (target[..., :3].norm(dim=-1) / t.norm(dim=-1).clamp(min=1e-3)).clamp(0.2, 5.0).detach()
    fov = 2 * torch.atan(torch.tan(pose[..., 7:].clamp(1e-3, 3.1) / 2) / s[..., None])
    aligned = torch.cat([t * s[..., None], pose[..., 3:7], fov], -1)
    if depth is None:
        return aligned, None
    shift = ((s - 1) * t[..., 2]).detach()
    return aligned, depth + shift[..., None, None, None]


def distance_loss(pose: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """|log ‖t_pred‖ - log ‖t_gt‖|: what is left of the distance once `align_distance` takes it out of the
    other terms (its optimum is the median distance of the views that look alike)."""
    return (torch.log(pose[..., :3].norm(dim=-1).clamp(min=1e-3)) - torch.log(target[..., :3].norm(dim=-1))).abs().mean()


def depth_route_points(out: dict, b: dict) -> torch.Tensor:
    """World points `[B, S, H, W, 3]` of the predicted depth × the predicted cameras (rotation, translation,
    focal from the encoding; principal point of the cut image, as the data's K has it)."""
    pose = out["pose_enc"].detach().float()
    R = rotation_matrices(pose)
    t = pose[..., :3]
    H, W = b["depth"].shape[-2:]
    fy = (H / 2) / torch.tan(pose[..., 7].clamp(min=1e-3) / 2)
    fx = (W / 2) / torch.tan(pose[..., 8].clamp(min=1e-3) / 2)
    cx, cy = b["K"][..., 0, 2], b["K"][..., 1, 2]
    vv, uu = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    d = out["depth"].detach()[..., 0].float()
    x = (uu - cx[..., None, None]) / fx[..., None, None] * d
    y = (vv - cy[..., None, None]) / fy[..., None, None] * d
    cam = torch.stack([x, y, d], -1)
    return torch.einsum("bsji,bshwj->bshwi", R, cam - t[:, :, None, None, :])


def rotation_angles_deg(R_pred: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations `[..., 3, 3]` -> `[...]` degrees."""
    r = R_pred @ R_gt.transpose(-1, -2)
    cos = ((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def relative_angles_deg(R_pred: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Rotations `[S, 3, 3]` -> angles `[S(S-1)/2]` between predicted and GT relative rotations R_i R_jᵀ."""
    i, j = torch.triu_indices(R_pred.shape[0], R_pred.shape[0], 1)
    rel_p = R_pred[i] @ R_pred[j].transpose(-1, -2)
    rel_g = R_gt[i] @ R_gt[j].transpose(-1, -2)
    return rotation_angles_deg(rel_p, rel_g)


def camera_elevations_deg(w2c: torch.Tensor) -> torch.Tensor:
    """Elevation (degrees) of each camera's centre above the canonical XZ plane (Y up): camera-from-world
    `[..., 3 or 4, 4]` -> `[...]`. A turn of the world about Y keeps it."""
    R, t = w2c[..., :3, :3], w2c[..., :3, 3]
    c = -(R.transpose(-1, -2) @ t[..., None])[..., 0]
    return torch.rad2deg(torch.asin((c[..., 1] / c.norm(dim=-1).clamp(min=1e-9)).clamp(-1, 1)))


def pose_w2c(pose: torch.Tensor) -> torch.Tensor:
    """absT_quaR_FoV encodings `[..., 9]` -> w2c `[..., 3, 4]` (rotation from the normalised quaternion)."""
    return torch.cat([rotation_matrices(pose), pose[..., :3, None]], -1)


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    """Spearman rank correlation of two 1-D tensors (ties broken by order; continuous values)."""
    if a.numel() < 3:
        return float("nan")
    ra = torch.empty_like(a, dtype=torch.float64)
    rb = torch.empty_like(b, dtype=torch.float64)
    ra[a.argsort()] = torch.arange(a.numel(), dtype=torch.float64)
    rb[b.argsort()] = torch.arange(b.numel(), dtype=torch.float64)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = float(ra.norm() * rb.norm())
    return float((ra * rb).sum() / den) if den > 0 else float("nan")


def forward_losses(model: VGGT, b: dict, bf16: bool, aligned: bool = False) -> tuple[dict, dict]:
    """The training losses (module doc). With `aligned`, translation, field of view and depth are compared
    after `align_distance`, and `DISTANCE_WEIGHT` × `distance_loss` learns the distance itself."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(b["images"])
    valid = b["valid"]
    depth = out["depth"].float()
    if aligned:
        _, depth = align_distance(out["pose_enc"].float(), depth, b["pose"])
    dc, dr, dg, _ = regression_terms(depth, b["depth"][..., None], out["depth_conf"].float(), valid)
    pc, pr, pg, p_err = regression_terms(out["world_points"].float(), b["points"], out["world_points_conf"].float(),
                                         valid)
    its = out["pose_enc_list"]
    n = len(its)
    lt = lr = lf = 0.0
    for i, p in enumerate(its):
        w = 0.6 ** (n - 1 - i)
        p = align_distance(p.float(), None, b["pose"])[0] if aligned else p.float()
        t_, r_, f_ = camera_loss(p, b["pose"])
        lt, lr, lf = lt + w * t_, lr + w * r_, lf + w * f_
    l_cam = (lt + lr + 0.5 * lf) / n
    total = dc + dr + dg + pc + pr + pg + CAMERA_WEIGHT * l_cam
    L = dict(total=total, depth_conf=dc, depth_reg=dr, depth_grad=dg, point_conf=pc, point_reg=pr, point_grad=pg,
             camera=l_cam, cam_t=lt / n, cam_r=lr / n, cam_fov=lf / n)
    if aligned:
        L["distance"] = distance_loss(out["pose_enc"].float(), b["pose"])
        L["total"] = total + DISTANCE_WEIGHT * L["distance"]
    return L, out


@torch.no_grad()
def geometry_metrics(out: dict, b: dict) -> dict[str, float]:
    """Mean errors over the batch's foreground pixels (canonical units) and rotation errors (degrees)."""
    valid = b["valid"]
    n = valid.sum().clamp(min=1)
    p_err = (out["world_points"].float() - b["points"]).norm(dim=-1)
    dc_err = (depth_route_points(out, b) - b["points"]).norm(dim=-1)
    d_err = (out["depth"][..., 0].float() - b["depth"]).abs()
    R_p, R_g = rotation_matrices(out["pose_enc"].float()), b["w2c"][..., :3, :3]
    return dict(point_err=float((p_err * valid).sum() / n), depthcam_err=float((dc_err * valid).sum() / n),
                depth_l1=float((d_err * valid).sum() / n),
                rot_err_deg=float(rotation_angles_deg(R_p, R_g).median()))


@torch.no_grad()
def validate(model: VGGT, val: WorldViews, n: int, bf16: bool, max_ratio: float = 0.0) -> dict[str, float]:
    """The val metrics (module doc) on the first `n` val shapes (of those `canonical_rows` keeps), views
    VAL_VIEWS, one shape at a time."""
    model.eval()
    rows: list[dict[str, float]] = []
    views = tuple(v for v in VAL_VIEWS if v < val.views)
    for i in canonical_rows(val, max_ratio)[:n]:
        b = make_batch(val.cat, np.array([i]), len(views), None, view_ids=views)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(b["images"])
        m = geometry_metrics(out, b)
        R_p, R_g = rotation_matrices(out["pose_enc"][0].float()), b["w2c"][0, :, :3, :3]
        m["rel_rot_err_deg"] = float(relative_angles_deg(R_p, R_g).median()) if len(views) > 1 else 0.0
        el_p, el_g = camera_elevations_deg(pose_w2c(out["pose_enc"][0].float())), camera_elevations_deg(b["w2c"][0])
        m["elev_err_deg"] = float((el_p - el_g).abs().median())  # the up direction, which any single view shows
        valid = b["valid"][0]
        p_err = (out["world_points"][0].float() - b["points"][0]).norm(dim=-1)[valid]
        d_err = (depth_route_points(out, b)[0] - b["points"][0]).norm(dim=-1)[valid]
        m["conf_rho_point"] = spearman(out["world_points_conf"][0].float()[valid], -p_err)
        m["conf_rho_depth"] = spearman(out["depth_conf"][0].float()[valid], -d_err)
        al_pose, al_depth = align_distance(out["pose_enc"].float(), out["depth"].float(), b["pose"])
        al = {"pose_enc": al_pose, "depth": al_depth}
        m["depthcam_aligned_err"] = float((depth_route_points(al, b)[0] - b["points"][0]).norm(dim=-1)[valid].mean())
        m["origin_err"] = float(b["points"][0][valid].norm(dim=-1).mean())  # a point map of zeros scores this
        rows.append(m)
    model.train()
    res = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
    res["val"] = 0.5 * (res["point_err"] + res["depthcam_err"])
    return res


# ---------------------------------------------------------------------------------------------- weights


def init_from(model: VGGT, path: Path) -> tuple[int, int]:
    """Copy the tensors of `path` (VGGT-layout folder, or a .pt holding `state_dict` / `model`) whose name
    and shape match into `model` -> (copied, total model tensors). SystemExit when none match."""
    if path.is_dir():
        from rpg_cli.models.vggt.vggt import find_weight_file, load_state_dict_file

        sd = load_state_dict_file(find_weight_file(path))
    else:
        ck = torch.load(path, weights_only=False, map_location="cpu")
        sd = ck.get("state_dict") or ck.get("model") or ck
    own = model.state_dict()
    match = {k: v.float() for k, v in sd.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    if not match:
        raise SystemExit(f"--init-from {path}: no tensor matches this preset's shapes")
    model.load_state_dict(match, strict=False)
    return len(match), len(own)


def parse_views(spec: str) -> tuple[int, int]:
    lo, _, hi = spec.partition("-")
    lo_i, hi_i = int(lo), int(hi or lo)
    if not 1 <= lo_i <= hi_i <= 8:
        raise SystemExit(f"--views: want A-B with 1 <= A <= B <= 8, got {spec!r}")
    return lo_i, hi_i


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=sorted(PRESETS), default="m")
    ap.add_argument("--minutes", type=float, default=30.0, help="wall time of this sitting")
    ap.add_argument("--total-steps", type=int, default=30000, help="schedule length (kept from the checkpoint)")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--views", default="1-6", help="views per sample, drawn per batch (A-B)")
    ap.add_argument("--lr", type=float, default=None,
                    help="base learning rate: a new run 4e-4; a resumed run keeps its own unless given (then recorded)")
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--weight-decay", type=float, default=0.01)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--val-shapes", type=int, default=55)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fp32", action="store_true", help="no bf16 autocast")
    ap.add_argument("--data", type=Path, default=C.RUNS / "world")
    ap.add_argument("--run", type=Path, default=None, help="checkpoint folder (default checkpoints/vggt_v2-<size>)")
    ap.add_argument("--export", type=Path, default=None, help="best.pt and train.log folder (default runs/<run name>)")
    ap.add_argument("--init-from", type=Path, default=None, help="VGGT folder or .pt: tensors with matching shapes")
    ap.add_argument("--max-yaw-ratio", type=float, default=1.1,
                    help="train and validate only on shapes whose yaw_alignment_ratio is at most this (0: all)")
    ap.add_argument("--distance", choices=["aligned", "absolute"], default=None,
                    help="compare translation, FoV and depth after `align_distance`, or as they are (the default); "
                         "a resumed run keeps its own")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log-every", type=int, default=25)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    vmin, vmax = parse_views(a.views)
    run = a.run or T.CHECKPOINTS / f"vggt_v2-{a.size}"
    export_dir = a.export or C.RUNS / run.name
    export_dir.mkdir(parents=True, exist_ok=True)
    log = export_dir / "train.log"
    a.bf16 = T.use_bf16_autocast(a.fp32, log)
    config = copy.deepcopy(PRESETS[a.size])
    model = VGGT.from_config(config)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr or T.DEFAULT_LR, weight_decay=a.weight_decay)
    np_rng = np.random.default_rng(a.seed)
    ckpt = run / "ckpt.pt"
    if ckpt.exists():
        st = T.load_checkpoint(ckpt, model, opt, np_rng)
        a.lr, note = T.sitting_lr(a.lr, st)
        if note:
            C.log(log, note)
        C.log(log, f"resumed at step {st.step} ({st.elapsed:.0f} s trained)")
        a.distance = a.distance or st.args.get("distance", "absolute")
        st.args["distance"] = a.distance
    else:
        st = T.RunState(total=a.total_steps, args={**vars(a), "data": str(a.data), "run": str(run),
                                                   "init_from": str(a.init_from) if a.init_from else None,
                                                   "distance": a.distance or "absolute"})
        a.lr, _ = T.sitting_lr(a.lr, st)
        a.distance = st.args["distance"]
        if a.init_from is not None:
            got, total = init_from(model, a.init_from)
            st.args["init_tensors"] = f"{got}/{total}"
            C.log(log, f"initialised {got}/{total} tensors from {a.init_from}")
    data, val = WorldViews(a.data, "train"), WorldViews(a.data, "val")
    while len(data) < a.batch:
        C.log(log, f"waiting for views_*.npz under {data.dir}")
        time.sleep(20)
        data.refresh()
    img = config["img_size"]
    for name, d in (("train", data), ("val", val)):
        if len(d) and d.image_size != img:
            raise SystemExit(f"{d.dir}: images are {d.image_size} px, preset {a.size} needs {img} px "
                             f"(make_world_data.py --recon-size {img} into another --out)")
    keep = canonical_rows(data, a.max_yaw_ratio)
    C.log(log, f"canonical frame premise (yaw ratio <= {a.max_yaw_ratio}): {len(keep)}/{len(data)} train, "
               f"{len(canonical_rows(val, a.max_yaw_ratio))}/{len(val)} val shapes kept")
    cursor = T.Cursor(**st.cursor) if st.cursor else T.Cursor(n=len(keep), seed=a.seed)
    n_params = sum(p.numel() for p in model.parameters())
    C.log(log, f"size {a.size}: {n_params / 1e6:.2f} M parameters, {len(data)} train / {len(val)} val shapes, "
               f"{data.views} views each, bf16 {a.bf16}, distance {a.distance}")
    stop, timer = T.StopFlag(), T.Timer(a.minutes * 60, st.elapsed)
    ema, t_mark, s_mark = None, time.time(), st.step

    def checkpoint() -> None:
        st.elapsed, st.cursor = timer.elapsed(), cursor.state()
        T.save_run(run, model, opt, st, np_rng,
                   f"CA-VGGT v2-{a.size}: 1/2 (point-head + depth x camera) error, canonical units")

    while st.step < st.total and not stop.stop and not timer.over():
        if st.step % 200 == 0 and data.refresh() and len(canonical_rows(data, a.max_yaw_ratio)) != cursor.n:
            keep = canonical_rows(data, a.max_yaw_ratio)  # new shards join from the next epoch
            cursor.n = len(keep)
        for g in opt.param_groups:
            g["lr"] = T.lr_at_step(st.step, st.total, a.lr, warmup=a.warmup)
        nv = int(np_rng.integers(vmin, vmax + 1))
        b = make_batch(data.cat, keep[cursor.take(a.batch)], nv, np_rng)
        L, out = forward_losses(model, b, a.bf16, aligned=a.distance == "aligned")
        T.optimizer_step(opt, L["total"], model.parameters())
        st.step += 1
        m = geometry_metrics(out, b)
        cur = 0.5 * (m["point_err"] + m["depthcam_err"])
        ema = T.running_mean(ema, cur)
        if st.step % a.log_every == 0:
            sps = (time.time() - t_mark) / max(st.step - s_mark, 1)
            t_mark, s_mark = time.time(), st.step
            C.log(log, f"step {st.step} views {nv} total {L['total'].item():.4f} err ema {ema:.4f} "
                       f"point {m['point_err']:.4f} depthcam {m['depthcam_err']:.4f} depth {m['depth_l1']:.4f} "
                       f"rot {m['rot_err_deg']:.1f} cam {L['camera'].item():.4f} lr {opt.param_groups[0]['lr']:.2e} "
                       f"{sps:.2f} s/step {timer.elapsed():.0f}s")
        if st.step % a.val_every == 0 or st.step == st.total:
            entry = {"step": st.step, "wall_s": round(timer.elapsed(), 1), "train": ema}
            if len(val):
                v = validate(model, val, a.val_shapes, a.bf16, a.max_yaw_ratio)
                entry.update({k if k == "val" else f"val_{k}": x for k, x in v.items()})
                if v["val"] < st.best_val:
                    st.best_val, st.best_step = v["val"], st.step
                    T.atomic_save({"config": config, "state_dict": model.state_dict(),
                                   "meta": {"step": st.step, "elapsed": timer.elapsed(), "loss_ema": ema,
                                            "shapes": len(data), "val": v, "size": a.size, "bf16": a.bf16,
                                            "views_per_sample": a.views, "init_from": st.args.get("init_from")}},
                                  export_dir / "best.pt")
            st.history.append(entry)
            C.log(log, f"eval {entry}")
            checkpoint()
    checkpoint()
    C.log(log, T.stopped_line(st, stop, timer))


if __name__ == "__main__":
    main()
