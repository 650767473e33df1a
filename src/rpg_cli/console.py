"""The one console and progress style of rpg (STYLE: nerfstudio rich_utils).

Everything human-readable goes to stderr, so `--json` output on stdout stays one clean object.
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

CONSOLE = Console(stderr=True, highlight=False, emoji=False)  # "corpus:chair:1" is text, not an emoji code


def progress(transient: bool = True, disable: bool = False) -> Progress:
    """A rich progress bar on stderr with the project's columns."""
    return Progress(
        SpinnerColumn(),
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        console=CONSOLE,
        transient=transient,
        disable=disable,
    )
