"""3. select: resample S to the encoder's point count, choose the query points q̃ by FPS, and give each
the mean confidence of its k nearest points of S (method.md §2, §3).

The resampling seed and the FPS start are fixed (0) and never tied to `--seed`, so changing the seed
never redoes the inversion.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.flow.noise_init import query_token_count
from rpg_cli.geometry.fps import farthest_point_sample
from rpg_cli.geometry.knn import knn_mean_confidence
from rpg_cli.stages.common import StageContext, StageOutput
from rpg_cli.stages.model_configs import latent_tokens, shape_config

RESAMPLE_SEED = 0
FPS_START = 0


def inputs(params) -> tuple[str, ...]:
    return ("reconstruct",)


def params(p, ctx: StageContext) -> dict[str, Any]:
    cfg = shape_config(ctx)
    return {
        "pc_size": cfg.pc_size,
        "point_feats": cfg.point_feats,
        "query_tokens": query_token_count(p.init, latent_tokens(ctx), p.query_tokens),
        "knn": p.knn,
        "resample_seed": RESAMPLE_SEED,
        "fps_start": FPS_START,
    }


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {}


def resample_surface(points: np.ndarray, normals: np.ndarray, n: int, seed: int) -> np.ndarray:
    """[N, 3] + [N, 3] → [n, 6] rows of S: every point once when N ≥ n is impossible, else a seeded
    choice without replacement; with N < n all points plus a seeded choice with replacement."""
    rng = np.random.default_rng(seed)
    N = points.shape[0]
    if N >= n:
        idx = np.sort(rng.choice(N, size=n, replace=False))
    else:
        idx = np.concatenate([np.arange(N), rng.choice(N, size=n - N, replace=True)])
    return np.concatenate([points[idx], normals[idx]], axis=1).astype(np.float32)


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    rec = inputs["reconstruct"]
    points = np.asarray(rec["points"], np.float32)
    normals = np.asarray(rec["normals"], np.float32)
    conf = np.asarray(rec["conf"], np.float32)
    rows = resample_surface(points, normals, params["pc_size"], params["resample_seed"])
    extra = params["point_feats"] - 3  # upstream: normal (3) + sharp-edge flag (0 here)
    if extra > 0:
        rows = np.concatenate([rows, np.zeros((rows.shape[0], extra), np.float32)], axis=1)
    Q = params["query_tokens"]
    if Q > rows.shape[0]:
        from rpg_cli.errors import InputError

        raise InputError(f"--query-tokens: {Q} queries but the encoder samples only {rows.shape[0]} points")
    idx = farthest_point_sample(torch.from_numpy(rows[:, :3]), Q, start=params["fps_start"])
    query_conf = knn_mean_confidence(
        torch.from_numpy(rows[idx.numpy(), :3]), torch.from_numpy(points), torch.from_numpy(conf), k=params["knn"]
    )
    return StageOutput(
        arrays={
            "surface": rows,
            "query_idx": idx.numpy().astype(np.int64),
            "query_conf": np.asarray(query_conf, np.float32),
        },
        meta={"num_points_in": int(points.shape[0])},
    )
