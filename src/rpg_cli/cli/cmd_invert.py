"""`rpg invert CLOUD -o noise.npz`: bring your own point cloud; select → encode → invert → modulate
(with `--mesh`, also denoise + extract)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from rpg_cli.cli.color_flags import COLOR_HELP, NO_COLOR_HELP
from rpg_cli.cli.common import emit_json, run_guarded
from rpg_cli.errors import InputError


def invert(
    cloud: Path = typer.Argument(..., help="Point cloud (.ply with optional confidence/normal properties, .npy, .npz, or a dataset surface.npz with --normalize), canonical cube [-1,1]³."),
    output: Path = typer.Option(..., "-o", "--output", help="Output .npz: Z_noise, α per token, the token split and the parameters."),
    mesh: Optional[Path] = typer.Option(None, "--mesh", help="Also denoise and extract this mesh (.glb/.obj/.ply/.stl)."),
    conf: Optional[Path] = typer.Option(None, "--conf", help="Per-point confidence (.npy, one value per point)."),
    normalize: bool = typer.Option(False, "--normalize", help="Normalise the cloud's bounding box into the cube first."),
    images: Optional[Path] = typer.Option(None, "--images", help="Conditioning images (a transforms.json there enables multi-view)."),
    views: Optional[str] = typer.Option(None, "--views", help="View selection among --images (as for reconstruct)."),
    masks: Optional[Path] = typer.Option(None, "--masks", help="Masks for --images."),
    steps: int = typer.Option(50, "--steps", help="Denoising intervals (with --mesh)."),
    inversion_steps: Optional[int] = typer.Option(None, "--inversion-steps", help="Inversion intervals (default: --steps)."),
    order: int = typer.Option(2, "--order", help="RF-Solver order (1, 2, 3)."),
    guidance: Optional[float] = typer.Option(None, "--guidance", help="Classifier-free guidance scale of denoising (inversion uses 1). Default: the checkpoint's recommended scale, 5.0 for Hunyuan3D-2.1 (rpg-tiny records its own)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random tokens."),
    init: str = typer.Option("interp", "--init", help="interp | pad | inv | random."),
    mapping: str = typer.Option("linear", "--mapping", help="linear | sigmoid | exp."),
    c_min: float = typer.Option(0.5, "--c-min", help="c_min of the linear mapping."),
    scale: float = typer.Option(1.0, "--scale", help="Scale of the sigmoid / exponential mappings."),
    knn: int = typer.Option(15, "--knn", help="Neighbours averaged into a query's confidence."),
    query_tokens: Optional[int] = typer.Option(None, "--query-tokens", help="Inverted tokens (default: half the latent tokens)."),
    octree_resolution: int = typer.Option(256, "--octree-resolution", help="Grid resolution (with --mesh)."),
    color: Optional[str] = typer.Option(None, "--color", help=COLOR_HELP + " Without --images: the cloud's own colours, if it has any."),
    no_color: bool = typer.Option(False, "--no-color", help=NO_COLOR_HELP),
    weights: Optional[Path] = typer.Option(None, "--weights", help="Hunyuan3D-2.1 folder (default: rpg-tiny)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    dtype: str = typer.Option("auto", "--dtype", help="auto | fp32 | bf16 | fp16: dtype of the networks' weights (norms, softmax, the ODE state and the SDF grid stay fp32). auto: fp16 on CUDA; on a CPU the checkpoint's rpg.cpu_dtype, else bf16 with native bf16 (AMX/AVX512-BF16), else fp32."),
    work_dir: Optional[Path] = typer.Option(None, "--work-dir", help="Stage cache folder (default: <output>.rpg/)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress output."),
    verbose: bool = typer.Option(False, "-v", "--verbose", help="Tracebacks of internal errors."),
) -> None:
    """Invert your own point cloud to the DiT's noise (Noise-Pad + confidence interpolation)."""

    def body() -> None:
        import numpy as np

        from rpg_cli.cache import encode_npz, atomic_write_bytes
        from rpg_cli.cli.runner import check_output_path, execute, resolve_device
        from rpg_cli.pipeline import RunParams, default_workdir

        t0 = time.perf_counter()
        if not cloud.is_file():
            raise InputError(f"{cloud}: no such point-cloud file")
        if output.suffix.lower() != ".npz":
            raise InputError(f"{output}: the noise output must be a .npz file")
        check_output_path(output.with_suffix(".glb"), None)
        mesh_fmt = check_output_path(mesh, None) if mesh is not None else None
        from rpg_cli.cli.color_flags import resolve_color

        color_mode = resolve_color(color, no_color, mesh, mesh_fmt)
        files: list[Path] = []
        gt_cam = None
        if images is not None:
            from rpg_cli.cli.runner import resolve_images

            files, _ = resolve_images([images], views)
            tj = (images if images.is_dir() else images.parent) / "transforms.json"
            gt_cam = str(tj) if tj.is_file() else None
        params = RunParams(
            images=tuple(str(f) for f in files),
            cloud=str(cloud),
            cloud_conf=str(conf) if conf else None,
            normalize_cloud=normalize,
            masks_dir=str(masks) if masks else None,
            gt_cameras=gt_cam,
            steps=steps,
            inversion_steps=inversion_steps,
            order=order,
            guidance=guidance,
            seed=seed,
            octree_resolution=octree_resolution,
            init=init,
            mapping=mapping,
            c_min=c_min,
            scale=scale,
            knn=knn,
            query_tokens=query_tokens,
            diffusion="multi" if gt_cam else "single",
            color=color_mode,
            weights=str(weights) if weights else None,
            device=resolve_device(device),
            dtype=dtype,
        ).validate()
        wd = work_dir or default_workdir(output)
        stages = ["segment"] if files else []
        stages += ["reconstruct"] + ([] if init == "random" else ["select", "encode", "invert"]) + ["modulate"]
        if mesh is not None:
            stages += ["denoise", "extract"]
        summary, result = execute(
            params, wd, output=mesh, fmt=mesh_fmt or "glb", quiet=quiet or json_out, verbose=verbose, stages=stages
        )
        arts = result.artifacts
        mod = arts["modulate"]
        doc = {
            "z_noise": np.asarray(mod["z_noise"], np.float32),
            "alpha": np.asarray(mod["alpha"], np.float32),
            "token_split": np.asarray(mod["token_split"], np.int64),
            "params": np.frombuffer(_params_json(summary["params"]).encode(), dtype=np.uint8),
        }
        atomic_write_bytes(output, encode_npz(doc, {"stage": "rpg-invert"}))
        summary["outputs"]["noise"] = str(output)
        summary["seconds_total"] = round(time.perf_counter() - t0, 3)
        if json_out:
            emit_json(summary)

    run_guarded(body, verbose=verbose)


def _params_json(d) -> str:
    import json

    return json.dumps(d, sort_keys=True)
