"""Procedural CSG SDF shape world: `CATEGORIES` (every family), `make_shape(family, seed)`, splits.

`LEGACY_CATEGORIES` are the 14 categories rpg-tiny v1 was trained on; the other families live in
`families_*.py` (listed by `registry.py`). Callers always name the family explicitly.

Splits are disjoint seed ranges (the test split is never trained on):
train 0–99_999, val 100_000–100_999, test 200_000–200_999.
"""

from __future__ import annotations

from rpg_cli.corpus.registry import BUILDERS, FAMILY_GROUP, LEGACY_CATEGORIES, make_parts, make_parts_and_hints
from rpg_cli.corpus.shapes import HALF_EXTENT, Shape, build_shape, sample_mesh_surface
from rpg_cli.errors import InputError

CATEGORIES: tuple[str, ...] = tuple(BUILDERS)
SPLITS: dict[str, range] = {
    "train": range(0, 100_000),
    "val": range(100_000, 101_000),
    "test": range(200_000, 201_000),
}


def split_seeds(split: str) -> range:
    """The seed range of a split: "train", "val" or "test"."""
    if split not in SPLITS:
        raise InputError(f"split: must be one of {', '.join(SPLITS)}, got {split!r}")
    return SPLITS[split]


def split_of(seed: int) -> str | None:
    """Which split a seed belongs to, or None."""
    for name, r in SPLITS.items():
        if int(seed) in r:
            return name
    return None


def make_shape(category: str, seed: int) -> Shape:
    """The procedural object (category, seed), normalised into the canonical cube (Y-up, longest side ±0.9999)."""
    if category not in BUILDERS:
        raise InputError(f"family: unknown {category!r}; expected one of {', '.join(CATEGORIES)}")
    parts, glass = make_parts_and_hints(category, int(seed))
    return build_shape(category, int(seed), parts, glass_parts=glass)


__all__ = ["CATEGORIES", "FAMILY_GROUP", "LEGACY_CATEGORIES", "HALF_EXTENT", "make_parts", "SPLITS", "Shape", "make_shape", "sample_mesh_surface", "split_of", "split_seeds"]
