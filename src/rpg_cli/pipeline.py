"""The ReconPlusGen pipeline: its eight stages, in order, over the content-addressed stage cache.

    1. segment      images → the object's masks, the images as each model sees them, crop boxes
    2. reconstruct  CA-VGGT → point cloud S in the canonical cube [-1,1]³, cameras, confidence C
    3. select       S resampled to the encoder's point count; FPS query points q̃; per-query confidence
    4. encode       Z_data = Encoder(S, q̃) (posterior mean) × the VAE's scale_factor
    5. invert       Z_inv = RF-Solver inversion of Z_data (t: 1 → 0), same conditioning, guidance 1
    6. modulate     α = f(c); Z_noise = [√α·Z_inv + √(1−α)·R[:Q], R[Q:]]  (Noise-Pad + interpolation)
    7. denoise      the multi-view DiT from Z_noise (t: 0 → 1) with classifier-free guidance
    8. extract      SDF decoded on a grid (hierarchically; where the cameras come from the masks, turned by
                    the quarter turn about +Y that fits the masks' visual hull, then clipped to it),
                    marching cubes at 0; with `--candidates N`, of the N samples the one whose solid
                    agrees best with the input silhouettes

then the output steps, cached the same way (`OUTPUT_STEPS`):
    color           vertex colours from the input views (or the cloud's nearest points) for the mesh

A stage is a function ``run(ctx, inputs, params) -> StageOutput`` from its input artifacts and its own
parameters to one artifact (see `stages/`). `run_pipeline` computes each stage's cache key from its
parameters, the keys of its inputs and the identity of the weights it uses, reuses the artifact when
it exists and is valid, and otherwise computes it. Which stage owns which parameter matters for cost:
the mapping to α, `c_min`, `mapping`, `scale` and `seed` belong to `modulate`, so changing them never
redoes the inversion.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

from rpg_cli.cache import Artifact, WorkDir, cache_key, failpoint, remove_stale_temporaries
from rpg_cli.errors import InputError
from rpg_cli.stages import color as color_step
from rpg_cli.stages import (
    denoise,
    encode,
    extract,
    invert,
    modulate,
    reconstruct,
    segment,
    select,
)
from rpg_cli.stages.common import StageContext, StageOutput

#: The stages in pipeline order: name → module with `inputs(params)`, `params(params, ctx)`,
#: `weights(ctx)` and `run(ctx, inputs, params)`.
STAGES = {
    "segment": segment,
    "reconstruct": reconstruct,
    "select": select,
    "encode": encode,
    "invert": invert,
    "modulate": modulate,
    "denoise": denoise,
    "extract": extract,
}
STAGE_NAMES = tuple(STAGES)
STAGE_INDEX = {name: i for i, name in enumerate(STAGE_NAMES)}

#: Output steps after the eight stages (same module interface, cached the same way, numbered on):
#: `color` gives the extracted mesh its vertex colours (`--color views|points|none`).
OUTPUT_STEPS = {"color": color_step}
STEP_INDEX = {**STAGE_INDEX, **{name: len(STAGE_NAMES) + i for i, name in enumerate(OUTPUT_STEPS)}}
COLOR_MODES = color_step.MODES

INITS = ("random", "inv", "pad", "interp")
DTYPE_CHOICES = ("auto", "fp32", "bf16", "fp16")
MAPPINGS = ("linear", "sigmoid", "exp")
OCTREE_PRESETS = (196, 256, 384)
MASK_REFINE = ("none", "cameras", "carve", "hull")


@dataclass(frozen=True)
class RunParams:
    """Every parameter of one `rpg reconstruct` / `rpg invert` run (the CLI flags, resolved)."""

    images: tuple[str, ...] = ()
    """Image files in view order (the first is the reference view)."""
    view_ids: tuple[int, ...] = ()
    """0-based positions of `images` in the folder's sorted image list (for the record)."""
    cond_view: int = 0
    """Index into `images` of the single-view condition (and anchor) view."""
    masks_dir: str | None = None
    """Folder of user masks with the images' file stems."""
    cloud: str | None = None
    """`rpg invert`: a user point cloud replacing segment + reconstruct (canonical cube)."""
    cloud_conf: str | None = None
    """`rpg invert`: per-point confidence file (.npy) for `cloud`."""
    normalize_cloud: bool = False
    """`rpg invert`: normalise the cloud's bounding box into the cube first."""
    gt_cameras: str | None = None
    """A `transforms.json` whose cameras replace the predicted ones (paper's GT-poses row)."""
    gt_points: str | None = None
    """A GT mesh whose visible surface replaces CA-VGGT's points (paper's upper bound)."""
    steps: int = 50
    """Denoising intervals."""
    inversion_steps: int | None = None
    """Inversion intervals (default: `steps`)."""
    order: int = 2
    """RF-Solver Taylor order, both directions (1 = Euler, 2 = midpoint, 3)."""
    guidance: float | None = None
    """Classifier-free guidance scale of denoising (inversion always uses 1). None: the checkpoint's
    recommended scale (`rpg.guidance` in its config.yaml; 5.0, Hunyuan3D-2.1's default, otherwise)."""
    seed: int = 0
    """Seed of the random tokens R (padding and interpolation)."""
    candidates: int | None = None
    """Samples generated from seeds `seed` … `seed + candidates − 1`; `extract` keeps the one whose solid agrees
    best with the input views' silhouettes (mean IoU through the run's cameras, `extract.candidate_scores`).
    None: the shape checkpoint's `rpg.candidates` (1 if it records none) with input views, 1 without."""
    fit_steps: int | None = None
    """Gradient steps that fit the extracted sample's latents to the input silhouettes (`extract`,
    `geometry.silhouette_fit`: every mask pixel's ray must meet the solid inside the visual hull), where the
    solid is clipped to the hull (cameras from the masks or the dataset's); 0: none. None: the shape
    checkpoint's `rpg.silhouette_fit_steps` (0 if it records none)."""
    octree_resolution: int = 256
    """Grid resolution of the SDF for marching cubes."""
    hierarchical: bool = True
    """Decode the SDF coarse-to-fine near the surface only."""
    init: str = "interp"
    """Noise initialisation: random | inv | pad | interp."""
    mapping: str = "linear"
    """Confidence → α mapping: linear | sigmoid | exp."""
    c_min: float = 0.5
    """c_min of the linear mapping."""
    scale: float = 1.0
    """Scale s of the sigmoid / exponential mappings."""
    knn: int = 15
    """Neighbours of S averaged into each query's confidence."""
    query_tokens: int | None = None
    """Encoded + inverted tokens for pad/interp (default: half the latent tokens)."""
    diffusion: str = "multi"
    """multi: all views condition the DiT (needs a multi-view checkpoint); single: the cond view only."""
    weights: str | None = None
    """Hunyuan3D-2.1-layout shape model folder (default: the shipped rpg-tiny)."""
    recon_weights: str | None = None
    """VGGT-layout reconstruction model folder (default: the shipped rpg-tiny CA-VGGT)."""
    recon_kind: str | None = None
    """ca-vggt | vggt (default: from the checkpoint's config)."""
    align: str = "none"
    """none | anchor-icp (VGGT + ICP baseline: align the cloud to a generated anchor)."""
    conf_drop_percentile: float = 20.0
    """Drop the lowest-confidence percentile of reconstructed points."""
    points_from: str | None = None  # None: the reconstruction checkpoint's recommendation
    """depth (depth + cameras) | point_head."""
    mask_refine: str | None = None  # None: the reconstruction checkpoint's recommendation
    """Test-time use of the masks in reconstruct: none | cameras (principal points from the crops,
    cameras refined to silhouette consistency) | carve (also drop points outside other views' masks) | hull
    (cameras from the silhouettes, points from the visual hull; one view: its mask inflated into a solid)."""
    hull_clip: bool = True
    """Intersect the generated solid with the visual hull of the input masks where the run's cameras agree
    with them (solved or refined from the masks, or the dataset's), after turning it by the quarter turn about
    +Y that fits the hull best; never with a network's own cameras."""
    keep_floaters: bool = False
    """Keep small disconnected mesh fragments."""
    max_faces: int | None = None
    """Decimate the mesh to at most this many faces."""
    color: str = "views"
    """Vertex colours: views (the input views through the run's cameras) | points (nearest points of
    the cloud) | none."""
    device: str = "cpu"
    """Resolved torch device."""
    dtype: str = "auto"
    """auto | fp32 | bf16 | fp16: the dtype the networks' weights are held in, resolved per checkpoint
    (`rpg_cli.models.precision`; auto: fp16 on CUDA, the checkpoint's `rpg.cpu_dtype` or native bf16 on CPU)."""
    tokens: int | None = None
    """Latent tokens T of generation (default: the VAE's `num_latents`); fewer is faster and coarser."""

    def validate(self) -> "RunParams":
        """Check every argument once, up front (STYLE: diffusers `check_inputs`)."""
        if self.init not in INITS:
            raise InputError(f"--init: unknown initialisation {self.init!r}; choose one of {', '.join(INITS)}")
        if self.mapping not in MAPPINGS:
            raise InputError(f"--mapping: unknown mapping {self.mapping!r}; choose one of {', '.join(MAPPINGS)}")
        if self.order not in (1, 2, 3):
            raise InputError(f"--order: must be 1, 2 or 3, got {self.order}")
        if self.candidates is not None and not 1 <= self.candidates <= 16:
            raise InputError(f"--candidates: must be in 1..16, got {self.candidates}")
        if (self.candidates or 1) > 1 and not self.images:
            raise InputError("--candidates: choosing among samples needs input views (their silhouettes); "
                             "this run has none")
        if self.fit_steps is not None and not 0 <= self.fit_steps <= 1000:
            raise InputError(f"--fit-steps: must be in 0..1000, got {self.fit_steps}")
        if not 1 <= self.steps <= 1000:
            raise InputError(f"--steps: must be in 1..1000, got {self.steps}")
        if self.inversion_steps is not None and not 1 <= self.inversion_steps <= 1000:
            raise InputError(f"--inversion-steps: must be in 1..1000, got {self.inversion_steps}")
        if not 16 <= self.octree_resolution <= 512:
            raise InputError(
                f"--octree-resolution: must be in 16..512 (presets {', '.join(map(str, OCTREE_PRESETS))}), "
                f"got {self.octree_resolution}"
            )
        if not 0.0 <= self.c_min <= 1.0:
            raise InputError(f"--c-min: must be in [0, 1], got {self.c_min}")
        if not self.scale > 0:
            raise InputError(f"--scale: must be > 0, got {self.scale}")
        if self.knn < 1:
            raise InputError(f"--knn: must be ≥ 1, got {self.knn}")
        if self.guidance is not None and self.guidance < 0:
            raise InputError(f"--guidance: must be ≥ 0, got {self.guidance}")
        if self.diffusion not in ("multi", "single"):
            raise InputError(f"--diffusion: must be multi or single, got {self.diffusion!r}")
        if self.align not in ("none", "anchor-icp"):
            raise InputError(f"--align: must be none or anchor-icp, got {self.align!r}")
        if self.recon_kind not in (None, "ca-vggt", "vggt"):
            raise InputError(f"--recon-kind: must be ca-vggt or vggt, got {self.recon_kind!r}")
        if self.points_from not in (None, "depth", "point_head"):
            raise InputError(f"--points-from: must be depth or point_head, got {self.points_from!r}")
        if self.mask_refine is not None and self.mask_refine not in MASK_REFINE:
            raise InputError(f"--mask-refine: must be one of {', '.join(MASK_REFINE)}, got {self.mask_refine!r}")
        if not 0 <= self.conf_drop_percentile < 100:
            raise InputError(f"--conf-drop: must be in [0, 100), got {self.conf_drop_percentile}")
        if self.max_faces is not None and self.max_faces < 4:
            raise InputError(f"--max-faces: must be ≥ 4, got {self.max_faces}")
        if self.color not in COLOR_MODES:
            raise InputError(f"--color: unknown mode {self.color!r}; choose one of {', '.join(COLOR_MODES)}")
        if self.query_tokens is not None and self.query_tokens < 1:
            raise InputError(f"--query-tokens: must be ≥ 1, got {self.query_tokens}")
        if self.dtype not in DTYPE_CHOICES:
            raise InputError(f"--dtype: unknown dtype {self.dtype!r}; choose one of {', '.join(DTYPE_CHOICES)}")
        if self.tokens is not None:
            if self.tokens < 2:
                raise InputError(f"--tokens: must be ≥ 2, got {self.tokens}")
            if self.query_tokens is not None and self.query_tokens > self.tokens:
                raise InputError(f"--query-tokens: must be ≤ --tokens ({self.tokens}), got {self.query_tokens}")
            if self.tokens % 2 and self.query_tokens is None and self.init in ("pad", "interp"):
                raise InputError(f"--tokens: --init {self.init} inverts half the tokens; give an even count "
                                 f"(or --query-tokens), got {self.tokens}")
        if self.cloud is None and not self.images:
            raise InputError("no input images")
        if self.images and not 0 <= self.cond_view < len(self.images):
            raise InputError(f"--cond-view: must index one of the {len(self.images)} selected views")
        if len(set(self.images)) != len(self.images):
            raise InputError("--views: the same view is listed twice")
        return self

    @property
    def n_inversion_steps(self) -> int:
        return self.inversion_steps or self.steps


