"""`rpg status WORK_DIR`: each stage of the last recorded run as done / stale / missing."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from rpg_cli.cache import WorkDir
from rpg_cli.cli.common import emit_json, run_guarded
from rpg_cli.console import CONSOLE
from rpg_cli.errors import InputError


def status(
    work_dir: Path = typer.Argument(..., help="A run's work directory (e.g. out.rpg/)."),
    prune: bool = typer.Option(False, "--prune", help="Remove artifacts that no recorded run uses."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """List each stage of the last run in WORK_DIR as done / stale / missing, with key and timing."""

    def body() -> None:
        if not work_dir.is_dir():
            raise InputError(f"{work_dir}: no such work directory")
        wd = WorkDir(work_dir, warn=lambda m: CONSOLE.print(f"[bold yellow]warning:[/] {m}"))
        rows = wd.status()
        removed = []
        if prune:
            with wd:
                removed = [p.name for p in wd.prune()]
        if json_out:
            emit_json({"work_dir": str(work_dir), "stages": rows, "pruned": removed})
            return
        table = Table(title=f"rpg status {work_dir}")
        for col in ("stage", "state", "key", "seconds", "cached"):
            table.add_column(col)
        colours = {"done": "green", "stale": "yellow", "missing": "red"}
        for r in rows:
            sec = "" if r["seconds"] is None else f"{r['seconds']:.2f}"
            table.add_row(r["stage"], f"[{colours[r['state']]}]{r['state']}[/]", r["key"], sec, str(r["cached"]))
        CONSOLE.print(table)
        if prune:
            CONSOLE.print(f"pruned {len(removed)} artifact(s)")

    run_guarded(body)
