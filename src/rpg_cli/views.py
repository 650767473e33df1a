"""View selection: `--views 9,18,19,20` or named DoraBench sets `dora2`, `dora4`, … (method.md §6)."""

from __future__ import annotations

import re

from rpg_cli.errors import InputError

#: The paper's DoraBench view order; `doraK` takes its first K indices that exist.
DORA_ORDER = (9, 18, 19, 20, 22, 23, 24, 25, 30, 31, 34, 35, 36, 37, 38, 39, 0, 1, 2, 3, 4, 5, 6, 7)


def dora_views(k: int, n_frames: int) -> list[int]:
    """The named set `dora<k>` on a dataset of `n_frames` frames: the DoraBench order's indices that
    exist, then the remaining frames in ascending order, until there are k (dora8 on 24 frames =
    9, 18, 19, 20, 22, 23, 0, 1)."""
    if k < 1:
        raise InputError(f"--views: dora{k} needs at least one view")
    if k > n_frames:
        raise InputError(f"--views: dora{k} needs {k} images but only {n_frames} were found")
    order = [i for i in DORA_ORDER if i < n_frames]
    order += [i for i in range(n_frames) if i not in order]
    return order[:k]


def parse_views(spec: str | None, n_frames: int) -> list[int]:
    """Resolve a `--views` value to 0-based positions in the sorted image list, in the given order.

    None → `dora4` when there are at least 21 images, else all images.
    """
    if spec is None or spec.strip() == "":
        return dora_views(4, n_frames) if n_frames >= 21 else list(range(n_frames))
    s = spec.strip().lower()
    if s == "all":
        return list(range(n_frames))
    m = re.fullmatch(r"dora(\d+)", s)
    if m:
        return dora_views(int(m.group(1)), n_frames)
    try:
        views = [int(v) for v in s.split(",") if v.strip() != ""]
    except ValueError:
        raise InputError(f"--views: expected comma-separated indices or doraK, got {spec!r}") from None
    if not views:
        raise InputError(f"--views: no view given in {spec!r}")
    bad = [v for v in views if not 0 <= v < n_frames]
    if bad:
        raise InputError(f"--views: index {bad[0]} is out of range; the folder has {n_frames} images (0..{n_frames - 1})")
    dup = sorted({v for v in views if views.count(v) > 1})
    if dup:
        raise InputError(f"--views: view {dup[0]} is listed twice")
    return views
