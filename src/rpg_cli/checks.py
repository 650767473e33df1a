"""One shared shape check, so no function hand-writes its own (STYLE: point-cloud-utils)."""

from __future__ import annotations

from typing import Any

from rpg_cli.errors import InputError


def check_shape(x: Any, spec: str, name: str) -> None:
    """Raise `InputError` unless `x.shape` matches `spec`.

    `spec` is written like the docstrings, e.g. ``"[N, 3]"`` or ``"[B, T, C]"``: integers must match
    exactly, names match any size (the same name twice must be the same size), ``...`` matches any
    number of leading dimensions.
    """
    shape = tuple(int(s) for s in getattr(x, "shape", ()))
    dims = [d.strip() for d in spec.strip().strip("[]").split(",") if d.strip()]
    ellipsis = bool(dims) and dims[0] == "..."
    if ellipsis:
        dims = dims[1:]
        ok = len(shape) >= len(dims)
        tail = shape[len(shape) - len(dims):] if ok else shape
    else:
        ok = len(shape) == len(dims)
        tail = shape
    bound: dict[str, int] = {}
    if ok:
        for d, s in zip(dims, tail):
            if d.lstrip("-").isdigit():
                ok = int(d) == s
            elif d in bound:
                ok = bound[d] == s
            else:
                bound[d] = s
            if not ok:
                break
    if not ok:
        raise InputError(f"{name} must have shape {spec}, got {list(shape)}")
