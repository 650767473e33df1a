"""`rpg reconstruct`."""

from __future__ import annotations

from rpg_cli.cli.common import not_implemented


def reconstruct() -> None:
    """Not implemented yet."""
    not_implemented("reconstruct")
