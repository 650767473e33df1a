"""Reports: the table (`summarize`, markdown, CSV), `BenchResult`, the output files of a run
(`write_outputs`) and of a merge of shard runs (`merge_outputs`)."""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from rpg_cli.bench.draw import grid_image, png_bytes
from rpg_cli.bench.planning import BENCH_VERSION, METRICS, PARAM_COLUMNS, Configuration
from rpg_cli.bench.store import (
    GRID_PNG, MANIFEST, ROWS_CSV, ROWS_JSONL, TABLE_MD, check_out_folder, locked, read_jsonl, write_jsonl,
)
from rpg_cli.cache import atomic_write_bytes
from rpg_cli.errors import InputError
from rpg_cli.pipeline import STAGE_NAMES


@dataclass
class BenchResult:
    """What a bench (or merge) produced: this run's rows in order, the table, the output paths."""

    rows: list[dict[str, Any]]
    table: list[dict[str, Any]]
    objects: list[str]
    paths: dict[str, str]
    computed: int = 0
    skipped: int = 0

    @property
    def failed(self) -> int:
        return sum(r["status"] != "ok" for r in self.rows)

    def summary(self) -> dict[str, Any]:
        """The `--json` object: the table's numbers, counts and paths."""
        return {
            "table": self.table,
            "objects": self.objects,
            "rows": len(self.rows),
            "computed": self.computed,
            "skipped": self.skipped,
            "failed": self.failed,
            "paths": self.paths,
        }


# -- table and outputs -------------------------------------------------------------------------------


