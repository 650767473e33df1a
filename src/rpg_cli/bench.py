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
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import io
import json
import math
import os
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from rpg_cli.cache import atomic_write_bytes, file_digest
from rpg_cli.errors import CacheLockedError, InputError
from rpg_cli.pipeline import INITS, MAPPINGS, STAGE_NAMES, RunParams, run_pipeline

BENCH_VERSION = 1
"""Part of every row's parameter hash: a change of the evaluation code never reuses old rows."""

ROWS_JSONL = "rows.jsonl"
ROWS_CSV = "rows.csv"
TABLE_MD = "table.md"
GRID_PNG = "grid.png"
MANIFEST = "bench.json"

METRICS = ("chamfer_l1", "chamfer_l1_sum", "precision", "recall", "fscore")

#: How the paper's ablation table (method.md §7, Tab. 3) names the four initialisations.
INIT_LABELS = {
    "random": "random noise",
    "inv": "+ noise inversion",
    "pad": "+ Noise-Pad",
    "interp": "+ interpolation",
}

#: Run parameters that belong to a row's record (its "parameters" columns), in CSV order.
PARAM_COLUMNS = (
    "init", "mapping", "c_min", "scale", "steps", "inversion_steps", "order", "guidance", "seed",
    "octree_resolution", "knn", "query_tokens", "diffusion", "recon_kind", "align",
)

Event = Callable[[str, Mapping[str, Any]], None]


# -- configurations ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Configuration:
    """One column of the grid / row of the table: the noise initialisation and its α mapping."""

    name: str
    init: str
    mapping: str = "linear"
    c_min: float = 0.5

    @property
    def label(self) -> str:
        """The table's row label, e.g. `+ Noise-Pad (pad)`."""
        base = INIT_LABELS.get(self.init, self.init)
        return f"{base} (`{self.name}`)"


def parse_list(value: str, flag: str) -> list[str]:
    """`"a, b,a"` → `["a", "b"]` (stripped, duplicates dropped, order kept); empty → InputError."""
    items: list[str] = []
    for part in str(value).split(","):
        part = part.strip()
        if part and part not in items:
            items.append(part)
    if not items:
        raise InputError(f"{flag}: expected a comma-separated list, got {value!r}")
    return items


def configurations(inits: str, mappings: str = "linear", c_mins: str = "0.5") -> list[Configuration]:
    """The configurations of `--init`, `--mapping` and `--c-min` comma lists, in the given orders.

    Names: the init, plus `-<mapping>` when several mappings are given and `-c<c_min>` when several
    c_min values are given (interp only, since only interp uses α; c_min only for the linear mapping).
    """
    init_list = [i.lower() for i in parse_list(inits, "--init")]
    map_list = [m.lower() for m in parse_list(mappings, "--mapping")]
    for i in init_list:
        if i not in INITS:
            raise InputError(f"--init: unknown initialisation {i!r}; choose from {', '.join(INITS)}")
    for m in map_list:
        if m not in MAPPINGS:
            raise InputError(f"--mapping: unknown mapping {m!r}; choose from {', '.join(MAPPINGS)}")
    cm_list: list[float] = []
    for c in parse_list(c_mins, "--c-min"):
        try:
            v = float(c)
        except ValueError:
            raise InputError(f"--c-min: expected numbers, got {c!r}") from None
        if not 0.0 <= v <= 1.0:
            raise InputError(f"--c-min: must be in [0, 1], got {c}")
        if v not in cm_list:
            cm_list.append(v)
    out: list[Configuration] = []
    for init in init_list:
        if init != "interp":
            out.append(Configuration(name=init, init=init, mapping=map_list[0], c_min=cm_list[0]))
            continue
        for m in map_list:
            for c in cm_list if m == "linear" else cm_list[:1]:
                name = init
                if len(map_list) > 1:
                    name += f"-{m}"
                if len(cm_list) > 1 and m == "linear":
                    name += f"-c{c:g}"
                out.append(Configuration(name=name, init=init, mapping=m, c_min=c))
    return out


# -- objects and shards ------------------------------------------------------------------------------