@dataclass
class StageRecord:
    """What one stage did in a run (for the summary table and `--json`)."""

    stage: str
    key: str
    cached: bool
    seconds: float
    nfe: int = 0
    skipped: bool = False


@dataclass
class RunResult:
    workdir: Path
    records: list[StageRecord] = field(default_factory=list)
    """the eight stages' records (those that ran)"""
    output_records: list[StageRecord] = field(default_factory=list)
    """the output steps' records (`color`)"""
    artifacts: dict[str, Artifact] = field(default_factory=dict)
    params: "RunParams | None" = None
    """the parameters as run: checkpoint recommendations (guidance, points_from) filled in"""
    dtypes: dict[str, str] = field(default_factory=dict)
    """`--dtype` resolved per checkpoint the run's networks use: {"recon" | "shape": "fp32" | "bf16" | "fp16"}"""

    @property
    def total_seconds(self) -> float:
        return sum(r.seconds for r in self.records + self.output_records)


def active_stages(params: RunParams, start: str | None = None) -> list[str]:
    """The stages this run computes, in order (e.g. `random` needs no encode or inversion)."""
    names = list(STAGE_NAMES)
    if params.cloud is not None:
        names = [n for n in names if n != "segment" or params.images]
    if params.init == "random":
        names = [n for n in names if n not in ("select", "encode", "invert")]
    return names


