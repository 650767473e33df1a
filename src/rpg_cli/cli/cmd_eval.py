"""`rpg eval PRED GT`: Chamfer-L1 and F-score of a predicted mesh (or point cloud) against a GT mesh."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.table import Table

from rpg_cli.cli.common import emit_json, run_guarded
from rpg_cli.console import CONSOLE
from rpg_cli.errors import InputError

POINT_FORMATS = (".npy", ".npz")


def _ply_face_count(path: Path) -> int:
    """Number of faces a PLY header declares (0 when it has no face element)."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    end = head.find(b"end_header")
    for line in head[: end if end >= 0 else len(head)].decode("latin-1").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "element" and parts[1] == "face":
            return int(parts[2]) if parts[2].isdigit() else 0
    return 0


def _load_pred(path: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """(vertices [V, 3], faces [F, 3]) for a mesh, (points [N, 3], None) for a point cloud.

    .npy/.npz are point clouds; a .ply without faces is a point cloud; anything else must be a mesh.
    """
    from rpg_cli.io import load_mesh, load_point_cloud

    if not path.is_file():
        raise InputError(f"{path}: file not found")
    ext = path.suffix.lower()
    if ext in POINT_FORMATS or (ext == ".ply" and _ply_face_count(path) == 0):
        return np.asarray(load_point_cloud(path).points, dtype=np.float64), None
    return load_mesh(path)


def eval_(
    pred: Path = typer.Argument(..., help="Predicted mesh (.ply/.obj/.glb/.stl) or point cloud (.ply/.npy/.npz)."),
    gt: Path = typer.Argument(..., help="Ground-truth mesh (.ply/.obj/.glb/.stl), with faces."),
    samples: int = typer.Option(100_000, "--samples", help="Area-uniform surface samples per mesh."),
    threshold: float = typer.Option(0.1, "--threshold", help="F-score distance τ in the normalised GT frame ([-1, 1])."),
    align: bool = typer.Option(
        True, "--align/--no-align", help="Fit a similarity by scaled ICP (default) or trust PRED's frame."
    ),
    seed: int = typer.Option(0, "--seed", help="Sampling seed."),
    full_rotations: bool = typer.Option(
        False, "--full-rotations", help="Start ICP from the 24 cube rotations instead of 4 yaws about +Y."
    ),
    error_mesh: Optional[Path] = typer.Option(
        None, "--error-mesh", help="Write PRED, in the normalised GT frame, coloured by error (viridis, 0–0.1)."
    ),
    figure: Optional[Path] = typer.Option(None, "--figure", help="Render the error mesh from 4 views (.png)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    verbose: bool = typer.Option(False, "-v", "--verbose", help="Show tracebacks of internal errors."),
) -> None:
    """Chamfer-L1 and F-score of PRED against GT, both in GT's frame normalised to [-1, 1] (longest side 2).

    With alignment (default) PRED is normalised the same way, then fitted to GT by scaled ICP from 4 yaw
    starts (or --full-rotations); with --no-align PRED is taken to be in GT's frame.
    """

    def body() -> None:
        from rpg_cli.io import load_mesh
        from rpg_cli.metrics.evaluate import error_per_vertex, error_vertex_colors, error_colormap, evaluate_meshes

        if samples < 1:
            raise InputError(f"--samples: must be at least 1, got {samples}")
        if not threshold > 0:
            raise InputError(f"--threshold: must be positive, got {threshold}")
        if error_mesh is not None and error_mesh.suffix.lower() not in (".ply", ".obj", ".glb", ".npz"):
            raise InputError(f"--error-mesh: {error_mesh}: use a .ply, .obj or .glb file (.ply/.npz for a point cloud)")
        if figure is not None and figure.suffix.lower() != ".png":
            raise InputError(f"--figure: {figure}: must be a .png file")
        gt_mesh = load_mesh(gt)
        pred_shape = _load_pred(pred)
        pv, pf = pred_shape
        if figure is not None and pf is None:
            raise InputError(f"--figure: {pred} is a point cloud; the figure needs a mesh")
        if not json_out:
            CONSOLE.print(f"[bold]eval[/] {pred} vs {gt} ({samples} samples, align={'on' if align else 'off'})")
        res = evaluate_meshes(
            pred_shape,
            gt_mesh,
            samples=samples,
            threshold=threshold,
            align=align,
            seed=seed,
            yaw_starts=24 if full_rotations else 4,
            pred_name=str(pred),
            gt_name=str(gt),
        )
        if error_mesh is not None or figure is not None:
            from rpg_cli.io import PointCloud, save_mesh, save_point_cloud

            if pf is not None:
                v_n, errors, colors = error_vertex_colors(res, pv)
                if error_mesh is not None:
                    save_mesh(error_mesh, v_n, pf, vertex_colors=colors)
                if figure is not None:
                    from rpg_cli.metrics.figure import error_figure

                    error_figure(figure, v_n, pf, errors)
            else:
                if error_mesh.suffix.lower() not in (".ply", ".npz"):
                    raise InputError(f"--error-mesh: {error_mesh}: PRED is a point cloud; use .ply or .npz")
                colors = error_colormap(error_per_vertex(res.pred_points, res.gt_points))
                save_point_cloud(
                    error_mesh,
                    PointCloud(points=res.pred_points.astype(np.float32), colors=colors.astype(np.float32) / 255),
                )
        if json_out:
            emit_json(res.to_dict())
            return
        table = Table(title="rpg eval (normalised GT frame, longest side 2)")
        table.add_column("metric")
        table.add_column("value", justify="right")
        table.add_row("Chamfer-L1 ½(G→P + P→G)", f"{res.chamfer_l1:.5f}")
        table.add_row("Chamfer-L1 sum", f"{res.chamfer_l1_sum:.5f}")
        table.add_row(f"precision @ {threshold:g}", f"{res.precision:.4f}")
        table.add_row(f"recall @ {threshold:g}", f"{res.recall:.4f}")
        table.add_row(f"F-score @ {threshold:g}", f"{res.fscore:.4f}")
        table.add_row("aligned", "yes (scaled ICP)" if align else "no")
        table.add_row("scale PRED → GT frame", f"{res.scale:.5f}")
        CONSOLE.print(table)
        for out in (error_mesh, figure):
            if out is not None:
                CONSOLE.print(f"[bold green]wrote[/] {out}")

    run_guarded(body, verbose=verbose)
