"""Procedural CSG SDF shape corpus: `CATEGORIES`, `make_shape(category, seed)`, seed-range splits.

Splits are disjoint seed ranges (the test split is never trained on):
train 0–99_999, val 100_000–100_999, test 200_000–200_999.
"""

from __future__ import annotations

from rpg_cli.corpus.shapes import BUILDERS, HALF_EXTENT, Shape, build_shape, make_parts, sample_mesh_surface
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
        raise InputError(f"category: unknown {category!r}; expected one of {', '.join(CATEGORIES)}")
    return build_shape(category, int(seed), make_parts(category, int(seed)))


__all__ = ["CATEGORIES", "HALF_EXTENT", "SPLITS", "Shape", "make_shape", "sample_mesh_surface", "split_of", "split_seeds"]
