"""`rpg bench DATASET -o OUT`: configurations × objects → rows, a paper-style table and a figure grid;
`rpg bench --merge OUT1 OUT2 … -o MERGED`: combine the output folders of `--shard i/N` runs."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from rpg_cli.cli.common import emit_json, run_guarded
from rpg_cli.console import CONSOLE, progress
from rpg_cli.errors import InputError


def bench(
    paths: Optional[List[Path]] = typer.Argument(
        None, metavar="DATASET | OUT…", help="DATASET: a folder of <object>/render_cond/ (NNN.png, transforms.json, mesh.ply); "
        "with --merge: the output folders of the shard runs."
    ),
    output: Path = typer.Option(..., "-o", "--output", help="Output folder (rows.csv, rows.jsonl, table.md, grid.png, bench.json)."),
    merge: bool = typer.Option(False, "--merge", help="Merge the output folders given as arguments into -o (same table as one unsharded run)."),
    views: str = typer.Option("9,18,19,20", "--views", help="View positions, or a named set dora2/dora4/dora8/…/all (method.md §6)."),
    init: str = typer.Option("interp", "--init", help="Comma list of initialisations (one configuration each): random,inv,pad,interp."),
    mapping: str = typer.Option("linear", "--mapping", help="Comma list of confidence → α mappings (interp): linear,sigmoid,exp."),
    c_min: str = typer.Option("0.5", "--c-min", help="Comma list of c_min values of the linear mapping (interp)."),
    scale: float = typer.Option(1.0, "--scale", help="Scale s of the sigmoid / exponential mappings."),
    gt_points: bool = typer.Option(False, "--gt-points", help="Upper bound: the GT mesh's visible surface replaces CA-VGGT's points."),
    gt_cameras: bool = typer.Option(False, "--gt-cameras", help="Use each object's transforms.json cameras (paper's GT-poses row)."),
    steps: int = typer.Option(50, "--steps", help="Denoising intervals."),
    inversion_steps: Optional[int] = typer.Option(None, "--inversion-steps", help="Inversion intervals (default: --steps)."),
    order: int = typer.Option(2, "--order", help="RF-Solver Taylor order for both directions (1, 2, 3)."),
    guidance: Optional[float] = typer.Option(None, "--guidance", help="Classifier-free guidance scale of denoising (inversion uses 1). Default: the checkpoint's recommended scale, 5.0 for Hunyuan3D-2.1 (rpg-tiny records its own)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random tokens."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Samples from seeds SEED … SEED+N−1; the mesh is the one whose solid agrees best with the input silhouettes (mean IoU through the run's cameras). Default: the checkpoint's rpg.candidates (rpg-tiny: 6)."),
    fit_steps: Optional[int] = typer.Option(None, "--fit-steps", help="Gradient steps fitting the chosen sample to the input silhouettes (every mask pixel's ray must meet the solid inside the visual hull; where the solid is clipped to the hull); 0: none. Default: the checkpoint's rpg.silhouette_fit_steps (rpg-tiny: 30)."),
    octree_resolution: int = typer.Option(256, "--octree-resolution", help="Marching-cubes grid resolution."),
    knn: int = typer.Option(15, "--knn", help="Nearest points of S averaged into a query's confidence."),
    query_tokens: Optional[int] = typer.Option(None, "--query-tokens", help="Inverted tokens for pad/interp (default: half the latent tokens)."),
    diffusion: str = typer.Option("multi", "--diffusion", help="multi | single (DiT conditioning)."),
    weights: Optional[Path] = typer.Option(None, "--weights", help="Hunyuan3D-2.1 folder; default: shipped rpg-tiny."),
    recon_weights: Optional[Path] = typer.Option(None, "--recon-weights", help="VGGT-layout folder; default: shipped rpg-tiny CA-VGGT."),
    recon_kind: Optional[str] = typer.Option(None, "--recon-kind", help="ca-vggt | vggt (default: from the checkpoint config)."),
    align: str = typer.Option("none", "--align", help="none | anchor-icp (the VGGT + ICP baseline)."),
    mask_refine: Optional[str] = typer.Option(None, "--mask-refine", help="Test-time use of the masks in reconstruct: none | cameras | carve | hull (default: the reconstruction checkpoint's rpg.mask_refine, else none)."),
    hull_clip: bool = typer.Option(True, "--hull-clip/--no-hull-clip", help="Intersect the generated solid with the visual hull of the masks, where the cameras come from the masks (--mask-refine hull|cameras|carve) or the dataset (--gt-cameras, --gt-points); never with the network's own cameras."),
    keep_floaters: bool = typer.Option(False, "--keep-floaters", help="Keep small disconnected fragments."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    dtype: str = typer.Option("auto", "--dtype", help="auto | fp32 | bf16 | fp16: dtype of the networks' weights (norms, softmax, the ODE state and the SDF grid stay fp32). auto: fp16 on CUDA; on a CPU the checkpoint's rpg.cpu_dtype, else bf16 with native bf16 (AMX/AVX512-BF16), else fp32."),
    samples: int = typer.Option(100_000, "--samples", help="Area-uniform surface samples per mesh for the metrics."),
    threshold: float = typer.Option(0.1, "--threshold", help="F-score distance τ in the normalised GT frame."),
    full_rotations: bool = typer.Option(False, "--full-rotations", help="Start ICP from the 24 cube rotations instead of 4 yaws."),
    shard: Optional[str] = typer.Option(None, "--shard", help="i/N: process the i-th of N round-robin subsets of the sorted objects."),
    work_root: Optional[Path] = typer.Option(None, "--work-root", help="Stage caches, one folder per object (default: OUT/work; may be shared by shards)."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Recompute rows that failed before (default: a rerun skips them)."),
    grid_objects: int = typer.Option(32, "--grid-objects", help="Objects (first, sorted) shown in grid.png."),
    tile_size: int = typer.Option(160, "--tile-size", help="Side of one grid tile in pixels."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object (table, counts, paths) on stdout."),
    quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress output."),
    verbose: bool = typer.Option(False, "-v", "--verbose", help="Show tracebacks of internal errors."),
) -> None:
    """Benchmark configurations (e.g. the ablation --init random,inv,pad,interp) on a dataset: one run per
    (object, configuration), all configurations of an object in one work dir (shared stage cache),
    metrics against each object's mesh.ply; resumable (a rerun skips finished rows)."""

    def body() -> None:
        from rpg_cli import bench as B

        if merge:
            if not paths:
                raise InputError("--merge: give the output folders of the shard runs, e.g. rpg bench --merge OUT0 OUT1 -o MERGED")
            res = B.merge_outputs(paths, output, grid_objects=grid_objects)
            _report(res, quiet or json_out, merged=len(paths))
            if json_out:
                emit_json(res.summary())
            return
        if not paths:
            raise InputError("DATASET: missing (a folder of <object>/render_cond/)")
        if len(paths) > 1:
            raise InputError(f"DATASET: expected one folder, got {len(paths)} (to combine shard outputs use --merge)")
        if tile_size < 16:
            raise InputError(f"--tile-size: must be at least 16, got {tile_size}")
        from rpg_cli.cli.runner import resolve_device
        from rpg_cli.pipeline import RunParams

        configs = B.configurations(init, mapping, c_min)
        spec = B.BenchSpec(
            dataset=paths[0],
            out=output,
            configs=tuple(configs),
            base=RunParams(
                steps=steps,
                inversion_steps=inversion_steps,
                order=order,
                guidance=guidance if guidance is not None else _recommended(weights),
                seed=seed,
                candidates=candidates,
                fit_steps=fit_steps,
                octree_resolution=octree_resolution,
                scale=scale,
                knn=knn,
                query_tokens=query_tokens,
                diffusion=diffusion,
                weights=str(weights) if weights else None,
                recon_weights=str(recon_weights) if recon_weights else None,
                recon_kind=recon_kind,
                align=align,
                mask_refine=mask_refine,
                hull_clip=hull_clip,
                keep_floaters=keep_floaters,
                device=resolve_device(device),
                dtype=dtype,
            ),
            views=views,
            gt_points=gt_points,
            gt_cameras=gt_cameras,
            samples=samples,
            threshold=threshold,
            yaw_starts=24 if full_rotations else 4,
            shard=B.parse_shard(shard),
            work_root=work_root,
            grid_objects=grid_objects,
            tile_size=tile_size,
            retry_failed=retry_failed,
        )
        with _BenchProgress(quiet or json_out) as prog:
            res = B.run_bench(spec, on_event=prog)
        _report(res, quiet or json_out)
        if json_out:
            emit_json(res.summary())

    run_guarded(body, verbose=verbose)