ProgressFn = Callable[[str, str, Mapping[str, Any]], None]


def run_pipeline(
    params: RunParams,
    workdir: str | Path,
    *,
    force: str | None = None,
    until: str | None = None,
    stages: list[str] | None = None,
    on_event: ProgressFn | None = None,
    warn: Callable[[str], None] | None = None,
    ctx: StageContext | None = None,
) -> RunResult:
    """Run (or resume) the pipeline in `workdir`; returns per-stage records and the artifacts.

    `force` recomputes from that stage (or output step) on; `until` stops after it. The output steps
    (`color`) follow `extract` whenever it runs. `on_event(stage, event, info)` is called with event
    "start", "progress" (info: completed, total), "done".
    """
    params.validate()
    for flag, name in (("--force", force), ("--until", until)):
        if name is not None and name not in STEP_INDEX:
            raise InputError(f"{flag}: unknown stage {name!r}; stages are {', '.join(STEP_INDEX)}")
    names = list(stages if stages is not None else active_stages(params))
    names += output_steps(params, names)
    if until is not None:
        if until not in names:
            raise InputError(f"--until: stage {until!r} does not run with these settings ({', '.join(names)})")
        names = names[: names.index(until) + 1]
    emit = on_event or (lambda *a: None)
    if params.guidance is None:
        params = replace(params, guidance=recommended_guidance(params))
    if params.points_from is None:
        params = replace(params, points_from=recommended_points_from(params))
    if params.mask_refine is None:
        params = replace(params, mask_refine=recommended_mask_refine(params))
    if params.candidates is None:
        params = replace(params, candidates=recommended_candidates(params))
    if params.fit_steps is None:
        params = replace(params, fit_steps=recommended_fit_steps(params))
    if ctx is None:
        ctx = StageContext(params=params, device=params.device)
    else:
        ctx.params = params
    check_view_limits(params, ctx, names)
    dtypes = resolve_dtypes(params, ctx, names)  # a dtype the device cannot run: bad input, before any work
    ctx.on_event = emit
    result = RunResult(workdir=Path(workdir), params=params, dtypes=dtypes)
    wd = WorkDir(workdir, warn=warn)
    with wd:
        remove_stale_temporaries(wd.path)
        keys: dict[str, str] = {}
        forcing = False
        chain = []
        for name in names:
            module = STAGES.get(name) or OUTPUT_STEPS[name]
            index = STEP_INDEX[name]
            forcing = forcing or (force == name)
            input_names = [n for n in module.inputs(params) if n in names or n in keys]
            missing = [n for n in module.inputs(params) if n not in keys and n in names]
            if missing:  # pragma: no cover - a programming error in the stage table
                raise RuntimeError(f"stage {name} needs {missing} before it")
            own = module.params(params, ctx)
            inputs = {n: keys[n] for n in input_names}
            weights = module.weights(params, ctx)
            # a stage's code version is part of its key: a fixed bug never reuses the old result
            key = cache_key(name, {**own, "_v": getattr(module, "VERSION", 1)}, inputs, weights)
            keys[name] = key
            t0 = time.perf_counter()
            art = None if forcing else wd.load(index, name, key)
            cached = art is not None
            nfe = 0
            if art is None:
                emit(name, "start", {})
                failpoint(f"stage:{name}")
                upstream = {n: _need(result, wd, n, keys[n]) for n in input_names}
                out: StageOutput = module.run(ctx, upstream, own)
                header = {
                    "params": own,
                    "inputs": inputs,
                    "weights": weights,
                    "seconds": round(time.perf_counter() - t0, 4),
                    "nfe": out.nfe,
                    "meta": out.meta,
                }
                art = wd.save(index, name, key, out.arrays, header)
                failpoint(f"saved:{name}")
                nfe = out.nfe
            seconds = time.perf_counter() - t0
            result.artifacts[name] = art
            rec = StageRecord(stage=name, key=key, cached=cached, seconds=seconds, nfe=nfe)
            (result.records if name in STAGES else result.output_records).append(rec)
            emit(name, "done", {"cached": cached, "seconds": seconds, "nfe": nfe})
            chain.append(
                {
                    "stage": name,
                    "index": index,
                    "key": key,
                    "inputs": inputs,
                    "params": own,
                    "cached": cached,
                    "seconds": round(seconds, 4),
                }
            )
        wd.record_chain(chain, {"run": _params_record(params)})
    return result


