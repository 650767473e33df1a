"""`rpg render`."""

from __future__ import annotations

from rpg_cli.cli.common import not_implemented


def render() -> None:
    """Not implemented yet."""
    not_implemented("render")
