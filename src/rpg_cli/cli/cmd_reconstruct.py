"""`rpg reconstruct IMAGES -o mesh.glb`: the whole ReconPlusGen pipeline."""

from __future__ import annotations

import time
from pathlib import Path
from typing import List, Optional

import typer

from rpg_cli.cli.color_flags import COLOR_HELP, NO_COLOR_HELP
from rpg_cli.cli.common import emit_json, run_guarded


def reconstruct(
    images: List[Path] = typer.Argument(..., help="A folder of images (sorted by name; other files ignored) or image files."),
    output: Path = typer.Option(..., "-o", "--output", help="Output mesh (.glb, .obj, .ply, .stl)."),
    views: Optional[str] = typer.Option(
        None, "--views", help="0-based positions in the sorted image list, e.g. 9,18,19,20, or dora2/dora4/dora8/…/all. "
        "The first is the reference view. Default: dora4 with ≥ 21 images, else all."
    ),
    cond_view: Optional[int] = typer.Option(None, "--cond-view", help="Image position of the single-view condition (default: the first of --views)."),
    masks: Optional[Path] = typer.Option(None, "--masks", help="Folder of masks with the images' file stems."),
    gt_cameras: bool = typer.Option(False, "--gt-cameras", help="Use the transforms.json beside the images for the cameras (paper's GT-poses row)."),
    steps: int = typer.Option(50, "--steps", help="Denoising intervals."),
    inversion_steps: Optional[int] = typer.Option(None, "--inversion-steps", help="Inversion intervals (default: --steps)."),
    order: int = typer.Option(2, "--order", help="RF-Solver Taylor order for both directions (1, 2, 3)."),
    guidance: Optional[float] = typer.Option(None, "--guidance", help="Classifier-free guidance scale of denoising (inversion uses 1). Default: the checkpoint's recommended scale, 5.0 for Hunyuan3D-2.1 (rpg-tiny records its own)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random tokens."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Samples from seeds SEED … SEED+N−1; the mesh is the one whose solid agrees best with the input silhouettes (mean IoU through the run's cameras). Default: the checkpoint's rpg.candidates (rpg-tiny: 6)."),
    fit_steps: Optional[int] = typer.Option(None, "--fit-steps", help="Gradient steps fitting the chosen sample to the input silhouettes (every mask pixel's ray must meet the solid inside the visual hull; where the solid is clipped to the hull); 0: none. Default: the checkpoint's rpg.silhouette_fit_steps (rpg-tiny: 30)."),
    octree_resolution: int = typer.Option(256, "--octree-resolution", help="Marching-cubes grid resolution (presets 196/256/384)."),
    init: str = typer.Option("interp", "--init", help="Noise initialisation: interp | pad | inv | random (the paper's ablation rows)."),
    mapping: str = typer.Option("linear", "--mapping", help="Confidence → α mapping: linear | sigmoid | exp."),
    c_min: float = typer.Option(0.5, "--c-min", help="c_min of the linear mapping."),
    scale: float = typer.Option(1.0, "--scale", help="Scale s of the sigmoid / exponential mappings."),
    knn: int = typer.Option(15, "--knn", help="Nearest points of S averaged into a query's confidence."),
    query_tokens: Optional[int] = typer.Option(None, "--query-tokens", help="Inverted tokens for pad/interp (default: half the latent tokens)."),
    diffusion: str = typer.Option("multi", "--diffusion", help="multi (all views condition the DiT) | single (the condition view only)."),
    weights: Optional[Path] = typer.Option(None, "--weights", help="Hunyuan3D-2.1 folder (holding hunyuan3d-dit-v2-1/); default: shipped rpg-tiny."),
    recon_weights: Optional[Path] = typer.Option(None, "--recon-weights", help="VGGT-layout folder (config.json + model.safetensors); default: shipped rpg-tiny CA-VGGT."),
    recon_kind: Optional[str] = typer.Option(None, "--recon-kind", help="ca-vggt | vggt (default: from the checkpoint config)."),
    align: str = typer.Option("none", "--align", help="none | anchor-icp (VGGT + ICP: align the cloud to a generated anchor)."),
    points_from: Optional[str] = typer.Option(None, "--points-from", help="depth (depth × predicted cameras) | point_head (the point map). Default: the reconstruction checkpoint's recommendation (depth for VGGT-1B; rpg-tiny records its own)."),
    conf_drop: float = typer.Option(20.0, "--conf-drop", help="Drop this lowest-confidence percentile of the reconstructed points."),
    mask_refine: Optional[str] = typer.Option(None, "--mask-refine", help="Test-time use of the masks: none | cameras (refine the cameras to silhouette consistency) | carve (also drop points outside other views' masks) | hull (cameras solved from the silhouettes alone, points from the visual hull; one view: its mask inflated into a solid). Default: the reconstruction checkpoint's recommendation (rpg.mask_refine, per view count; none when absent)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    dtype: str = typer.Option("auto", "--dtype", help="auto | fp32 | bf16 | fp16: dtype of the networks' weights (norms, softmax, the ODE state and the SDF grid stay fp32). auto: fp16 on CUDA; on a CPU the checkpoint's rpg.cpu_dtype, else bf16 with native bf16 (AMX/AVX512-BF16), else fp32."),
    fmt: Optional[str] = typer.Option(None, "--format", help="glb | obj | ply | stl (default: from the output suffix)."),
    work_dir: Optional[Path] = typer.Option(None, "--work-dir", help="Stage cache folder (default: <output>.rpg/ beside the output)."),
    force: Optional[str] = typer.Option(None, "--force", help="Recompute from this stage on (a stage, or color: the colouring after extract)."),
    until: Optional[str] = typer.Option(None, "--until", help="Stop after this stage (--until extract: no colouring)."),
    hull_clip: bool = typer.Option(True, "--hull-clip/--no-hull-clip", help="Intersect the generated solid with the visual hull of the masks, where the cameras come from the masks (--mask-refine hull|cameras|carve) or the dataset (--gt-cameras, --gt-points); never with the network's own cameras."),
    keep_floaters: bool = typer.Option(False, "--keep-floaters", help="Keep small disconnected fragments."),
    max_faces: Optional[int] = typer.Option(None, "--max-faces", help="Decimate to at most this many faces."),
    color: Optional[str] = typer.Option(None, "--color", help=COLOR_HELP),
    no_color: bool = typer.Option(False, "--no-color", help=NO_COLOR_HELP),
    save_points: Optional[Path] = typer.Option(None, "--save-points", help="Also write the reconstructed point cloud (.ply)."),
    save_cameras: Optional[Path] = typer.Option(None, "--save-cameras", help="Also write the run's cameras as a transforms.json (per frame fl_x, fl_y, cx, cy, w, h in the original images' pixels)."),
    preview: Optional[Path] = typer.Option(None, "--preview", help="Write a PNG: each input view beside the coloured result from its camera, and two novel views."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object (outputs, timings, cache hits, parameters) on stdout."),
    quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress output."),
    verbose: bool = typer.Option(False, "-v", "--verbose", help="More output (and tracebacks of internal errors)."),
) -> None:
    """Turn a few unposed photos of an object into a complete mesh (segment → … → extract)."""

    def body() -> None:
        # heavy imports (torch) only when the command runs, so `rpg --help` stays instant
        from rpg_cli.cli.runner import check_output_path, execute, resolve_device, resolve_images
        from rpg_cli.pipeline import RunParams, default_workdir

        t0 = time.perf_counter()
        out_fmt = check_output_path(output, fmt)
        from rpg_cli.cli.color_flags import resolve_color

        color_mode = resolve_color(color, no_color, output, out_fmt)
        files, view_ids = resolve_images(images, views)
        cv = 0
        if cond_view is not None:
            if cond_view not in view_ids:
                from rpg_cli.errors import InputError

                raise InputError(f"--cond-view: image {cond_view} is not among the selected views {view_ids}")
            cv = view_ids.index(cond_view)
        gt_cam = None
        if gt_cameras:
            gt_cam = str(Path(files[0]).parent / "transforms.json")
            if not Path(gt_cam).is_file():
                from rpg_cli.errors import InputError

                raise InputError(f"--gt-cameras: {gt_cam} not found beside the images")
        params = RunParams(
            images=tuple(str(f) for f in files),
            view_ids=tuple(view_ids),
            cond_view=cv,
            masks_dir=str(masks) if masks else None,
            gt_cameras=gt_cam,
            steps=steps,
            inversion_steps=inversion_steps,
            order=order,
            guidance=guidance,
            seed=seed,
            candidates=candidates,
            fit_steps=fit_steps,
            octree_resolution=octree_resolution,
            init=init,
            mapping=mapping,
            c_min=c_min,
            scale=scale,
            knn=knn,
            query_tokens=query_tokens,
            diffusion=diffusion,
            weights=str(weights) if weights else None,
            recon_weights=str(recon_weights) if recon_weights else None,
            recon_kind=recon_kind,
            align=align,
            points_from=points_from,
            conf_drop_percentile=conf_drop,
            mask_refine=mask_refine,
            hull_clip=hull_clip,
            keep_floaters=keep_floaters,
            max_faces=max_faces,
            color=color_mode,
            device=resolve_device(device),
            dtype=dtype,
        ).validate()
        wd = work_dir or default_workdir(output)
        summary, _ = execute(
            params,
            wd,
            output=output,
            fmt=out_fmt,
            force=force,
            until=until,
            save_points=save_points,
            save_cameras=save_cameras,
            preview=preview,
            quiet=quiet or json_out,
            verbose=verbose,
        )
        summary["seconds_total"] = round(time.perf_counter() - t0, 3)
        if json_out:
            emit_json(summary)

    run_guarded(body, verbose=verbose)


__all__ = ["reconstruct"]