def output_steps(params: RunParams, names: list[str]) -> list[str]:
    """The output steps that follow these stages: `color` after `extract` unless `--color none`."""
    return ["color"] if "extract" in names and params.color != "none" else []


def resolve_dtypes(params: RunParams, ctx: StageContext, names: list[str]) -> dict[str, str]:
    """The dtype of each checkpoint these stages run ({"recon": "fp32", "shape": "bf16"}), from the
    `<which>_dtype` entries of their weights keys: only stages that run a network have one."""
    out: dict[str, str] = {}
    for name in names:
        module = STAGES.get(name) or OUTPUT_STEPS[name]
        for k, v in module.weights(params, ctx).items():
            if k.endswith("_dtype"):
                out[k[: -len("_dtype")]] = v
    return out


def recommended_guidance(params: RunParams) -> float:
    """The shape checkpoint's recommended CFG scale (5.0 for Hunyuan3D-2.1; rpg-tiny records its own)."""
    from rpg_cli.stages.model_configs import shape_config

    return shape_config(StageContext(params=params)).guidance


def recommended_candidates(params: RunParams) -> int:
    """How many samples a run chooses among: the shape checkpoint's `rpg.candidates` (rpg-tiny records 6) where
    there are input views to score them against and random tokens to differ in (not `--init inv`), else 1."""
    from rpg_cli.stages.model_configs import shape_config

    if not params.images or params.init == "inv":  # nothing to choose by, or nothing random to choose among
        return 1
    return shape_config(StageContext(params=params)).candidates


