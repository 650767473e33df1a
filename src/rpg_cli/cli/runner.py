"""Running the pipeline for a command: inputs resolved, progress shown, outputs written, summary made."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from rich.table import Table

from rpg_cli.console import CONSOLE, progress
from rpg_cli.errors import InputError
from rpg_cli.pipeline import RunParams, RunResult, run_pipeline
from rpg_cli.views import parse_views

FORMATS = ("glb", "obj", "ply", "stl")


def resolve_device(device: str) -> str:
    """auto → cuda when available, else cpu; cuda without a GPU is a clear error."""
    import torch

    if device not in ("auto", "cpu", "cuda"):
        raise InputError(f"--device: must be auto, cpu or cuda, got {device!r}")
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA GPU is available on this machine (use --device cpu)")
    return device


def check_output_path(output: Path, fmt: str | None) -> str:
    """The output format, after checking the output folder exists and is writable."""
    suffix = output.suffix.lower().lstrip(".")
    out_fmt = (fmt or suffix or "glb").lower()
    if out_fmt not in FORMATS:
        raise InputError(f"{output}: unknown mesh format {out_fmt!r}; use one of {', '.join(FORMATS)}")
    parent = output.resolve().parent
    if not parent.is_dir():
        raise InputError(f"{output}: the output folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{output}: the output folder {parent} is not writable")
    if output.is_dir():
        raise InputError(f"{output}: is a directory, expected a mesh file path")
    return out_fmt


def resolve_images(images: Sequence[Path], views: str | None) -> tuple[list[Path], list[int]]:
    """Image files in view order and their positions in the sorted image list."""
    from rpg_cli.io.images import list_images

    if len(images) == 1:
        all_files = list_images(images[0])
    else:
        for p in images:
            if not Path(p).exists():
                raise InputError(f"{p}: no such file")
        all_files = list_images(list(images))
    ids = parse_views(views, len(all_files))
    return [all_files[i] for i in ids], ids


class _Progress:
    """Rich progress: one bar per stage, its wall time when done."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar = progress(transient=False, disable=quiet)
        self.tasks: dict[str, Any] = {}

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        self.bar.__exit__(*exc)

    def __call__(self, stage: str, event: str, info: dict) -> None:
        if event == "start":
            self.tasks[stage] = self.bar.add_task(stage, total=None)
        elif event == "progress" and stage in self.tasks:
            self.bar.update(self.tasks[stage], completed=info["completed"], total=info["total"])
        elif event == "done":
            label = f"{stage} [dim](cached)[/]" if info["cached"] else stage
            if stage not in self.tasks:
                self.tasks[stage] = self.bar.add_task(label, total=1, completed=1)
            t = self.tasks[stage]
            total = self.bar.tasks[t].total or 1
            self.bar.update(t, description=f"{label} {info['seconds']:.2f}s", total=total, completed=total)


def summary_table(result: RunResult) -> Table:
    table = Table(title="rpg run")
    for col in ("stage", "computed/cached", "seconds", "network evals", "key"):
        table.add_column(col, justify="right" if col in ("seconds", "network evals") else "left")
    for r in result.records:
        table.add_row(r.stage, "cached" if r.cached else "computed", f"{r.seconds:.2f}", str(r.nfe), r.key[:12])
    for r in result.output_records:  # output steps after the stages (colour)
        table.add_row(r.stage, "cached" if r.cached else "computed", f"{r.seconds:.2f}", str(r.nfe), r.key[:12])
    table.add_row("total", "", f"{result.total_seconds:.2f}", str(sum(r.nfe for r in result.records)), "")
    return table


