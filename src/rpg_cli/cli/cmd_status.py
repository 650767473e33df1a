"""`rpg status`."""

from __future__ import annotations

from rpg_cli.cli.common import not_implemented


def status() -> None:
    """Not implemented yet."""
    not_implemented("status")
