"""6. modulate: confidence → α, then Noise-Pad + interpolation (method.md §3).

Z_noise = [√α·Z_inv + √(1−α)·R[:Q], R[Q:]], R [T, C] drawn once from `--seed`. Owns `--init`,
`--mapping`, `--c-min`, `--scale`, `--seed` and `--candidates`, so changing any of them never redoes the
inversion. With `--candidates N` (N > 1), Z_noise is `[N, T, C]`: one per seed `seed` … `seed + N − 1`, the
same Z_inv and α in each.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.flow.mapping import map_confidence
from rpg_cli.flow.noise_init import draw_noise, modulate
from rpg_cli.stages.common import StageContext, StageOutput
from rpg_cli.stages.model_configs import latent_tokens, shape_config


def inputs(p) -> tuple[str, ...]:
    return () if p.init == "random" else ("invert", "select")


def params(p, ctx: StageContext) -> dict[str, Any]:
    cfg = shape_config(ctx)
    own = {"init": p.init, "seed": p.seed, "num_latents": latent_tokens(ctx), "channels": cfg.embed_dim}
    if p.candidates > 1:  # absent at 1, so single-sample runs keep their keys
        own["candidates"] = p.candidates
    if p.init == "interp":
        own.update(mapping=p.mapping, c_min=p.c_min, scale=p.scale)
    return own


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {}


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    T, C = params["num_latents"], params["channels"]
    n = int(params.get("candidates", 1))
    init = params["init"]
    z_inv = alpha = None
    if init != "random":
        z_inv = torch.from_numpy(np.asarray(inputs["invert"]["z_inv"], np.float32))
        Q = z_inv.shape[0]
        if init == "interp":
            c = torch.from_numpy(np.asarray(inputs["select"]["query_conf"], np.float32))
            alpha = map_confidence(c, params["mapping"], c_min=params["c_min"], scale=params["scale"])
        else:
            alpha = torch.ones(Q)
    z_noise = torch.stack([modulate(z_inv, alpha, draw_noise(T, C, params["seed"] + i), init) for i in range(n)])
    q = 0 if z_inv is None else int(z_inv.shape[0])
    return StageOutput(
        arrays={
            "z_noise": (z_noise[0] if n == 1 else z_noise).numpy().astype(np.float32),
            "alpha": (np.zeros(0, np.float32) if alpha is None else alpha.numpy().astype(np.float32)),
            "token_split": np.array([q, T - q], np.int64),
        },
        meta={"inverted_tokens": q, "random_tokens": T - q, **({"candidates": n} if n > 1 else {})},
    )
