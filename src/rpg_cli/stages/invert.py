"""5. invert: Z_inv = Inv(Z_data), the RF-Solver Taylor scheme from data (t = 1) back to noise (t = 0)
with the same image condition as denoising and guidance 1 (method.md §2). Runs on the encoded tokens
alone (the DiT has no positional embedding, so any token count works)."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.flow.solvers import invert as invert_flow
from rpg_cli.flow.solvers import uniform_grid
from rpg_cli.stages.common import StageContext, StageOutput
from rpg_cli.stages.conditioning import build_context, conditioning_params


def inputs(p) -> tuple[str, ...]:
    return ("encode", "segment", "reconstruct") if p.images else ("encode",)


def params(p, ctx: StageContext) -> dict[str, Any]:
    own = {"steps": p.n_inversion_steps, "order": p.order, "guidance": 1.0}
    own.update(conditioning_params(p, ctx) if p.images else {"diffusion": "unconditional"})
    return own


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {"shape": ctx.identity("shape"), "shape_dtype": ctx.dtype("shape")}


def velocity_for(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any], guidance: float):
    from rpg_cli.models.hunyuan.velocity import make_velocity

    model = ctx.shape_model()
    if params["diffusion"] == "unconditional":
        ctx_tokens = None
    else:
        ctx_tokens = build_context(ctx, inputs["segment"], inputs.get("reconstruct"), params["diffusion"], params["cond_view"])
    if ctx_tokens is None:
        # no images: the unconditional branch (an all-zero context of the single-view length)
        cond = model.conditioner
        n = (cond.image_size // cond.patch_size) ** 2 + 1
        ctx_tokens = torch.zeros(1, n, cond.context_dim, device=ctx.device, dtype=next(model.dit.parameters()).dtype)
    return make_velocity(model.dit, ctx_tokens, guidance=guidance)


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    z = torch.from_numpy(np.asarray(inputs["encode"]["z_data"], np.float32)).to(ctx.device)
    v = velocity_for(ctx, inputs, params, guidance=1.0)
    ts = uniform_grid(params["steps"])
    res = invert_flow(v, z[None], ts, order=params["order"], return_nfe=True,
                      callback=lambda i, n: ctx.progress("invert", i, n))
    return StageOutput(arrays={"z_inv": res.x[0].float().cpu().numpy()}, nfe=int(v.rows))
