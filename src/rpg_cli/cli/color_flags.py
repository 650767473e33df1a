"""`--color` / `--no-color` for the commands that write meshes, and the colouring's report
(the summary table's per-view quality rows and the `--json` "color" object)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from rich.table import Table

from rpg_cli.errors import InputError

COLOR_HELP = ("Vertex colours: views (the input views through the run's cameras; default) | points (the "
              "nearest reconstructed points) | none.")
NO_COLOR_HELP = "Write the mesh without colour (= --color none)."


def console_warn(msg: str) -> None:
    from rpg_cli.console import CONSOLE

    CONSOLE.print(f"[bold yellow]warning:[/] {' '.join(str(msg).split())}", soft_wrap=True)


def resolve_color(color: str | None, no_color: bool, output: Path | None, fmt: str | None,
                  warn: Callable[[str], None] = console_warn) -> str:
    """The colour mode a run uses. An unknown mode, `--no-color` with another `--color`, or an explicit
    views/points for an STL output (which holds no colour) is bad input; the default mode with STL
    warns once and colours nothing."""
    from rpg_cli.pipeline import COLOR_MODES

    if color is not None and color not in COLOR_MODES:
        raise InputError(f"--color: unknown mode {color!r}; choose one of {', '.join(COLOR_MODES)}")
    if no_color and color not in (None, "none"):
        raise InputError(f"--no-color: contradicts --color {color}")
    mode = "none" if no_color else (color or "views")
    if output is not None and fmt == "stl" and mode != "none":
        if color is not None:
            raise InputError(f"--color {color}: {output} is STL, which holds no colours; write .glb, .ply or .obj, "
                             "or pass --no-color")
        warn(f"{output}: STL holds no colours; the mesh is written without them (write .glb, .ply or .obj for colour)")
        mode = "none"
    return mode


def color_summary(result) -> dict[str, Any] | None:
    """The `--json` "color" object of a run (None when the colouring step did not run)."""
    rec = next((r for r in result.output_records if r.stage == "color"), None)
    art = result.artifacts.get("color")
    if rec is None or art is None:
        return None
    meta = art.header.get("meta", {})
    return {
        "mode": meta.get("mode"),
        "used": meta.get("used"),
        "cached": rec.cached,
        "seconds": round(rec.seconds, 4),
        "key": rec.key[:12],
        "seen_fraction": meta.get("seen_fraction"),
        "views": meta.get("views", []),
        "notes": meta.get("notes", []),
    }


def color_table(summary: dict[str, Any] | None) -> Table | None:
    """Per input view: the silhouette IoU of the mesh from its camera (before → after the camera
    correction), the view's weight, whether it coloured the mesh."""
    if not summary or not summary["views"]:
        return None
    t = Table(title=f"colour: {summary['used']} (mesh seen by the views: {100 * (summary['seen_fraction'] or 0):.0f}%)")
    for col in ("view", "image", "silhouette IoU", "weight", "used"):
        t.add_column(col, justify="left" if col in ("image", "used") else "right")
    for v in summary["views"]:
        t.add_row(str(v["view"]), v["image"], f"{v['iou_raw']:.2f} → {v['iou']:.2f}", f"{v['weight']:.2f}",
                  "yes" if v["used"] else "[yellow]dropped[/]")
    return t
