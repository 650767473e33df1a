"""8. extract: latents → SDF (positive inside) on the grid over [-1.01, 1.01]³, decoded coarse-to-fine
near the surface, then marching cubes at 0; small floating fragments removed, optional decimation.

Where the run's cameras agree with its masks (`clips_to_hull`), the decoded field is intersected with the
masks' visual hull, min(SDF, `HULL_SLOPE` · hull(X)) (`geometry.carving`): the surface a view saw lies in its
silhouette's cone, so whatever the shape model's prior puts outside a cone (a wider seat, a limb the views do
not show) is cut away, and a solid inside every cone is unchanged. The clipped field is what the
hierarchical decoding refines, so the cut is as fine as the grid. The canonical frame is fixed only up to
quarter turns about +Y, so the solid is first turned by the quarter turn whose clipped solid agrees best with
the masks (`hull_fit`: mean silhouette IoU; `best_quarter_turn`), which also puts it in the frame of the cameras
the colour stage projects with.

With `--candidates N`, `denoise` hands over N samples; each is meshed coarsely as it would be meshed (turned
and clipped), seen through the run's cameras, and the one with the best mean silhouette IoU against the input
masks is extracted (`candidate_scores`; test-time use of the masks: a sample that lost a chair's back or grew
a limb the views do not show scores lower).

With `--fit-steps N` (rpg-tiny: the checkpoint's `rpg.silhouette_fit_steps`), where the solid is clipped to the
hull, the chosen sample's latents then take N gradient steps so that every mask pixel's ray meets the solid
inside the hull (`fit_to_silhouettes`, `geometry.silhouette_fit`): the clip removes what a sample grew outside
the silhouettes, the fit grows what it left out (a missing leg, a pipe's bend)."""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact
from rpg_cli.stages.common import StageContext, StageOutput

FLOATER_FRACTION = 0.02
"""Components with fewer than this fraction of the faces are floaters."""
HULL_SLOPE = 20.0
"""Field units per world unit of the visual hull's distance where it clips the decoded field: about the
slope of rpg-tiny's SDF logits across the surface, so that the hierarchical decoding's band (in field units)
spans a few coarse cells on either side of a cut, as it does about the decoded surface."""
HULL_MARGIN_PX = 1.0
"""The silhouettes are widened by this many pixels before they clip: the tolerance of the visual hull that
`--mask-refine hull` places its points in (`hull_depth_interval`: within a pixel of every other mask), so the
clip never cuts into the reconstruction it generated from."""
HULL_KEEP_MIN = 0.25
"""Clipping is skipped when it would keep less than this fraction of the solid (counted on a coarse grid,
`HULL_CHECK_RESOLUTION`): then the cameras and the generated shape disagree, and the hull would cut the
object apart (a solid from random noise may spill over the silhouettes by half: the shipped lamp keeps 44 %)."""
HULL_CHECK_RESOLUTION = 32
"""The grid on which `HULL_KEEP_MIN` is checked and the quarter turn chosen (`hull_fit`; 33³ decoder queries)."""
HULL_TURN_MIN_GAIN = 0.02
"""The solid is turned by a quarter turn about +Y before it is clipped when the turned, clipped solid's mean
silhouette IoU against the masks is at least this much higher than unturned, and no less of it lies inside the
hull (`hull_fit`, `best_quarter_turn`): the canonical frame is fixed up to quarter turns about +Y (method.md §4),
and the shape model may put a long object's length along Z where the views' cameras, squared to the hull's
axes, have it along X; clipped unturned, the two would cut each other to their intersection. The score is the
silhouettes' agreement, not the fraction of the solid inside the hull: a turn that makes the solid thinner than
the masks always fits inside (one photo's hull is its silhouette drawn out in depth, which a seahorse turned
edge-on fits), but then the clip keeps a sliver of what the view saw."""
HULL_TURN_SCORE = "mean_silhouette_iou, kept not lower"
"""What `best_quarter_turn` maximises (recorded in the stage's parameters, so a change re-extracts)."""
CAMERAS_FROM_MASKS = ("hull", "cameras", "carve")
"""`--mask-refine` modes whose cameras are solved or refined to agree with the masks."""


