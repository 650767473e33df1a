"""`rpg invert`."""

from __future__ import annotations

from rpg_cli.cli.common import not_implemented


def invert() -> None:
    """Not implemented yet."""
    not_implemented("invert")