def recommended_fit_steps(params: RunParams) -> int:
    """How many steps fit the sample to the silhouettes: the shape checkpoint's `rpg.silhouette_fit_steps` where
    there are input views (the fit applies only where the solid is clipped to their hull, `extract`), else 0."""
    from rpg_cli.stages.model_configs import shape_config

    if not params.images:
        return 0
    return shape_config(StageContext(params=params)).silhouette_fit_steps


def recommended_points_from(params: RunParams) -> str:
    """Where the reconstruct stage takes its points: the recon checkpoint's `rpg.points_from`
    (`depth` = depth × predicted cameras, as VGGT-1B recommends; rpg-tiny may record `point_head`).
    Runs with no reconstruction network (a given cloud, GT points) use `depth`, which they ignore."""
    from rpg_cli.stages.model_configs import recon_config

    if params.cloud is not None or params.gt_points is not None or not params.images:
        return "depth"
    return recon_config(StageContext(params=params)).points_from


def recommended_mask_refine(params: RunParams) -> str:
    """The test-time use of the masks a reconstruction checkpoint recommends (`rpg.mask_refine` in its
    config.json, measured with its `rpg.points_from`, with its own entry for runs of one image; none when
    absent). Runs without a reconstruction network use none."""
    from rpg_cli.stages.model_configs import recon_config

    if params.cloud is not None or params.gt_points is not None or not params.images:
        return "none"
    cfg = recon_config(StageContext(params=params))
    if len(params.images) == 1 and cfg.mask_refine_one_view is not None:
        return cfg.mask_refine_one_view
    return cfg.mask_refine


