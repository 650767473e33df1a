"""`rpg bench`."""

from __future__ import annotations

from rpg_cli.cli.common import not_implemented


def bench() -> None:
    """Not implemented yet."""
    not_implemented("bench")