class _BenchProgress:
    """One bar over the objects; its description names the current row and stage."""

    def __init__(self, quiet: bool):
        self.bar = progress(transient=False, disable=quiet)
        self.task = None
        self.current = ""

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        if self.task is not None and exc[0] is None:
            self.bar.update(self.task, completed=self.bar.tasks[self.task].total, description="bench: done")
        self.bar.__exit__(*exc)

    def __call__(self, event: str, info: dict) -> None:
        if event == "plan":
            self.task = self.bar.add_task(f"bench: {info['todo']} of {info['rows']} rows to run", total=info["objects"])
        elif self.task is None:
            return
        elif event == "object":
            self.bar.update(self.task, completed=info["index"], description=f"{info['name']}")
        elif event == "row_start":
            self.current = f"{info['object']} · {info['configuration']}"
            self.bar.update(self.task, description=self.current)
        elif event == "stage" and info["event"] == "start":
            self.bar.update(self.task, description=f"{self.current} · {info['stage']}")
        elif event == "row" and not info["skipped"] and info["row"]["status"] != "ok":
            r = info["row"]
            CONSOLE.print(f"[bold yellow]warning:[/] {r['object']} · {r['configuration']} failed: {r['error']}")


def _report(res, quiet: bool, merged: int = 0) -> None:
    if quiet:
        return
    from rich.table import Table

    title = f"rpg bench (merged {merged} folders)" if merged else "rpg bench"
    t = Table(title=title)
    for col in ("configuration", "CD ↓", "F ↑", "objects", "failed"):
        t.add_column(col, justify="left" if col == "configuration" else "right")
    for e in res.table:
        t.add_row(
            e["configuration"],
            "—" if e["chamfer_l1"] is None else f"{e['chamfer_l1']:.4f}",
            "—" if e["fscore"] is None else f"{e['fscore']:.4f}",
            str(e["count"]),
            str(e["failed"]),
        )
    CONSOLE.print(t)
    if not merged:
        CONSOLE.print(f"{res.computed} rows computed, {res.skipped} skipped (already done), {res.failed} failed")
    for name in ("table", "rows_csv", "grid"):
        CONSOLE.print(f"[bold green]✓[/] {name}: {res.paths[name]}")


__all__ = ["bench"]


def _recommended(weights) -> float | None:
    """The shape checkpoint's recommended guidance (the pipeline's default when --guidance is not given);
    None when the folder cannot be read yet — each run then resolves it (and reports a bad folder)."""
    from rpg_cli.errors import InputError
    from rpg_cli.pipeline import RunParams, recommended_guidance

    try:
        return recommended_guidance(RunParams(weights=str(weights) if weights else None))
    except InputError:
        return None
