"""Planning a bench: configurations (the ablation's init/mapping/c_min lists), the dataset's objects and
shards, `BenchSpec`, and `plan()`: the rows with their keys and parameter hashes, every input checked."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

from rpg_cli.cache import file_digest
from rpg_cli.errors import InputError
from rpg_cli.pipeline import INITS, MAPPINGS, RunParams, recommended_candidates, recommended_fit_steps

BENCH_VERSION = 1
"""Part of every row's parameter hash: a change of the evaluation code never reuses old rows."""

#: The evaluation's numbers in every row (None in a failed row), the table's means.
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
    "init", "mapping", "c_min", "scale", "steps", "inversion_steps", "order", "guidance", "seed", "candidates",
    "fit_steps", "octree_resolution", "knn", "query_tokens", "diffusion", "recon_kind", "align",
)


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
            "candidates": b.candidates,
            "fit_steps": b.fit_steps,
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
    if rec.get("candidates") == 1:
        del rec["candidates"]  # added later: one sample keeps the rows' earlier hashes
    if not rec.get("fit_steps"):
        rec.pop("fit_steps", None)  # added later: no fit keeps the rows' earlier hashes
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
                if p.candidates is None:  # the checkpoint's, per row (`inv` has nothing random to choose among)
                    p = replace(p, candidates=recommended_candidates(p))
                if p.fit_steps is None:
                    p = replace(p, fit_steps=recommended_fit_steps(p))
            except InputError as e:
                raise InputError(f"{obj}: {e}") from None
            if dtypes is None:  # a dtype the device cannot run: exit 2 before any row runs
                dtypes = _resolved_dtypes(spec.base)
            rows.append(PlannedRow(obj, cfg, p, gt, param_hash(p, spec, {**wids, **dtypes}, gt_digest)))
    return objects, rows
