"""The output folder as a store: file names, `rows.jsonl` read/write, the folder check and its lock."""

from __future__ import annotations

import fcntl
import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Mapping

from rpg_cli.cache import atomic_write_bytes
from rpg_cli.errors import CacheLockedError, InputError

ROWS_JSONL = "rows.jsonl"
ROWS_CSV = "rows.csv"
TABLE_MD = "table.md"
GRID_PNG = "grid.png"
MANIFEST = "bench.json"


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The rows of a `rows.jsonl` (none if the file is missing; unreadable lines skipped)."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn line cannot happen with atomic writes; tolerate hand edits
    return rows


def write_jsonl(path: Path, rows: Iterable[Mapping[str, Any]]) -> None:
    """Write `rows` one JSON object a line, atomically."""
    text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows)
    atomic_write_bytes(path, text.encode())


def check_out_folder(out: Path) -> None:
    """Create the `-o` folder if needed; InputError if it cannot be one (a file, no parent, not writable)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"-o {out}: exists and is not a folder")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise InputError(f"-o {out}: the parent folder {parent} does not exist")
    out.mkdir(exist_ok=True)
    if not os.access(out, os.W_OK | os.X_OK):
        raise InputError(f"-o {out}: is not writable")


@contextmanager
def locked(out: Path):
    """Hold `OUT/.bench.lock` (fcntl; dies with the process): one bench or merge writes a folder at a time."""
    fd = os.open(Path(out) / ".bench.lock", os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise CacheLockedError(f"-o {out}: another `rpg bench` is writing this output folder") from None
    try:
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
