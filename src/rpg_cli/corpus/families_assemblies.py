"""Shape families: assemblies (see `registry.py`). Each builder takes a `_P` and returns coloured parts."""

from __future__ import annotations

from typing import Callable

from rpg_cli.corpus.shapes import Part, _P

FAMILIES: dict[str, Callable[[_P], list[Part]]] = {}