def clips_to_hull(p) -> bool:
    """Whether this run's solid is clipped to the visual hull of its masks (`--hull-clip`, the default): only
    where the cameras agree with the masks: solved or refined from them (`--mask-refine hull|cameras|carve`)
    or the dataset's (`--gt-cameras`, `--gt-points`). A network's own cameras (`--mask-refine none`) can be far
    off, and a hull built with them would cut the object apart; a user's cloud (`rpg invert`) has no masks."""
    if not p.hull_clip or p.cloud is not None or not p.images:
        return False
    return bool(p.gt_cameras or p.gt_points or p.mask_refine in CAMERAS_FROM_MASKS)


def inputs(p) -> tuple[str, ...]:
    return ("denoise", "segment", "reconstruct") if clips_to_hull(p) or p.candidates > 1 else ("denoise",)


def params(p, ctx: StageContext) -> dict[str, Any]:
    from rpg_cli.stages.model_configs import shape_config

    return {
        "octree_resolution": p.octree_resolution,
        "band": shape_config(ctx).decode_band,
        "hierarchical": p.hierarchical,
        "hull_clip": ({"margin_px": HULL_MARGIN_PX, "slope": HULL_SLOPE, "keep_min": HULL_KEEP_MIN,
                       "check_resolution": HULL_CHECK_RESOLUTION, "turn_min_gain": HULL_TURN_MIN_GAIN,
                       "turn_score": HULL_TURN_SCORE}
                      if clips_to_hull(p) else False),
        "bounds": 1.01,
        "level": 0.0,
        "keep_floaters": p.keep_floaters,
        "max_faces": p.max_faces,
        **({"candidates": {"resolution": CANDIDATE_RESOLUTION, "score": "mean_silhouette_iou"}}
           if p.candidates > 1 else {}),
        **({"silhouette_fit": fit_settings(p)} if clips_to_hull(p) and (p.fit_steps or 0) > 0 else {}),
    }


SILHOUETTE_FIT_VERSION = 2
"""Bumped when `fit_to_silhouettes` changes what it computes (part of the stage's parameters; 2: the rays'
intervals cut to the cube)."""


def fit_settings(p) -> dict[str, Any]:
    """The silhouette fit's settings as the stage records them: `FitSettings` at `--fit-steps`, its version."""
    from dataclasses import asdict

    from rpg_cli.geometry.silhouette_fit import FitSettings

    return {**asdict(FitSettings(steps=int(p.fit_steps))), "version": SILHOUETTE_FIT_VERSION}


def weights(p, ctx: StageContext) -> dict[str, str]:
    return {"shape": ctx.identity("shape"), "shape_dtype": ctx.dtype("shape")}


def hull_field(masks: np.ndarray, w2c: np.ndarray, K: np.ndarray, margin_px: float = HULL_MARGIN_PX):
    """The visual hull of `masks [V, H, W]` seen by cameras `w2c [V, 4, 4]`, `K [V, 3, 3]` (mask pixels) as a
    function points `[..., 3]` → signed distance `[...]` (world units, positive inside; `geometry.carving`)."""
    from rpg_cli.geometry.carving import signed_mask_distance, visual_hull_sdf

    sd = signed_mask_distance(torch.from_numpy(np.asarray(masks, bool)))
    w2c_t, K_t = torch.as_tensor(np.asarray(w2c, np.float64)), torch.as_tensor(np.asarray(K, np.float64))

    def hull(X: torch.Tensor) -> torch.Tensor:
        return visual_hull_sdf(X.reshape(-1, 3).cpu(), sd, w2c_t, K_t, margin_px=margin_px).reshape(X.shape[:-1])

    return hull


def hull_clipped(sdf_fn, hull, slope: float = HULL_SLOPE):
    """`sdf_fn` (points `[..., 3]` → values `[...]`, positive inside) intersected with `hull` (`hull_field`):
    min(sdf, slope · hull)."""

    def clipped(X: torch.Tensor) -> torch.Tensor:
        y = sdf_fn(X)
        return torch.minimum(y, (slope * hull(X)).to(y.device, y.dtype))

    return clipped


def quarter_turn(k: int) -> torch.Tensor:
    """`[3, 3]` float64: the turn by k·90° about +Y (`turn_about_y`'s convention, x' = cos·x + sin·z), its
    entries exactly 0 or ±1."""
    from rpg_cli.geometry.silhouette_poses import turn_about_y

    return turn_about_y(k * math.pi / 2).round()