def parse_shard(spec: str | None) -> tuple[int, int]:
    """`"i/N"` → (i, N) with 0 ≤ i < N; None → (0, 1)."""
    if spec is None or str(spec).strip() == "":
        return 0, 1
    parts = str(spec).strip().split("/")
    try:
        i, n = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"--shard: expected i/N (e.g. 0/4), got {spec!r}") from None
    if n < 1 or not 0 <= i < n:
        raise InputError(f"--shard: need 0 ≤ i < N and N ≥ 1, got {spec!r}")
    return i, n


def discover_objects(dataset: str | Path) -> list[str]:
    """Sorted names of the sub-folders of `dataset` that hold a `render_cond/` folder."""
    root = Path(dataset)
    if not root.exists():
        raise InputError(f"{root}: no such dataset folder")
    if not root.is_dir():
        raise InputError(f"{root}: is not a folder (expected DATASET/<object>/render_cond/)")
    names = sorted(p.name for p in root.iterdir() if not p.name.startswith(".") and (p / "render_cond").is_dir())
    if not names:
        raise InputError(f"{root}: no objects found (expected sub-folders <object>/render_cond/)")
    return names


def shard_objects(objects: Sequence[str], index: int, count: int) -> list[str]:
    """The `index`-th of `count` round-robin shards of the sorted object names."""
    return [o for k, o in enumerate(sorted(objects)) if k % count == index]


# -- the bench specification -------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchSpec:
    """Everything one `rpg bench` run needs (the CLI flags, resolved).

    `base` carries the flags shared by all configurations (steps, seed, weights, …); its `images`,
    `init`, `mapping`, `c_min`, `gt_points`, `gt_cameras` are set per row.
    """

    dataset: Path
    out: Path
    configs: tuple[Configuration, ...]
    base: RunParams = field(default_factory=RunParams)
    views: str = "9,18,19,20"
    gt_points: bool = False
    gt_cameras: bool = False
    samples: int = 100_000
    threshold: float = 0.1
    yaw_starts: int = 4
    shard: tuple[int, int] = (0, 1)
    work_root: Path | None = None
    grid_objects: int = 32
    tile_size: int = 160
    retry_failed: bool = False

    @property
    def work(self) -> Path:
        return Path(self.work_root) if self.work_root is not None else Path(self.out) / "work"

    def settings(self) -> dict[str, Any]:
        """What the table is a table of (identical for every shard of one benchmark)."""
        b = self.base
        return {
            "dataset": Path(self.dataset).name,
            "views": self.views,
            "gt_points": self.gt_points,
            "gt_cameras": self.gt_cameras,
            "diffusion": b.diffusion,
            "steps": b.steps,
            "inversion_steps": b.n_inversion_steps,
            "order": b.order,
            "guidance": b.guidance,
            "seed": b.seed,
            "octree_resolution": b.octree_resolution,
            "samples": self.samples,
            "threshold": self.threshold,
            "yaw_starts": self.yaw_starts,
        }


@dataclass
class PlannedRow:
    object: str
    config: Configuration
    params: RunParams
    gt_mesh: Path
    param_hash: str

    @property
    def key(self) -> str:
        return row_key(self.object, self.config.name, self.param_hash)


def row_key(obj: str, config_name: str, param_hash: str) -> str:
    return f"{obj}/{config_name}/{param_hash}"


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def _weights_ids(base: RunParams) -> dict[str, str]:
    from rpg_cli.stages.common import DEFAULT_RECON_WEIGHTS, DEFAULT_SHAPE_WEIGHTS, weights_identity

    return {
        "shape": weights_identity(base.weights or DEFAULT_SHAPE_WEIGHTS),
        "recon": weights_identity(base.recon_weights or DEFAULT_RECON_WEIGHTS),
    }


def _resolved_dtypes(base: RunParams) -> dict[str, str]:
    """{"recon_dtype", "shape_dtype"}: `--dtype` resolved for each checkpoint (InputError if unrunnable)."""
    from rpg_cli.stages.common import StageContext

    ctx = StageContext(params=base, device=base.device)
    return {f"{which}_dtype": ctx.dtype(which) for which in ("recon", "shape")}


