"""The golden checks on any device and dtype: rpg's modules against the upstream outputs in
../shared/reference/golden (tiny VAE, DiT, DINOv2, VGGT), built, cast and run as the loaders do.

    python tools/gpu_golden.py --device cuda --dtypes fp32,fp16      # tools/gpu_check.sh runs this
    python tools/gpu_golden.py --device cpu --dtypes fp32,bf16

Errors per output: max |ours − golden| / max |golden| ("max") and ‖ours − golden‖ / ‖golden‖ ("L2").
fp32 must keep max within 1e-4 (the CPU tests use 1e-5; GPU kernels sum in another order, TF32 is
switched off). bf16 / fp16 are held to the L2 bound `REDUCED_TOL` (set from CPU measurements with
about 2–3× margin): their max error is printed but not bounded, because a rounding can flip a token's
MoE expert choice, which changes that token alone by far more. Exit 1 when any output is outside.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
FP32_TOL = 1e-4
REDUCED_TOL = {"bf16": 6e-2, "fp16": 6e-3}
"""Relative L2 error of bf16 / fp16 against the fp32 golden outputs. Measured on the CPU: bf16 0.025 for
the DiT case whose MoE routing flips for a token, ≤ 0.009 elsewhere; fp16 ≤ 0.0019."""


def golden_dir() -> Path:
    for cand in (ROOT.parent / "shared" / "reference" / "golden", Path("/work/shared/reference/golden")):
        if cand.is_dir():
            return cand
    raise SystemExit("golden folder not found (../shared/reference/golden)")


def _cases(device: str, dtype: str):
    """Yield (name, ours, golden) for every output of the four golden sets."""
    from rpg_cli.models.hunyuan.dinov2 import Dinov2Model
    from rpg_cli.models.hunyuan.dit import ShapeDiT
    from rpg_cli.models.hunyuan.loader import keep_fp32 as shape_fp32
    from rpg_cli.models.hunyuan.vae import ShapeVAE
    from rpg_cli.models.precision import cast_model
    from rpg_cli.models.vggt.vggt import VGGT
    from rpg_cli.models.vggt.vggt import keep_fp32 as vggt_fp32

    g = golden_dir()
    dt = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[dtype]

    def load(name, cls, keep):
        d = load_file(str(g / f"{name}.safetensors"))
        m = cls(**json.loads((g / f"{name}.json").read_text())).eval()
        m.load_state_dict({k[len("weights."):]: v for k, v in d.items() if k.startswith("weights.")}, strict=True)
        return cast_model(m, dtype, keep, device), {k: v.to(device) for k, v in d.items() if not k.startswith("weights.")}

    with torch.no_grad():
        dit, d = load("dit_tiny", ShapeDiT, shape_fp32)
        yield "dit.velocity", dit(d["inputs.x"], d["inputs.t"], d["inputs.context"]), d["outputs.velocity"]
        yield "dit.velocity_b", dit(d["inputs.x_b"], d["inputs.t_b"], d["inputs.context_b"]), d["outputs.velocity_b"]
        vae, d = load("vae_tiny", ShapeVAE, shape_fp32)
        mean, _ = vae.encode_moments(d["inputs.enc_surface"], d["inputs.enc_query_rows"])
        yield "vae.enc_mean", mean, d["outputs.enc_mean"]
        yield "vae.dec_tokens", vae.decode(d["inputs.dec_z"].to(dt)), d["outputs.dec_tokens"]
        yield "vae.geo_logits", vae.query_sdf(d["inputs.geo_xyz"], d["outputs.dec_tokens"].to(dt)), d["outputs.geo_logits"][..., 0]
        dd = load_file(str(g / "dino_tiny.safetensors"))
        dino = Dinov2Model(json.loads((g / "dino_tiny.json").read_text())).eval()
        dino.load_state_dict({k[len("weights."):]: v for k, v in dd.items() if k.startswith("weights.")}, strict=True)
        dino = cast_model(dino, dtype, shape_fp32, device)
        yield "dino.last_hidden_state", dino(dd["inputs.pixel_values"].to(device).to(dt)), dd["outputs.last_hidden_state"].to(device)
        dv = load_file(str(g / "vggt_tiny.safetensors"))
        vggt = VGGT.from_config(json.loads((g / "vggt_tiny.json").read_text())).eval()
        vggt.load_state_dict({k: v for k, v in dv.items() if not k.startswith(("input.", "output."))}, strict=True)
        vggt = cast_model(vggt, dtype, vggt_fp32, device)
        for case in ("a", "b"):
            out = vggt(dv[f"input.{case}.images"].to(device))
            for k in ("world_points", "depth", "pose_enc"):
                yield f"vggt.{case}.{k}", out[k], dv[f"output.{case}.{k}"].to(device)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dtypes", default="fp32,fp16")
    args = ap.parse_args()
    if args.device.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    bad = 0
    for dtype in [d.strip() for d in args.dtypes.split(",") if d.strip()]:
        tol = FP32_TOL if dtype == "fp32" else REDUCED_TOL[dtype]
        worst = 0.0
        for name, ours, gold in _cases(args.device, dtype):
            diff = ours.float() - gold.float()
            err_max = float(diff.abs().max() / gold.float().abs().max().clamp_min(1e-12))
            err_l2 = float(diff.norm() / gold.float().norm().clamp_min(1e-12))
            err = err_max if dtype == "fp32" else err_l2
            finite = bool(torch.isfinite(ours).all())
            ok = finite and err <= tol
            bad += not ok
            worst = max(worst, err)
            print(f"{dtype:5s} {args.device:5s} {name:26s} max {err_max:.2e}  L2 {err_l2:.2e}  {'ok' if ok else 'FAIL'}"
                  f"{'' if finite else ' (non-finite)'}")
        print(f"{dtype:5s} {args.device:5s} worst {'max' if dtype == 'fp32' else 'L2'} {worst:.2e} (bound {tol:g})")
    print("golden checks: " + ("all within bounds" if not bad else f"{bad} outside the bounds"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
