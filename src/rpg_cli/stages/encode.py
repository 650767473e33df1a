"""4. encode: Z_data = Encoder(S, q̃), the VAE posterior mean at the FPS queries, × scale_factor
(method.md §2; Hunyuan3D-2.1 scales latents once after encoding and unscales once before decoding)."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.stages.common import StageContext, StageOutput


def inputs(p) -> tuple[str, ...]:
    return ("select",)


def params(p, ctx: StageContext) -> dict[str, Any]:
    return {"posterior": "mean"}


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {"shape": ctx.identity("shape"), "shape_dtype": ctx.dtype("shape")}


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    model = ctx.shape_model()
    vae = model.vae
    sel = inputs["select"]
    surface = torch.from_numpy(np.asarray(sel["surface"], np.float32)).to(ctx.device)
    idx = torch.from_numpy(np.asarray(sel["query_idx"], np.int64)).to(ctx.device)
    with torch.no_grad():  # points in float32 whatever the weights' dtype (the VAE casts after its Fourier features)
        z = vae.encode(surface[None], queries=surface[idx][None], sample_posterior=False)
    z = (z[0].float() * float(model.scale_factor)).cpu()
    return StageOutput(arrays={"z_data": z.numpy().astype(np.float32)}, meta={"tokens": int(z.shape[0])})
