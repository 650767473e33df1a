"""`rpg info`."""

from __future__ import annotations

from rpg_cli.cli.common import not_implemented


def info() -> None:
    """Not implemented yet."""
    not_implemented("info")
