"""Running a bench: every object's reconstruction first (the model loads once), then each missing row
(pipeline, evaluation, mesh + tiles) into the resume store, then the outputs (`report.write_outputs`)."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from rpg_cli.bench.draw import png_bytes, render_tile
from rpg_cli.bench.planning import BENCH_VERSION, METRICS, PARAM_COLUMNS, BenchSpec, PlannedRow, plan
from rpg_cli.bench.report import BenchResult, write_outputs
from rpg_cli.bench.store import ROWS_JSONL, check_out_folder, locked, read_jsonl, write_jsonl
from rpg_cli.cache import atomic_write_bytes
from rpg_cli.errors import InputError
from rpg_cli.pipeline import STAGE_NAMES, RunParams, run_pipeline

Event = Callable[[str, Mapping[str, Any]], None]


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


def run_bench(spec: BenchSpec, on_event: Event | None = None) -> BenchResult:
    """Run every missing row of `spec` (this shard's objects × configurations), then write the outputs.

    Events: ("plan", {objects, rows, todo}), ("object", {name, index, total}),
    ("row_start", {object, configuration}), ("stage", {stage, event, info}) for each pipeline event,
    ("row", {row, skipped}) when a row is finished or skipped.
    """
    check_out_folder(spec.out)
    with locked(spec.out):
        return _run_bench(spec, on_event or (lambda *a: None))


def _run_bench(spec: BenchSpec, emit: Event) -> BenchResult:
    objects, planned = plan(spec)
    out = Path(spec.out)
    store = {r["key"]: r for r in read_jsonl(out / ROWS_JSONL) if "key" in r}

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
            write_jsonl(out / ROWS_JSONL, store.values())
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
        tile = render_tile(v_n, f, colors if vcol is None else vcol, spec.tile_size)
        atomic_write_bytes(out / tile_rel, png_bytes(tile))
        row["tile"] = str(tile_rel)
        if vcol is not None:
            err_rel = tile_rel.with_suffix(".error.png")
            atomic_write_bytes(out / err_rel, png_bytes(render_tile(v_n, f, colors, spec.tile_size)))
            row["error_tile"] = str(err_rel)
    except InputError as e:
        if type(e).__name__ in ("WeightsError", "CacheLockedError"):
            raise
        row.update(status="failed", error=f"eval: {' '.join(str(e).split())}", **{m: None for m in METRICS})
    row["seconds_eval"] = round(time.perf_counter() - t1, 4)
    return row