def param_hash(params: RunParams, spec: BenchSpec, weights_ids: Mapping[str, str], gt_digest: str) -> str:
    """12 hex digits identifying everything that changes one row's numbers (not device, not paths)."""
    # `dtype` as resolved per checkpoint is in `weights_ids` (`auto` and what it resolves to share rows)
    rec = {k: v for k, v in asdict(params).items() if k not in ("images", "device", "weights", "recon_weights", "dtype")}
    rec["images"] = [Path(f).name for f in params.images]
    rec["gt_points"] = bool(params.gt_points)
    rec["gt_cameras"] = bool(params.gt_cameras)
    payload = {
        "run": rec,
        "weights": dict(weights_ids),
        "gt": gt_digest,
        "eval": {"samples": spec.samples, "threshold": spec.threshold, "yaw_starts": spec.yaw_starts},
        "version": BENCH_VERSION,
    }
    return hashlib.sha256(_canonical(payload).encode()).hexdigest()[:12]


def plan(spec: BenchSpec) -> tuple[list[str], list[PlannedRow]]:
    """(this shard's objects, its rows in object-then-configuration order), every input checked first."""
    from rpg_cli.io.images import list_images
    from rpg_cli.views import parse_views

    if not spec.configs:
        raise InputError("--init: no configuration to run")
    if int(spec.samples) < 1:
        raise InputError(f"--samples: must be at least 1, got {spec.samples}")
    if not spec.threshold > 0:
        raise InputError(f"--threshold: must be positive, got {spec.threshold}")
    objects = shard_objects(discover_objects(spec.dataset), *spec.shard)
    wids = _weights_ids(spec.base)
    dtypes: dict[str, str] | None = None  # resolved at the first row (after its inputs are checked)
    rows: list[PlannedRow] = []
    for obj in objects:
        cond = Path(spec.dataset) / obj / "render_cond"
        gt = cond / "mesh.ply"
        if not gt.is_file():
            raise InputError(f"{gt}: missing (the object's ground-truth mesh)")
        transforms = cond / "transforms.json"
        if (spec.gt_cameras or spec.gt_points) and not transforms.is_file():
            flag = "--gt-points" if spec.gt_points else "--gt-cameras"
            raise InputError(f"{flag}: {transforms} not found")
        files = list_images(cond)
        try:
            ids = parse_views(spec.views, len(files))
        except InputError as e:
            raise InputError(f"{cond}: {e}") from None
        gt_digest = file_digest(gt)
        for cfg in spec.configs:
            p = replace(
                spec.base,
                images=tuple(str(files[i].resolve()) for i in ids),
                view_ids=tuple(ids),
                cond_view=0,
                gt_cameras=str(transforms.resolve()) if spec.gt_cameras else None,
                gt_points=str(gt.resolve()) if spec.gt_points else None,
                init=cfg.init,
                mapping=cfg.mapping,
                c_min=cfg.c_min,
            )
            try:
                p.validate()
            except InputError as e:
                raise InputError(f"{obj}: {e}") from None
            if dtypes is None:  # a dtype the device cannot run: exit 2 before any row runs
                dtypes = _resolved_dtypes(spec.base)
            rows.append(PlannedRow(obj, cfg, p, gt, param_hash(p, spec, {**wids, **dtypes}, gt_digest)))
    return objects, rows


# -- running -----------------------------------------------------------------------------------------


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


class _Models:
    """One stage context for the whole bench (every row uses the same weights, device and dtype), so
    each model loads once: the rows' reconstructions run first, then their shape stages, and the
    context keeps one network family in memory at a time (`StageContext.model_events` logs it)."""

    def __init__(self) -> None:
        self.ctx = None

    def context(self, params: RunParams):
        from rpg_cli.stages.common import StageContext

        if self.ctx is None:
            self.ctx = StageContext(params=params, device=params.device)
        self.ctx.params = params
        return self.ctx

    def keep(self, ctx) -> None:
        self.ctx = ctx


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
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


def _write_jsonl(path: Path, rows: Iterable[Mapping[str, Any]]) -> None:
    text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows)
    atomic_write_bytes(path, text.encode())


def _check_out(out: Path) -> None:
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
def _locked(out: Path):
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