def check_view_limits(params: RunParams, ctx: StageContext, names: list[str]) -> None:
    """More views than the models' configs were trained for is bad input (exit 2)."""
    from rpg_cli.stages.model_configs import recon_config, shape_config

    n = len(params.images)
    if n == 0:
        return
    if "reconstruct" in names and params.cloud is None and params.gt_points is None:
        rc = recon_config(ctx)
        if n > rc.max_views:
            raise InputError(
                f"--views: {n} views selected but the reconstruction model ({ctx.recon_folder}) supports at most {rc.max_views}"
            )
    if any(s in names for s in ("invert", "denoise")):
        sc = shape_config(ctx)
        if params.diffusion == "multi" and sc.multiview and n > sc.max_views:
            raise InputError(
                f"--views: {n} views selected but the multi-view DiT ({ctx.shape_folder}) supports at most "
                f"{sc.max_views}; select fewer views or pass --diffusion single"
            )


def _need(result: RunResult, wd: WorkDir, name: str, key: str) -> Artifact:
    art = result.artifacts.get(name)
    if art is None or art.key != key:  # pragma: no cover - loaded in order above
        art = wd.load(STEP_INDEX[name], name, key)
        if art is None:
            raise RuntimeError(f"artifact {name} vanished during the run")
    return art


def _params_record(params: RunParams) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(params).items()}


def default_workdir(output: str | Path) -> Path:
    """`out.glb` → `out.rpg/` next to it."""
    out = Path(output)
    return out.with_name(out.stem + ".rpg")


__all__ = [
    "STAGES",
    "STAGE_NAMES",
    "OUTPUT_STEPS",
    "COLOR_MODES",
    "RunParams",
    "RunResult",
    "StageRecord",
    "active_stages",
    "default_workdir",
    "run_pipeline",
    "replace",
]