def quarter_turn_index(resolution: int, k: int) -> torch.Tensor:
    """`[(R+1)^3]` flat `ij` indices into the grid of `grid_points(resolution, bounds)` (any bounds): entry i is
    the grid point R_kᵀ·X_i, where R_k = `quarter_turn(k)`, so that `grid.reshape(-1)[index]` samples the solid
    turned by k·90° (`turned`) at every grid point without decoding it again. The grid is symmetric about the
    origin, so a quarter turn about +Y permutes its points."""
    n = int(resolution) + 1
    i, j, l = torch.meshgrid(*(torch.arange(n),) * 3, indexing="ij")
    c = torch.stack((i, j, l), dim=-1).reshape(-1, 3).double() - (n - 1) / 2  # centred index = position / cell
    src = (c @ quarter_turn(k)).round().long() + (n - 1) // 2  # row vectors: X R = R_kᵀ X
    return (src[:, 0] * n + src[:, 1]) * n + src[:, 2]


def hull_fit(sdf_fn, hull, views, resolution: int, bounds: float, batch_size: int, slope: float = HULL_SLOPE
             ) -> dict[str, list[float]]:
    """How the solid `sdf_fn` fits the visual hull `hull` (`hull_field` of `views` = (masks, w2c, K)) under each
    quarter turn about +Y, k = 0..3, decoded once on a `resolution` grid over ±`bounds` (the turns permute it,
    `quarter_turn_index`):
    - `kept[k]`: the fraction of the turned solid's grid points (sdf > 0) inside the hull (1.0 when the field
      has no inside there), which decides whether the clip applies (`HULL_KEEP_MIN`);
    - `iou[k]`: the turned solid clipped to the hull (min(sdf, slope · hull)), meshed on that grid and seen
      through the views: the mean silhouette IoU against the masks (`silhouette_scores`; 0 without a surface),
      which picks the turn (`best_quarter_turn`) and scores `--candidates`."""
    from rpg_cli.mesh.marching import EmptySurfaceError, extract_mesh
    from rpg_cli.mesh.volume import decode_dense, grid_points

    n = int(resolution) + 1
    grid = decode_dense(sdf_fn, resolution, bounds=bounds, batch_size=batch_size).grid.reshape(-1)
    hull_grid = hull(grid_points(resolution, bounds)).reshape(-1).to(grid.dtype)
    masks, w2c, K = (torch.as_tensor(np.asarray(x)) for x in views)
    kept, iou = [], []
    for k in range(4):
        g = grid[quarter_turn_index(resolution, k)]
        inside = g > 0
        kept.append(float((hull_grid[inside] > 0).double().mean()) if bool(inside.any()) else 1.0)
        clipped = torch.minimum(g, slope * hull_grid).view(n, n, n)
        try:
            v, f = extract_mesh(clipped, bounds=bounds, level=0.0)
        except EmptySurfaceError:
            iou.append(0.0)
            continue
        iou.append(float(silhouette_scores(v, f, masks.bool(), w2c.double(), K.double()).mean()))
    return {"kept": kept, "iou": iou}


def best_quarter_turn(iou: list[float], kept: list[float], min_gain: float) -> int:
    """The quarter turn k (0..3) with the best silhouette IoU (`hull_fit`) among those that keep at least as much
    of the solid inside the hull as the solid as generated, when its IoU is at least `min_gain` above the
    unturned one; else 0 (the first of equals). A solid laid along the wrong axis gains on both counts once turned;
    a turn that only fills the silhouettes more while more of it spills out is a bulkier fit of cameras that
    cannot tell (an ellipsoid from wrongly solved views), not the solid's axis."""
    allowed = [i for i in range(4) if kept[i] >= kept[0]]
    k = max(allowed, key=lambda i: (iou[i], -i))
    return k if iou[k] >= iou[0] + min_gain else 0


def turned(sdf_fn, k: int):
    """`sdf_fn` of the solid turned by k·90° about +Y: X ↦ sdf(R_kᵀ X)."""
    if k % 4 == 0:
        return sdf_fn
    R = quarter_turn(k)

    def fn(X: torch.Tensor) -> torch.Tensor:
        return sdf_fn(X @ R.to(X.dtype))  # row vectors: X R = (Rᵀ Xᵀ)ᵀ

    return fn