def run_bench(spec: BenchSpec, on_event: Event | None = None) -> BenchResult:
    """Run every missing row of `spec` (this shard's objects × configurations), then write the outputs.

    Events: ("plan", {objects, rows, todo}), ("object", {name, index, total}),
    ("row_start", {object, configuration}), ("stage", {stage, event, info}) for each pipeline event,
    ("row", {row, skipped}) when a row is finished or skipped.
    """
    _check_out(spec.out)
    with _locked(spec.out):
        return _run_bench(spec, on_event or (lambda *a: None))


def _run_bench(spec: BenchSpec, emit: Event) -> BenchResult:
    objects, planned = plan(spec)
    out = Path(spec.out)
    store = {r["key"]: r for r in _read_jsonl(out / ROWS_JSONL) if "key" in r}

    def done(pr: PlannedRow) -> bool:
        r = store.get(pr.key)
        return r is not None and not (spec.retry_failed and r.get("status") != "ok")

    emit("plan", {"objects": len(objects), "rows": len(planned), "todo": sum(not done(p) for p in planned)})
    models = _Models()
    first = _reconstruct_first(spec, objects, [p for p in planned if not done(p)], models, emit)
    computed = skipped = 0
    for k, obj in enumerate(objects):
        emit("object", {"name": obj, "index": k, "total": len(objects)})
        for pr in (p for p in planned if p.object == obj):
            if done(pr):
                skipped += 1
                emit("row", {"row": store[pr.key], "skipped": True})
                continue
            emit("row_start", {"object": obj, "configuration": pr.config.name})
            row = _run_row(pr, spec, models, emit, first.pop(obj, {}))
            store[row["key"]] = row
            _write_jsonl(out / ROWS_JSONL, store.values())
            computed += 1
            emit("row", {"row": row, "skipped": False})
    rows = [store[p.key] for p in planned]
    manifest = {
        "version": BENCH_VERSION,
        "settings": spec.settings(),
        "configurations": [asdict(c) for c in spec.configs],
        "objects": objects,
        "shard": list(spec.shard),
        "keys": [p.key for p in planned],
    }
    res = write_outputs(out, manifest, rows, {p.key: out for p in planned},
                        grid_objects=spec.grid_objects, tile_size=spec.tile_size)
    res.computed, res.skipped = computed, skipped
    return res


