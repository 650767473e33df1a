"""`rpg bench`: configurations × objects of a `render_cond/` dataset → rows, a paper-style table, a figure grid.

Dataset layout (as written by `rpg render`): `DATASET/<object>/render_cond/` holding `NNN.png`,
`transforms.json` and `mesh.ply` (the GT mesh, Y-up in [-0.5, 0.5]).

A *configuration* is one (init, mapping, c_min) combination of the `--init`, `--mapping`, `--c-min` comma
lists (method.md §3, "The four initialisations"); combinations that cannot differ are merged (mapping
and c_min only act on `interp`, c_min only on the linear mapping). One *row* is one (object,
configuration) run: the pipeline in the object's work dir `WORK/<object>/` (shared by all configurations
of that object, so the content-addressed stage cache shares segment/reconstruct and the inversions:
the four ablation rows cost one reconstruction and two inversions — T tokens for `inv`, T/2 for `pad`
and `interp`), then `evaluate_meshes` of the generated mesh (canonical cube [-1, 1], Y-up) against the
GT mesh (same frame at half size; default protocol: scaled ICP from 4 yaw starts).

Rows are keyed by `<object>/<configuration>/<param_hash>`: the hash covers every parameter that changes
the row (run parameters, view files, weights identities, the GT mesh's digest, the evaluation settings)
but not the device or paths. Files in the output folder (all written atomically):

- `rows.jsonl`  every finished row, one JSON object a line (the resume store: a rerun skips its keys)
- `rows.csv`    the rows of this run, flat (one column per metric, per-stage seconds / cached flags)
- `table.md`    rows = configurations; mean CD ↓ / F@τ ↑ over the objects, counts
- `grid.png`    renders of the meshes in their vertex colours (`--color views`, the default), objects ×
                configurations (tiles under `tiles/`; the error-coloured render of each beside it, `.error.png`)
- `bench.json`  the manifest: settings, configurations, objects, row keys, the table (read by merge)
- `meshes/<object>/<configuration>.<param_hash>.ply`  the generated meshes (canonical cube, vertex colours)

`merge_outputs` combines the output folders of `--shard i/N` runs into the same files (and the same
`table.md`) as one unsharded run. No function here prints: progress goes through `on_event`.

Modules (imports go one way: `planning`, `store`, `draw` ← `report` ← `run`):

- `planning`  configurations, objects and shards, `BenchSpec`, `plan()` (row keys, parameter hashes)
- `store`     the output folder: file names, `rows.jsonl` read/write, the `-o` check and its lock
- `draw`      mesh tiles and the figure grid, PNG bytes
- `report`    `summarize`, `table.md` / `rows.csv`, `BenchResult`, `write_outputs`, `merge_outputs`
- `run`       `run_bench`: reconstructions first, then each missing row (pipeline, evaluation, mesh + tiles)
"""

from __future__ import annotations

# `run_pipeline` and `_Models` are looked up in `rpg_cli.bench.run`: patch them there (not re-exported)
from rpg_cli.bench.draw import TILE_ELEVATION_DEG, TILE_YAW_DEG, grid_image, render_tile
from rpg_cli.bench.planning import (
    BENCH_VERSION,
    INIT_LABELS,
    METRICS,
    PARAM_COLUMNS,
    BenchSpec,
    Configuration,
    PlannedRow,
    configurations,
    discover_objects,
    param_hash,
    parse_list,
    parse_shard,
    plan,
    row_key,
    shard_objects,
)
from rpg_cli.bench.report import BenchResult, merge_outputs, summarize, table_markdown, write_outputs
from rpg_cli.bench.run import Event, run_bench
from rpg_cli.bench.store import GRID_PNG, MANIFEST, ROWS_CSV, ROWS_JSONL, TABLE_MD
from rpg_cli.errors import InputError

__all__ = [
    "BENCH_VERSION",
    "BenchResult",
    "BenchSpec",
    "Configuration",
    "configurations",
    "discover_objects",
    "grid_image",
    "merge_outputs",
    "param_hash",
    "parse_list",
    "parse_shard",
    "plan",
    "render_tile",
    "row_key",
    "run_bench",
    "shard_objects",
    "summarize",
    "table_markdown",
]
