"""Benchmark `rpg reconstruct` end to end: cold run, fully cached rerun, peak RSS, and the share of
wall time spent outside network evaluations, with a per-stage table.

    python tools/bench_pipeline.py examples/chair/render_cond --views 9,18,19,20

Runs in-process (one Python, so the cached rerun measures the pipeline, not interpreter start-up;
the CLI's own start-up is timed separately with a subprocess). Network time is measured with forward
hooks on the top-level networks (DiT, DINO encoder, CA-VGGT, VAE encoder / decoder trunk / geometry
decoder), which do not nest.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", type=Path)
    ap.add_argument("--views", default="9,18,19,20")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--octree-resolution", type=int, default=256)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--recon-weights", default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--candidates", type=int, default=None, help="default: the shape checkpoint's rpg.candidates")
    args = ap.parse_args()

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from rpg_cli.cli.runner import resolve_images
    from rpg_cli.pipeline import RunParams, run_pipeline
    from rpg_cli.stages.common import StageContext

    files, ids = resolve_images([args.images], args.views)
    params = RunParams(
        images=tuple(map(str, files)), view_ids=tuple(ids), steps=args.steps,
        octree_resolution=args.octree_resolution, weights=args.weights, recon_weights=args.recon_weights,
        candidates=args.candidates,
    ).validate()
    net_time: dict[str, float] = defaultdict(float)

    def hook(name, module):
        starts = []

        def pre(m, inp):
            starts.append(time.perf_counter())

        def post(m, inp, out):
            net_time[name] += time.perf_counter() - starts.pop()

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    def hook_shape(shape) -> None:
        hook("dit", shape.dit)
        hook("dino", shape.conditioner.main_image_encoder)
        hook("vae.encoder", shape.vae.encoder)
        hook("vae.trunk", shape.vae.transformer)
        hook("vae.geo_decoder", shape.vae.geo_decoder)

    def hooked(load, attach):
        """`load` that attaches the timing hooks to every model it returns, once: the context keeps one
        network family in memory at a time, so the pipeline reloads the shape model after CA-VGGT ran
        and a model hooked before the run would time nothing."""

        def wrapped():
            model = load()
            if not getattr(model, "_bench_hooked", False):
                attach(model)
                model._bench_hooked = True
            return model

        return wrapped

    ctx = StageContext(params=params, device="cpu")
    ctx.shape_model = hooked(ctx.shape_model, hook_shape)
    ctx.recon_model = hooked(ctx.recon_model, lambda recon: hook("ca-vggt", recon))

    work = Path(tempfile.mkdtemp(prefix="rpg-bench-"))
    try:
        t0 = time.perf_counter()
        cold = run_pipeline(params, work / "w", ctx=ctx)
        cold_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        warm = run_pipeline(params, work / "w", ctx=ctx)
        warm_s = time.perf_counter() - t0
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out = work / "cli.glb"
        subprocess.run([sys.executable, "-m", "rpg_cli", "reconstruct", str(args.images), "-o", str(out),
                        "--views", args.views, "--steps", str(args.steps), "--octree-resolution",
                        str(args.octree_resolution), "--work-dir", str(work / "w"), "-q"]
                       + (["--weights", args.weights] if args.weights else [])
                       + (["--recon-weights", args.recon_weights] if args.recon_weights else []), check=True)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "rpg_cli", "reconstruct", str(args.images), "-o", str(out),
                        "--views", args.views, "--steps", str(args.steps), "--octree-resolution",
                        str(args.octree_resolution), "--work-dir", str(work / "w"), "-q"]
                       + (["--weights", args.weights] if args.weights else [])
                       + (["--recon-weights", args.recon_weights] if args.recon_weights else []), check=True)
        cli_cached_s = time.perf_counter() - t0
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print(f"{'stage':<12} {'seconds':>8} {'nfe':>5}")
    for r in cold.records:
        print(f"{r.stage:<12} {r.seconds:8.2f} {r.nfe:5d}")
    total_net = sum(net_time.values())
    print(f"cold run            {cold_s:8.2f} s   (budget ≤ 30 s, README command cold)")
    print(f"cached rerun        {warm_s:8.2f} s   in-process; CLI incl. start-up {cli_cached_s:.2f} s (target ≤ 5 s)")
    print(f"peak RSS            {peak_mb:8.0f} MB  (target ≤ 2048 MB)")
    print("network time        " + ", ".join(f"{k} {v:.2f}s" for k, v in sorted(net_time.items())))
    print(f"outside networks    {100 * (cold_s - total_net) / cold_s:8.1f} %  (target ≤ 10 %)")
    assert all(r.cached for r in warm.records)


if __name__ == "__main__":
    main()