def summarize(rows: Sequence[Mapping[str, Any]], configs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One entry per configuration (in order): mean CD-L1 and F-score over its successful rows, counts."""
    table = []
    for c in configs:
        mine = [r for r in rows if r["configuration"] == c["name"]]
        ok = [r for r in mine if r["status"] == "ok"]
        entry: dict[str, Any] = {"configuration": c["name"], "init": c["init"], "count": len(ok),
                                 "failed": len(mine) - len(ok)}
        for m in METRICS:
            entry[m] = float(np.mean([r[m] for r in ok])) if ok else None
        table.append(entry)
    return table


def table_markdown(table: Sequence[Mapping[str, Any]], configs: Sequence[Mapping[str, Any]],
                   settings: Mapping[str, Any]) -> str:
    """The paper's table layout (method.md §7): rows = configurations, mean CD ↓ / F@τ ↑, count."""
    tau = f"{settings['threshold']:g}"
    points = "GT visible points" if settings.get("gt_points") else "CA-VGGT points"
    cams = ", GT cameras" if settings.get("gt_cameras") else ""
    lines = [
        f"## rpg bench: {settings['dataset']}",
        "",
        f"views {settings['views']}; {settings['diffusion']}-view DiT; {points}{cams}; "
        f"{settings['steps']} steps (inversion {settings['inversion_steps']}), order {settings['order']}, "
        f"guidance {_fmt_guidance(settings['guidance'])}, seed {settings['seed']}; octree {settings['octree_resolution']}; "
        f"{settings['samples']} samples, scaled ICP from {settings['yaw_starts']} starts.",
        "",
        f"| configuration | CD ↓ | F@{tau} ↑ | objects | failed |",
        "|---|---|---|---|---|",
    ]
    labels = {c["name"]: Configuration(**c).label for c in configs}
    for e in table:
        cd = "—" if e["chamfer_l1"] is None else f"{e['chamfer_l1']:.4f}"
        fs = "—" if e["fscore"] is None else f"{e['fscore']:.4f}"
        lines.append(f"| {labels[e['configuration']]} | {cd} | {fs} | {e['count']} | {e['failed']} |")
    return "\n".join(lines) + "\n"


def _fmt_guidance(w) -> str:
    return "checkpoint default" if w is None else f"{w:g}"


def _csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    head = ["key", "object", "configuration", "param_hash", "status", "error", *PARAM_COLUMNS, "views",
            "gt_points", "gt_cameras", "samples", *METRICS, "cache_hits", "computed_stages", "seconds_pipeline",
            "seconds_eval"]
    head += [f"{s}_{x}" for s in STAGE_NAMES for x in ("seconds", "cached")]
    head += ["vertices", "faces", "mesh", "tile"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    for r in rows:
        prm = r.get("params", {})
        st = r.get("stages", {})
        line = [r["key"], r["object"], r["configuration"], r["param_hash"], r["status"], r.get("error") or ""]
        line += ["" if prm.get(c) is None else prm.get(c) for c in PARAM_COLUMNS]
        line += [" ".join(map(str, prm.get("views", []))), prm.get("gt_points"), prm.get("gt_cameras"),
                 prm.get("samples")]
        line += ["" if r.get(m) is None else f"{r[m]:.6f}" for m in METRICS]
        line += [r.get("cache_hits"), r.get("computed_stages"), r.get("seconds_pipeline"), r.get("seconds_eval")]
        for s in STAGE_NAMES:
            line += [st[s]["seconds"], st[s]["cached"]] if s in st else ["", ""]
        line += [r.get("vertices"), r.get("faces"), r.get("mesh") or "", r.get("tile") or ""]
        w.writerow(line)
    return buf.getvalue()


def write_outputs(
    out: Path, manifest: Mapping[str, Any], rows: Sequence[dict[str, Any]], roots: Mapping[str, Path],
    grid_objects: int = 32, tile_size: int | None = None,
) -> BenchResult:
    """Write rows.csv, table.md, grid.png and bench.json for `rows` (in order); rows.jsonl of a plain run
    is the resume store and is kept, a merge writes its rows there. `roots[key]` is the output folder a
    row's relative `mesh`/`tile` paths refer to."""
    out = Path(out)
    configs = manifest["configurations"]
    table = summarize(rows, configs)
    atomic_write_bytes(out / ROWS_CSV, _csv_text(rows).encode())
    atomic_write_bytes(out / TABLE_MD, table_markdown(table, configs, manifest["settings"]).encode())
    objects = list(manifest["objects"])
    shown = objects[: max(int(grid_objects), 0)]
    tiles: dict[tuple[str, str], Path | None] = {}
    for r in rows:
        tiles[(r["object"], r["configuration"])] = (Path(roots[r["key"]]) / r["tile"]) if r.get("tile") else None
    size = tile_size or _tile_size(tiles.values()) or 160
    atomic_write_bytes(out / GRID_PNG, png_bytes(grid_image(shown, [c["name"] for c in configs], tiles, size)))
    paths = {
        "rows_jsonl": str(out / ROWS_JSONL),
        "rows_csv": str(out / ROWS_CSV),
        "table": str(out / TABLE_MD),
        "grid": str(out / GRID_PNG),
        "manifest": str(out / MANIFEST),
    }
    full = {**manifest, "table": table}
    atomic_write_bytes(out / MANIFEST, (json.dumps(full, sort_keys=True, indent=1) + "\n").encode())
    return BenchResult(rows=list(rows), table=table, objects=objects, paths=paths)


def _tile_size(paths: Iterable[Path | None]) -> int | None:
    from PIL import Image

    for p in paths:
        if p is not None and Path(p).is_file():
            with Image.open(p) as im:
                return int(im.size[0])
    return None


# -- merge -------------------------------------------------------------------------------------------


def merge_outputs(shards: Sequence[str | Path], out: str | Path, grid_objects: int = 32) -> BenchResult:
    """Combine the output folders of `--shard i/N` runs of one benchmark into `out`: the same rows
    (in the unsharded order: objects sorted, configurations in order), table and grid."""
    if not shards:
        raise InputError("--merge: give the output folders of the shard runs")
    out = Path(out)
    manifests = []
    for s in shards:
        m = Path(s) / MANIFEST
        if not m.is_file():
            raise InputError(f"--merge: {s}: no {MANIFEST} (not an `rpg bench` output folder, or unfinished)")
        try:
            manifests.append(json.loads(m.read_text()))
        except json.JSONDecodeError:
            raise InputError(f"--merge: {m}: unreadable") from None
    first = manifests[0]
    for s, m in zip(shards[1:], manifests[1:]):
        for part in ("settings", "configurations"):
            if m.get(part) != first.get(part):
                raise InputError(f"--merge: {s} was run with different {part} than {shards[0]}")
    if out.resolve() in {Path(s).resolve() for s in shards}:
        raise InputError(f"-o {out}: must differ from the merged folders")
    check_out_folder(out)
    with locked(out):
        return _merge(shards, manifests, out, grid_objects)


def _merge(shards: Sequence[str | Path], manifests: list[dict[str, Any]], out: Path, grid_objects: int) -> BenchResult:
    first = manifests[0]
    by_key: dict[str, dict[str, Any]] = {}
    roots: dict[str, Path] = {}
    objects: set[str] = set()
    for s, m in zip(shards, manifests):
        stored = {r["key"]: r for r in read_jsonl(Path(s) / ROWS_JSONL) if "key" in r}
        objects.update(m["objects"])
        for k in m["keys"]:
            if k not in stored:
                raise InputError(f"--merge: {s}: row {k} is listed in {MANIFEST} but missing from {ROWS_JSONL}")
            if k not in by_key:
                by_key[k] = dict(stored[k])
                roots[k] = Path(s)
    order = {c["name"]: i for i, c in enumerate(first["configurations"])}
    rows = sorted(by_key.values(), key=lambda r: (r["object"], order.get(r["configuration"], len(order))))
    seen: dict[tuple[str, str], str] = {}
    for r in rows:
        prev = seen.setdefault((r["object"], r["configuration"]), r["key"])
        if prev != r["key"]:
            raise InputError(f"--merge: {r['object']}/{r['configuration']} was run with different parameters "
                             f"in two shards ({prev} vs {r['key']})")
    # relative mesh/tile paths now refer to `out`
    for r in rows:
        for col in ("mesh", "tile", "error_tile"):
            if r.get(col):
                r[col] = os.path.relpath(roots[r["key"]] / r[col], out)
    write_jsonl(out / ROWS_JSONL, rows)
    manifest = {
        "version": BENCH_VERSION,
        "settings": first["settings"],
        "configurations": first["configurations"],
        "objects": sorted(objects),
        "shard": [0, 1],
        "keys": [r["key"] for r in rows],
        "merged_from": [str(s) for s in shards],
    }
    return write_outputs(out, manifest, rows, {r["key"]: out for r in rows}, grid_objects=grid_objects)
