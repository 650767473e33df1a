"""`rpg` entry point: one typer app, one module per subcommand (`cli/cmd_<name>.py`)."""

from __future__ import annotations

from typing import Optional

import typer

from rpg_cli import __version__
from rpg_cli.cli import cmd_bench, cmd_eval, cmd_info, cmd_invert, cmd_reconstruct, cmd_render, cmd_status

app = typer.Typer(
    name="rpg",
    help="ReconPlusGen: a few unposed photos of an object → a complete 3D mesh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"rpg {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(
        None, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """ReconPlusGen: a few unposed photos of an object → a complete 3D mesh."""


app.command("reconstruct", no_args_is_help=True)(cmd_reconstruct.reconstruct)
app.command("invert", no_args_is_help=True)(cmd_invert.invert)
app.command("eval", no_args_is_help=True)(cmd_eval.eval_)
app.command("bench", no_args_is_help=True)(cmd_bench.bench)
app.command("render", no_args_is_help=True)(cmd_render.render)
app.command("status", no_args_is_help=True)(cmd_status.status)
app.command("info")(cmd_info.info)


def main() -> None:
    """Console-script entry point. Usage errors from click exit with 2 as well."""
    from rpg_cli.cli.common import install_sigint_handler

    install_sigint_handler()
    try:
        app()
    finally:  # the work is done: a SIGINT during interpreter shutdown must not turn exit 0 into death by signal
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