def execute(
    params: RunParams,
    workdir: Path,
    *,
    output: Path | None,
    fmt: str = "glb",
    force: str | None = None,
    until: str | None = None,
    save_points: Path | None = None,
    save_cameras: Path | None = None,
    preview: Path | None = None,
    quiet: bool = False,
    verbose: bool = False,
    stages: list[str] | None = None,
) -> tuple[dict[str, Any], RunResult]:
    """Run the pipeline with progress, write the requested outputs; returns the `--json` summary and
    the run's result (records + artifacts)."""
    for extra in (save_points, save_cameras, preview):
        if extra is not None:
            check_output_path(extra.with_suffix(".glb"), None)

    def warn(msg: str) -> None:
        CONSOLE.print(f"[bold yellow]warning:[/] {' '.join(str(msg).split())}", soft_wrap=True)

    with _Progress(quiet) as prog:
        result = run_pipeline(params, workdir, force=force, until=until, stages=stages, on_event=prog, warn=warn)
    params = result.params or params  # as run, with the checkpoints' recommendations filled in
    outputs: dict[str, str] = {}
    arts = result.artifacts
    if output is not None and "extract" in arts:
        from rpg_cli.cache import atomic_write_bytes, remove_dead_temporaries
        from rpg_cli.io.mesh import mesh_bytes
        from rpg_cli.stages.color import vertex_colors

        v = np.asarray(arts["extract"]["vertices"], np.float32)
        f = np.asarray(arts["extract"]["faces"], np.int64)
        remove_dead_temporaries(output)  # a killed earlier run's half-written mesh
        try:
            atomic_write_bytes(output, mesh_bytes(v, f, fmt, vertex_colors(arts.get("color"), len(v))))
        except OSError as e:
            raise InputError(f"{output}: cannot write the mesh ({e.strerror or e}); the work directory keeps every stage") from None
        outputs["mesh"] = str(output)
    if save_points is not None and "reconstruct" in arts:
        from rpg_cli.io.pointcloud import PointCloud, save_point_cloud

        rec = arts["reconstruct"]
        save_point_cloud(
            save_points,
            PointCloud(points=rec["points"], normals=rec["normals"], confidence=rec["conf"], colors=rec["colors"] if "colors" in rec else None),
        )
        outputs["points"] = str(save_points)
    if save_cameras is not None and "reconstruct" in arts:
        from rpg_cli.stages.reconstruct import write_cameras_json

        write_cameras_json(save_cameras, arts["reconstruct"], params, arts.get("segment"))
        outputs["cameras"] = str(save_cameras)
    if preview is not None and "extract" in arts:
        from rpg_cli.render.preview import write_preview

        write_preview(preview, arts, params)
        outputs["preview"] = str(preview)
    from rpg_cli.cli.color_flags import color_summary, color_table

    color = color_summary(result)
    for note in (color or {}).get("notes", []):
        warn(f"colour: {note}")
    chosen = candidate_summary(result)
    fit = fit_summary(result)
    if not quiet:
        CONSOLE.print(summary_table(result))
        if chosen is not None:
            ious = " / ".join(f"{x:.2f}" for x in chosen["ious"])
            CONSOLE.print(f"sample: seed {chosen['seed']} of {len(chosen['ious'])} candidates "
                          f"(mean silhouette IoU {ious})")
        if fit is not None and "covered_first" in fit:
            CONSOLE.print(f"silhouette fit: {fit['steps']} steps, mask rays meeting the solid "
                          f"{fit['covered_first']:.0%} -> {fit['covered_last']:.0%}")
        if color_table(color) is not None:
            CONSOLE.print(color_table(color))
        for name, path in outputs.items():
            CONSOLE.print(f"[bold green]✓[/] {name}: {path}")
    summary = {
        "outputs": outputs,
        "work_dir": str(workdir),
        "stages": [
            {"stage": r.stage, "cached": r.cached, "seconds": round(r.seconds, 4), "nfe": r.nfe, "key": r.key[:12]}
            for r in result.records
        ],
        "cache_hits": sum(r.cached for r in result.records),
        "color": color,
        "candidates": chosen,
        "silhouette_fit": fit,
        "params": {k: v for k, v in _record(params).items() if k != "device"},
        "device": params.device,
        "dtypes": dict(result.dtypes),
    }
    return summary, result


def candidate_summary(result) -> dict[str, Any] | None:
    """`--candidates`: which sample extract kept (its index and seed) and every candidate's mean silhouette IoU;
    None for a single sample."""
    ext = result.artifacts.get("extract")
    meta = ext.header.get("meta", {}) if ext is not None else {}
    if "candidate_iou" not in meta:
        return None
    return {"index": meta["candidate"], "seed": meta["candidate_seed"], "ious": meta["candidate_iou"]}


def fit_summary(result) -> dict[str, Any] | None:
    """`--fit-steps`: the silhouette fit's report (steps, rays, the fraction of a step's mask rays that meet the
    solid at the first and the last step, the latents' RMS change); None where no fit ran."""
    ext = result.artifacts.get("extract")
    meta = ext.header.get("meta", {}) if ext is not None else {}
    return meta.get("silhouette_fit")


def _record(params: RunParams) -> dict[str, Any]:
    from dataclasses import asdict

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(params).items()}
