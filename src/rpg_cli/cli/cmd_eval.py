"""`rpg eval`."""

from __future__ import annotations

from rpg_cli.cli.common import not_implemented


def eval_() -> None:
    """Not implemented yet."""
    not_implemented("eval")
