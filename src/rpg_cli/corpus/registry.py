"""Every shape family by name, and `make_parts(family, seed)`.

The 14 legacy categories come first (their names, order and shapes are frozen); the new families
follow, grouped by module. A family's shapes depend only on (family, seed), so adding a family
never changes an existing shape.
"""

from __future__ import annotations

import random
from typing import Callable

from rpg_cli.corpus import families_assemblies, families_organic, families_solids, families_sweeps, families_thin
from rpg_cli.corpus.shapes import BUILDERS as LEGACY_BUILDERS
from rpg_cli.corpus.shapes import LEGACY_CATEGORIES, Part, _P

FAMILY_GROUPS: dict[str, dict[str, Callable[[_P], list[Part]]]] = {
    "legacy": LEGACY_BUILDERS,
    "solids": families_solids.FAMILIES,
    "thin": families_thin.FAMILIES,
    "sweeps": families_sweeps.FAMILIES,
    "organic": families_organic.FAMILIES,
    "assemblies": families_assemblies.FAMILIES,
}

BUILDERS: dict[str, Callable[[_P], list[Part]]] = {}
for _group in FAMILY_GROUPS.values():
    for _name, _fn in _group.items():
        if _name in BUILDERS:
            raise RuntimeError(f"shape family {_name!r} defined twice")
        BUILDERS[_name] = _fn

FAMILY_GROUP: dict[str, str] = {name: g for g, fams in FAMILY_GROUPS.items() for name in fams}


def make_parts_and_hints(family: str, seed: int) -> tuple[list[Part], tuple[int, ...]]:
    """The raw coloured parts of (family, seed) and the indices of its glass-like parts; deterministic."""
    rng = random.Random(f"rpg-corpus:{family}:{int(seed)}")
    P = _P(rng)
    parts = BUILDERS[family](P)
    return parts, tuple(P.glass)


def make_parts(family: str, seed: int) -> list[Part]:
    """The raw coloured parts of (family, seed), deterministic."""
    return make_parts_and_hints(family, seed)[0]


__all__ = ["BUILDERS", "FAMILY_GROUP", "FAMILY_GROUPS", "LEGACY_CATEGORIES", "make_parts", "make_parts_and_hints"]