def _reconstruct_first(spec: BenchSpec, objects: Sequence[str], todo: Sequence[PlannedRow], models: _Models,
                       emit: Event) -> dict[str, dict[str, dict[str, Any]]]:
    """Run segment + reconstruct of every object with a row to compute, before any shape stage, so the
    reconstruction model loads once and is released once. Returns {object: {stage: record}} of the
    stages computed here (the object's first row reports them instead of its cache hits)."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for k, obj in enumerate(objects):
        pr = next((p for p in todo if p.object == obj), None)
        if pr is None:
            continue
        emit("reconstruct", {"name": obj, "index": k, "total": len(objects)})
        workdir = spec.work / obj
        workdir.parent.mkdir(parents=True, exist_ok=True)
        on_stage = lambda stage, event, info: emit("stage", {"stage": stage, "event": event, "info": dict(info)})  # noqa: E731
        res = run_pipeline(pr.params, workdir, until="reconstruct", on_event=on_stage, ctx=models.context(pr.params))
        if res is not None:
            out[obj] = {r.stage: {"key": r.key[:12], "cached": False, "seconds": round(r.seconds, 4), "nfe": r.nfe}
                        for r in res.records if not r.cached}
    return out


def _run_row(pr: PlannedRow, spec: BenchSpec, models: _Models, emit: Event,
             first: Mapping[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """One (object, configuration): pipeline, evaluation, mesh + tile. An extraction without surface
    (or a mesh the evaluation rejects) is a failed row, not an error of the bench. `first`: the records
    of stages `_reconstruct_first` computed for this row (they replace its cache hits)."""
    from rpg_cli.io.mesh import load_mesh, mesh_bytes
    from rpg_cli.mesh.marching import EmptySurfaceError

    p = pr.params
    row: dict[str, Any] = {
        "key": pr.key,
        "object": pr.object,
        "configuration": pr.config.name,
        "param_hash": pr.param_hash,
        "params": {
            **{c: getattr(p, c) for c in PARAM_COLUMNS},
            "views": list(p.view_ids),
            "gt_points": bool(p.gt_points),
            "gt_cameras": bool(p.gt_cameras),
            "samples": spec.samples,
            "threshold": spec.threshold,
        },
        "status": "ok",
        "error": None,
        **{m: None for m in METRICS},
        "stages": {},
        "cache_hits": 0,
        "computed_stages": 0,
        "seconds_pipeline": 0.0,
        "seconds_eval": 0.0,
        "mesh": None,
        "tile": None,
        "vertices": 0,
        "faces": 0,
    }
    stages: dict[str, dict[str, Any]] = {}

    def on_stage(stage: str, event: str, info: Mapping[str, Any]) -> None:
        if event == "done" and stage in STAGE_NAMES:  # the output step `color` is reported apart
            stages[stage] = {"key": None, "cached": bool(info["cached"]), "seconds": round(float(info["seconds"]), 4),
                             "nfe": int(info.get("nfe", 0))}
        emit("stage", {"stage": stage, "event": event, "info": dict(info)})

    ctx = models.context(p)
    workdir = spec.work / pr.object
    workdir.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = None
    try:
        result = run_pipeline(p, workdir, on_event=on_stage, ctx=ctx)
    except EmptySurfaceError as e:
        row.update(status="failed", error=f"extract: {' '.join(str(e).split())}")
    finally:
        models.keep(ctx)
    row["seconds_pipeline"] = round(time.perf_counter() - t0, 4)
    if result is not None:
        for r in result.records:
            stages[r.stage] = {"key": r.key[:12], "cached": r.cached, "seconds": round(r.seconds, 4), "nfe": r.nfe}
            if r.cached and r.stage in (first or {}) and first[r.stage]["key"] == r.key[:12]:
                stages[r.stage] = dict(first[r.stage])
                row["seconds_pipeline"] = round(row["seconds_pipeline"] + first[r.stage]["seconds"], 4)
    row["stages"] = stages
    row["cache_hits"] = sum(s["cached"] for s in stages.values())
    row["computed_stages"] = sum(not s["cached"] for s in stages.values())
    if result is None:
        return row

    t1 = time.perf_counter()
    v = np.asarray(result.artifacts["extract"]["vertices"], np.float64)
    f = np.asarray(result.artifacts["extract"]["faces"], np.int64)
    row["vertices"], row["faces"] = int(len(v)), int(len(f))
    out = Path(spec.out)
    mesh_rel = Path("meshes") / pr.object / f"{pr.config.name}.{pr.param_hash}.ply"
    try:
        from rpg_cli.metrics.evaluate import evaluate_meshes, error_vertex_colors

        (out / mesh_rel).parent.mkdir(parents=True, exist_ok=True)
        from rpg_cli.stages.color import vertex_colors

        vcol = vertex_colors(result.artifacts.get("color"), len(v))
        if "color" in result.artifacts:
            row["color"] = result.artifacts["color"].header.get("meta", {}).get("used")
        atomic_write_bytes(out / mesh_rel, mesh_bytes(v.astype(np.float32), f, "ply", vcol))
        row["mesh"] = str(mesh_rel)
        gv, gf = load_mesh(pr.gt_mesh)
        res = evaluate_meshes((v, f), (gv, gf), samples=spec.samples, threshold=spec.threshold, align=True,
                              seed=0, yaw_starts=spec.yaw_starts, pred_name=str(out / mesh_rel),
                              gt_name=str(pr.gt_mesh))
        for m in METRICS:
            row[m] = float(getattr(res, m))
        v_n, _, colors = error_vertex_colors(res, v, vmax=spec.threshold)
        tile_rel = Path("tiles") / pr.object / f"{pr.config.name}.{pr.param_hash}.png"
        (out / tile_rel).parent.mkdir(parents=True, exist_ok=True)
        # the grid shows each mesh in its vertex colours; the error colouring goes beside it (.error.png)
        atomic_write_bytes(out / tile_rel, _png(render_tile(v_n, f, colors if vcol is None else vcol, spec.tile_size)))
        row["tile"] = str(tile_rel)
        if vcol is not None:
            err_rel = tile_rel.with_suffix(".error.png")
            atomic_write_bytes(out / err_rel, _png(render_tile(v_n, f, colors, spec.tile_size)))
            row["error_tile"] = str(err_rel)
    except InputError as e:
        if type(e).__name__ in ("WeightsError", "CacheLockedError"):
            raise
        row.update(status="failed", error=f"eval: {' '.join(str(e).split())}", **{m: None for m in METRICS})
    row["seconds_eval"] = round(time.perf_counter() - t1, 4)
    return row


# -- figures -----------------------------------------------------------------------------------------

TILE_YAW_DEG = 30.0
TILE_ELEVATION_DEG = 20.0


def render_tile(vertices: Any, faces: Any, colors: Any, size: int = 160) -> np.ndarray:
    """`[size, size, 3]` uint8: the mesh (`vertices [V, 3]` in the normalised GT frame, +Y up, `faces
    [F, 3]`, `colors [V, 3]` uint8) from yaw 30°, elevation 20°, on white (camera of `metrics/figure.py`)."""
    from rpg_cli.metrics.figure import DISTANCE, FOV_DEG, look_at_w2c
    from rpg_cli.render.raster import render_mesh

    f_px = 0.5 * size / math.tan(math.radians(FOV_DEG) / 2)
    K = np.array([[f_px, 0, size / 2], [0, f_px, size / 2], [0, 0, 1.0]], np.float32)
    a, el = math.radians(TILE_YAW_DEG), math.radians(TILE_ELEVATION_DEG)
    eye = DISTANCE * np.array([math.sin(a) * math.cos(el), math.sin(el), math.cos(a) * math.cos(el)])
    r = render_mesh(np.asarray(vertices, np.float32), np.asarray(faces, np.int64), K,
                    look_at_w2c(eye).astype(np.float32), size, size, vertex_colors=np.asarray(colors))
    rgba = np.asarray(r.rgba).astype(np.float32)
    alpha = rgba[..., 3:4] / 255.0
    return np.round(rgba[..., :3] * alpha + 255.0 * (1.0 - alpha)).astype(np.uint8)


def _png(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _failed_tile(size: int, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (size, size), (235, 235, 235))
    ImageDraw.Draw(img).text((8, size // 2 - 6), text, fill=(160, 0, 0))
    return np.asarray(img)


def grid_image(
    objects: Sequence[str], config_names: Sequence[str], tiles: Mapping[tuple[str, str], Path | None],
    size: int = 160,
) -> np.ndarray:
    """`[H, W, 3]` uint8: objects (rows) × configurations (columns), labels on the top and left.

    `tiles[(object, configuration)]` is a tile PNG or None (a failed / missing row: grey, "failed").
    """
    from PIL import Image, ImageDraw

    label_w, head_h = 120, 24
    W = label_w + size * len(config_names)
    H = head_h + size * max(len(objects), 1)
    img = Image.new("RGB", (W, H), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    for j, name in enumerate(config_names):
        draw.text((label_w + j * size + 6, 6), name, fill=(0, 0, 0))
    for i, obj in enumerate(objects):
        y = head_h + i * size
        draw.text((6, y + size // 2 - 6), obj[:18], fill=(0, 0, 0))
        for j, name in enumerate(config_names):
            path = tiles.get((obj, name))
            tile = None
            if path is not None and Path(path).is_file():
                t = Image.open(path).convert("RGB")
                tile = t if t.size == (size, size) else t.resize((size, size))
            if tile is None:
                tile = Image.fromarray(_failed_tile(size, "failed"))
            img.paste(tile, (label_w + j * size, y))
    return np.asarray(img)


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
    atomic_write_bytes(out / GRID_PNG, _png(grid_image(shown, [c["name"] for c in configs], tiles, size)))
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
    _check_out(out)
    with _locked(out):
        return _merge(shards, manifests, out, grid_objects)


def _merge(shards: Sequence[str | Path], manifests: list[dict[str, Any]], out: Path, grid_objects: int) -> BenchResult:
    first = manifests[0]
    by_key: dict[str, dict[str, Any]] = {}
    roots: dict[str, Path] = {}
    objects: set[str] = set()
    for s, m in zip(shards, manifests):
        stored = {r["key"]: r for r in _read_jsonl(Path(s) / ROWS_JSONL) if "key" in r}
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
    _write_jsonl(out / ROWS_JSONL, rows)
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


def _fmt_guidance(w) -> str:
    return "checkpoint default" if w is None else f"{w:g}"
