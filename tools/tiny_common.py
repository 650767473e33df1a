"""Shared helpers of the rpg-tiny training scripts (tools/, not part of the installed CLI).

Data access for the `make_tiny_data.py` shards, partial-view visibility of surface samples, FPS queries,
the tiny configurations, checkpoint save/resume and a time-based cosine learning-rate schedule.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from rpg_cli.geometry.fps import farthest_point_sample

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs"
DATA = RUNS / "data"
WEIGHTS = ROOT / "src" / "rpg_cli" / "weights" / "rpg-tiny"

SDF_SCALE = 10.0
"""The VAE decoder is trained to output clamp(SDF_SCALE * sdf, -1, 1) (positive inside, surface 0): the
signed distance in units of 0.1, truncated at +-0.1 canonical units."""

VAE_PARAMS: dict = dict(
    num_latents=128, embed_dim=16, width=64, heads=4, num_decoder_layers=2, num_encoder_layers=1,
    pc_size=1024, pc_sharpedge_size=0, point_feats=4, downsample_ratio=8, geo_decoder_downsample_ratio=1,
    geo_decoder_mlp_expand_ratio=4, geo_decoder_ln_post=True, num_freqs=8, include_pi=False, qkv_bias=False,
    qk_norm=True, label_type="binary", drop_path_rate=0.0, scale_factor=1.0, use_ln_post=True,
)
"""ShapeVAE-tiny: 128 tokens (64 encoded + 64 Noise-Pad in the pipeline) x 16 channels, width 64, 1024 points."""


VGGT_IMAGE_SIZE = 112
"""CA-VGGT-tiny's input size (tools/train_vggt.py)."""

DIT_IMAGE_SIZE = 112
DINO_CONFIG: dict = dict(
    hidden_size=64, num_hidden_layers=3, num_attention_heads=4, mlp_ratio=4, patch_size=14, image_size=DIT_IMAGE_SIZE,
    num_channels=3, hidden_act="gelu", layer_norm_eps=1e-6, layerscale_value=1.0, use_swiglu_ffn=False,
    qkv_bias=True, hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0, drop_path_rate=0.0,
    initializer_range=0.02, model_type="dinov2",
)


def dit_params(vae_params: dict) -> dict:
    return dict(input_size=vae_params["num_latents"], in_channels=vae_params["embed_dim"], hidden_size=128,
                context_dim=DINO_CONFIG["hidden_size"], depth=5, num_heads=4, mlp_ratio=4.0, norm_type="layer",
                qk_norm_type="rms", qk_norm=True, text_len=4 * (1 + (DIT_IMAGE_SIZE // 14) ** 2), qkv_bias=False,
                with_decoupled_ca=False, use_pos_emb=False, use_attention_pooling=False,
                guidance_cond_proj_dim=None, num_moe_layers=0, num_experts=2, moe_top_k=1)


def log(path: Path, msg: str) -> None:
    with open(path, "a") as f:
        f.write(time.strftime("%H:%M:%S ") + msg + "\n")


class GeoData:
    """All `geo_*.npz` shards of a split held in memory (float16), reloaded on demand as shards appear."""

    def __init__(self, split: str = "train", root: Path = DATA) -> None:
        self.dir = root / split
        self.files: list[Path] = []
        self.arrays: dict[str, list[np.ndarray]] = {}
        self.refresh()

    def refresh(self) -> int:
        new = sorted(p for p in self.dir.glob("geo_*.npz") if not p.name.endswith(".tmp.npz"))
        for p in new:
            if p in self.files:
                continue
            try:
                d = dict(np.load(p))
            except Exception:  # a shard being written
                continue
            self.files.append(p)
            for k, v in d.items():
                self.arrays.setdefault(k, []).append(v)
        self.cat = {k: np.concatenate(v) for k, v in self.arrays.items()}
        return len(self)

    def __len__(self) -> int:
        return 0 if not self.cat else int(self.cat["seed"].shape[0])


def random_view_dirs(n: int, rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def visible_mask(points: np.ndarray, normals: np.ndarray, centers: np.ndarray, res: int = 64,
                 fov_deg: float = 50.0, tol: float = 0.03) -> np.ndarray:
    """`points [N, 3]`, `normals [N, 3]`, camera centres `[V, 3]` looking at the origin -> `[N]` bool:
    seen from at least one camera (front-facing and within `tol` of the z-buffer minimum of its pixel)."""
    seen = np.zeros(points.shape[0], bool)
    f = 0.5 * res / math.tan(math.radians(fov_deg) / 2)
    for c in centers:
        z = -c / np.linalg.norm(c)
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.99 else np.array([1.0, 0.0, 0.0])
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        rel = points - c
        cam = np.stack([rel @ x, rel @ y, rel @ z], 1)
        u = np.clip((cam[:, 0] / cam[:, 2] * f + res / 2).astype(int), 0, res - 1)
        v = np.clip((cam[:, 1] / cam[:, 2] * f + res / 2).astype(int), 0, res - 1)
        pix = v * res + u
        zbuf = np.full(res * res, np.inf)
        np.minimum.at(zbuf, pix, cam[:, 2])
        front = (normals * (c - points)).sum(1) > 0
        seen |= front & (cam[:, 2] <= zbuf[pix] + tol)
    return seen


def fps_rows(rows: torch.Tensor, k: int, start: int = 0) -> torch.Tensor:
    """`rows [N, C]` -> `[k, C]` chosen by FPS on xyz from index `start` (fpsample's bucket FPS: fast,
    training only; the pipeline uses the exact `rpg_cli.geometry.fps`)."""
    import fpsample

    idx = fpsample.bucket_fps_kdline_sampling(rows[:, :3].numpy().astype(np.float32), k, 5, start_idx=start)
    return rows[torch.from_numpy(np.asarray(idx, dtype=np.int64))]


def surface_rows(pts_nrm: np.ndarray) -> torch.Tensor:
    """`[N, 6]` xyz + normal -> `[N, 7]` encoder rows (sharp flag 0), float32."""
    t = torch.from_numpy(pts_nrm.astype(np.float32))
    return torch.cat([t, torch.zeros(t.shape[0], 1)], 1)


def lr_at(frac: float, base: float, warm: float = 0.03, floor: float = 0.05) -> float:
    """Cosine schedule over the fraction of the time budget used (warm-up first)."""
    if frac < warm:
        return base * max(frac / warm, 0.02)
    p = min((frac - warm) / (1 - warm), 1.0)
    return base * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p)))


def save_ckpt(path: Path, **state) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)