def decoded_field(ctx: StageContext, z_scaled: torch.Tensor):
    """DiT-space latents `[T, C]` → (the VAE's SDF function of points `[..., 3]`, the decoder's batch size)."""
    from rpg_cli.mesh.budget import decode_batch_size

    model = ctx.shape_model()
    vae = model.vae
    dtype = next(vae.parameters()).dtype
    with torch.no_grad():
        tokens = vae.decode((z_scaled / float(model.scale_factor)).to(ctx.device, dtype)[None])
    # chunks of the grid sized to the free GPU memory on CUDA (8000 points on the CPU): same values either way
    cfg = vae.config
    batch = decode_batch_size(ctx.device, cfg.width // cfg.geo_decoder_downsample_ratio,
                              cfg.heads // cfg.geo_decoder_downsample_ratio, tokens.shape[1], tokens.element_size())
    return vae.sdf_fn(tokens), batch


def hull_turn(fn, field, params: Mapping[str, Any], batch: int, views) -> tuple[int, bool, dict[str, list[float]], int]:
    """How the solid `fn` meets the hull `field` of `views` (masks, w2c, K), with `params["hull_clip"]`'s settings ->
    (the quarter turn k about +Y it is turned by, whether it is clipped, `hull_fit`'s kept fractions and IoUs per
    turn, the check grid's resolution). The turn is `best_quarter_turn`'s where the clip applies (the turned solid
    keeps at least `keep_min` inside the hull), else 0: no clip, no turn, the solid stays as generated."""
    hc = params["hull_clip"]
    check = min(int(params["octree_resolution"]), int(hc["check_resolution"]))
    fit = hull_fit(fn, field, views, check, params["bounds"], batch, slope=float(hc["slope"]))
    k = best_quarter_turn(fit["iou"], fit["kept"], float(hc["turn_min_gain"]))
    clipped = fit["kept"][k] >= float(hc["keep_min"])
    return (k if clipped else 0), clipped, fit, check


def fitted_to_hull(fn, field, params: Mapping[str, Any], batch: int, views):
    """The solid `fn` turned by the quarter turn about +Y that fits the hull `field` of `views` (masks, w2c, K)
    best, then clipped to it (`params["hull_clip"]`'s settings; skipped when it would keep less than `keep_min`)
    -> (field function, clip report: kept fractions and silhouette IoUs per turn, those of the turn taken, the
    turn, whether it clipped; decoder queries; the clipped solid's IoU on the check grid, or None unclipped)."""
    hc = params["hull_clip"]
    k, clipped, fit, check = hull_turn(fn, field, params, batch, views)
    kept, iou = fit["kept"], fit["iou"]
    clip = {"hull_kept": round(kept[k], 4), "hull_kept_turns": [round(x, 4) for x in kept],
            "hull_iou": round(iou[k], 4), "hull_iou_turns": [round(x, 4) for x in iou],
            "hull_turn_deg": 90 * k, "hull_clipped": clipped}
    if clipped:
        fn = hull_clipped(turned(fn, k), field, slope=float(hc["slope"]))
    return fn, clip, (check + 1) ** 3, (iou[k] if clipped else None)


def latents_to_mesh(ctx: StageContext, z_scaled: torch.Tensor, params: Mapping[str, Any], hull=None):
    """DiT-space latents `[T, C]` → (vertices [V, 3], faces [F, 3], decoder queries, clip report). `hull`:
    (masks, w2c, K) of the views whose visual hull clips the field (`hull_clipped`, with the settings of
    `params["hull_clip"]`: first turned by the quarter turn about +Y that fits it to the hull,
    `best_quarter_turn`; skipped when it would keep less than `keep_min` of the solid), or None; the report
    gives the kept fractions (per quarter turn, and of the turn taken), the turn and whether it clipped."""
    from rpg_cli.mesh.marching import decimate, extract_mesh, remove_floaters
    from rpg_cli.mesh.volume import decode_dense, decode_hierarchical

    fn, batch = decoded_field(ctx, z_scaled)
    R = int(params["octree_resolution"])
    clip: dict[str, Any] = {}
    check_queries = 0
    if hull is not None:  # the settings are the stage's parameters (`params["hull_clip"]`, see `params`)
        field = hull_field(*hull, margin_px=float(params["hull_clip"]["margin_px"]))
        fn, clip, check_queries, _ = fitted_to_hull(fn, field, params, batch, hull)
    if params["hierarchical"]:
        vol = decode_hierarchical(fn, R, bounds=params["bounds"], level=params["level"], band=params.get("band", 0.95),
                                  batch_size=batch)
    else:
        vol = decode_dense(fn, R, bounds=params["bounds"], batch_size=batch)
    v, f = extract_mesh(vol.grid, bounds=params["bounds"], level=params["level"])
    if not params["keep_floaters"]:
        v, f = remove_floaters(v, f, keep=FLOATER_FRACTION)
    if params["max_faces"]:
        v, f = decimate(v, f, int(params["max_faces"]))
    return v, f, vol.num_queries + check_queries, clip


CANDIDATE_RESOLUTION = 32
"""The grid on which `--candidates` are meshed to be scored against the silhouettes (33³ decoder queries each)."""


def silhouette_scores(vertices: torch.Tensor, faces: torch.Tensor, masks: torch.Tensor, w2c: torch.Tensor,
                      K: torch.Tensor) -> torch.Tensor:
    """A mesh (vertices `[N, 3]`, faces `[F, 3]`) seen through cameras w2c `[V, 4, 4]`, K `[V, 3, 3]` (mask
    pixels) against the masks `[V, H, W]` -> `[V]` the silhouette IoU per view (0 where either is empty)."""
    from rpg_cli.color.weights import silhouette_iou
    from rpg_cli.render.raster import rasterize

    V, H, W = masks.shape
    out = torch.zeros(V, dtype=torch.float64)
    if faces.shape[0] == 0:
        return out
    for i in range(V):
        depth, _ = rasterize(vertices.float(), faces, K[i].float(), w2c[i].float(), W, H)
        out[i] = silhouette_iou(torch.isfinite(depth), masks[i].bool())
    return out


def candidate_scores(ctx: StageContext, z: torch.Tensor, params: Mapping[str, Any], views, hull=None):
    """Candidates' latents `[N, T, C]` -> (`[N]` mean silhouette IoU over the views, decoder queries): each
    solid as `latents_to_mesh` would mesh it (turned and clipped to `hull` where given), meshed on the
    `CANDIDATE_RESOLUTION` grid and seen through the views `(masks, w2c, K)` (`silhouette_scores`; for a
    clipped solid that is `hull_fit`'s score of the turn taken, on the check grid)."""
    from rpg_cli.mesh.marching import extract_mesh
    from rpg_cli.mesh.volume import decode_dense

    masks, w2c, K = (torch.as_tensor(np.asarray(x)) for x in views)
    field = hull_field(*hull, margin_px=float(params["hull_clip"]["margin_px"])) if hull is not None else None
    res = min(int(params["octree_resolution"]), CANDIDATE_RESOLUTION)
    scores, queries = [], 0
    for zi in z:
        fn, batch = decoded_field(ctx, zi)
        if field is not None:
            fn, _, q, score = fitted_to_hull(fn, field, params, batch, hull)
            queries += q
            if score is not None and res == min(int(params["octree_resolution"]),
                                                int(params["hull_clip"]["check_resolution"])):
                scores.append(score)  # the clipped solid, meshed on this very grid, already scored
                continue
        vol = decode_dense(fn, res, bounds=params["bounds"], batch_size=batch)
        queries += vol.num_queries
        v, f = extract_mesh(vol.grid, bounds=params["bounds"], level=params["level"])
        scores.append(float(silhouette_scores(v, f, masks.bool(), w2c.double(), K.double()).mean()))
    return torch.tensor(scores, dtype=torch.float64), queries


def fit_to_silhouettes(ctx: StageContext, z: torch.Tensor, params: Mapping[str, Any], views, fine_masks: np.ndarray,
                       seed: int) -> tuple[torch.Tensor, dict[str, Any], int]:
    """DiT-space latents `[T, C]`, the views (masks, w2c, K) and the segment stage's finer silhouette masks ->
    (the latents after `params["silhouette_fit"]`'s steps, report, decoder queries). The solid is first turned as
    `latents_to_mesh` would turn it (`hull_turn`; unturned where the clip would not apply,
    keeping less than `keep_min` of the solid: a sample that lost most of what the views show, a tripod without
    its legs, is the one the fit helps most, and `latents_to_mesh` decides the clip again afterwards). Each mask
    pixel's ray is sampled inside the visual hull of the finer masks (`hull_depth_interval`, the tolerance the
    reconstruction's points use), and `fit_latents` pulls the field up where a ray misses the solid. The rays of
    each step are drawn by a generator seeded with `seed` (deterministic)."""
    from rpg_cli.geometry.silhouette_fit import FitSettings, fit_latents, hull_ray_samples
    from rpg_cli.geometry.silhouette_poses import hull_depth_interval

    s = dict(params["silhouette_fit"])
    s.pop("version", None)
    settings = FitSettings(**s)
    hc = params["hull_clip"]
    fn, batch = decoded_field(ctx, z)
    field = hull_field(*views, margin_px=float(hc["margin_px"]))
    k, _, _, check = hull_turn(fn, field, params, batch, views)  # unturned where no clip would apply
    queries = (check + 1) ** 3
    masks, w2c, K = (torch.as_tensor(np.asarray(x)) for x in views)
    fine = torch.from_numpy(np.asarray(fine_masks, bool))
    unit = fine.shape[-1] / masks.shape[-1]
    z_in, z_out = hull_depth_interval(masks.bool(), w2c.double(), K.double(), margin_px=float(hc["margin_px"]) * unit,
                                      carve_masks=fine)
    rays = hull_ray_samples(masks.bool(), w2c, K, z_in, z_out, settings.samples, bound=float(params["bounds"]))
    rays = rays @ quarter_turn(k).float()  # the turned solid's field at X is the solid's at X R_k (`turned`)
    model = ctx.shape_model()
    vae = model.vae
    dtype = next(vae.parameters()).dtype
    scale = float(model.scale_factor)

    def values(zz: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        kv = vae.geo_decoder.keys_values(vae.decode((zz / scale).to(ctx.device, dtype)[None]))
        return vae.geo_decoder(X.to(ctx.device, torch.float32)[None], kv=kv)[0, :, 0].float().cpu()

    gen = torch.Generator().manual_seed(int(seed))
    z_fit, report = fit_latents(values, z.float(), rays, settings, gen)
    queries += settings.steps * min(settings.rays, rays.shape[0]) * settings.samples
    return z_fit, {**report, "turn_deg": 90 * k}, queries


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    z = torch.from_numpy(np.asarray(inputs["denoise"]["z_data"], np.float32))
    hull = views = None
    if params.get("hull_clip") or z.ndim == 3:
        rec = inputs["reconstruct"]
        views = (inputs["segment"]["recon_masks"], rec["w2c"], rec["intrinsics"])
        hull = views if params.get("hull_clip") else None
    chosen: dict[str, Any] = {}
    score_queries = 0
    if z.ndim == 3:  # `--candidates`: keep the sample that agrees best with the silhouettes (the first of equals)
        scores, score_queries = candidate_scores(ctx, z, params, views, hull=hull)
        best = int(torch.argmax(scores))  # argmax returns the first maximum
        chosen = {"candidate": best, "candidate_seed": int(ctx.params.seed) + best,
                  "candidate_iou": [round(float(x), 4) for x in scores]}
        z = z[best]
    fitted: dict[str, Any] = {}
    if params.get("silhouette_fit") and hull is not None:
        seed = int(ctx.params.seed) + int(chosen.get("candidate", 0))
        z, report, fit_queries = fit_to_silhouettes(ctx, z, params, hull, inputs["segment"]["silhouette_masks"], seed)
        fitted = {"silhouette_fit": report}
        score_queries += fit_queries
    v, f, queries, clip = latents_to_mesh(ctx, z, params, hull=hull)
    return StageOutput(
        arrays={"vertices": v.numpy().astype(np.float32), "faces": f.numpy().astype(np.int64)},
        meta={"decoder_queries": int(queries + score_queries), "faces": int(f.shape[0]), **clip, **chosen, **fitted},
    )
