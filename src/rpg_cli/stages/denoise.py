"""7. denoise: the (multi-view) DiT from Z_noise (t = 0) to data (t = 1), RF-Solver of the run's
order, classifier-free guidance (unconditional = all-zero context), method.md §2, §5. With `--candidates N`
the N noises of `modulate` are denoised as one batch, Z_data `[N, T, C]`."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.flow.solvers import sample, uniform_grid
from rpg_cli.stages.common import StageContext, StageOutput
from rpg_cli.stages.conditioning import conditioning_params
from rpg_cli.stages.invert import velocity_for


def inputs(p) -> tuple[str, ...]:
    return ("modulate", "segment", "reconstruct") if p.images else ("modulate",)


def params(p, ctx: StageContext) -> dict[str, Any]:
    own = {"steps": p.steps, "order": p.order, "guidance": p.guidance}
    own.update(conditioning_params(p, ctx) if p.images else {"diffusion": "unconditional"})
    return own


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {"shape": ctx.identity("shape"), "shape_dtype": ctx.dtype("shape")}


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    z = torch.from_numpy(np.asarray(inputs["modulate"]["z_noise"], np.float32)).to(ctx.device)
    batch = z if z.ndim == 3 else z[None]  # [N, T, C] candidates, or one sample [T, C]
    v = velocity_for(ctx, inputs, params, guidance=params["guidance"])
    res = sample(v, batch, uniform_grid(params["steps"]), order=params["order"], return_nfe=True,
                 callback=lambda i, n: ctx.progress("denoise", i, n))
    out = res.x.float().cpu()
    return StageOutput(arrays={"z_data": (out if z.ndim == 3 else out[0]).numpy()}, nfe=int(v.rows))
