"""The evaluation protocol: normalise, align, sample, measure (`inversion_and_eval.md` §5, method.md §6).

Protocol of `evaluate_meshes`:
1. GT: `N_gt` centres the bounding box of the GT mesh's referenced vertices and scales its longest side
   to 2 (the [-1, 1] frame). All metrics are computed in this normalised GT frame.
2. Samples: `samples` area-uniform points on each mesh (GT with `seed`, PRED with `seed + 1`, so that
   a mesh compared with itself is not matched point for point). A point-cloud PRED is used as is when it
   has at most `samples` points, otherwise a seeded random subset of `samples` points.
3. PRED placement:
   - `align=True`: PRED is normalised by its own `N_pred` (same rule), then aligned to the normalised GT
     by scaled ICP from 4 yaw starts about +Y (or the 24 cube rotations), keeping the start with the lowest
     symmetric mean distance (`rpg_cli.geometry.icp.align_multistart`); `similarity = S_icp · N_pred`.
   - `align=False`: `similarity = N_gt` (PRED is assumed to be in the GT's frame already).
4. Metrics (Chamfer-L1, its sum variant, precision/recall/F-score at `threshold`) on all samples.

NumPy in, NumPy out (float64): this module works on file-boundary data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.geometry.icp import align_multistart, apply_similarity, normalize_to_cube, similarity_scale
from rpg_cli.metrics.distance import WORKERS, build_tree, evaluate_points
from rpg_cli.metrics.sampling import sample_surface, subsample

# Viridis at 9 evenly spaced stops (matplotlib's published hex values), interpolated linearly.
VIRIDIS_LUT = np.array(
    [
        [68, 1, 84],
        [71, 45, 123],
        [59, 82, 139],
        [44, 114, 142],
        [33, 145, 140],
        [40, 174, 128],
        [94, 201, 98],
        [173, 220, 48],
        [253, 231, 37],
    ],
    dtype=np.float64,
)

JSON_KEYS = (
    "chamfer_l1",
    "chamfer_l1_sum",
    "precision",
    "recall",
    "fscore",
    "threshold",
    "samples",
    "aligned",
    "scale",
    "similarity",
)


@dataclass(frozen=True)
class EvalResult:
    """Metrics of one PRED/GT pair, in the normalised GT frame.

    similarity: `[4, 4]` applied to PRED: original PRED coordinates → normalised GT frame.
    scale: the uniform scale of `similarity`.
    gt_normalization: `[4, 4]` N_gt, original GT coordinates → normalised GT frame.
    pred_points, gt_points: `[n, 3]` the samples the metrics were computed on (normalised GT frame).
    samples: number of samples per mesh requested (a point-cloud PRED may have fewer).
    """

    chamfer_l1: float
    chamfer_l1_sum: float
    precision: float
    recall: float
    fscore: float
    threshold: float
    samples: int
    aligned: bool
    scale: float
    similarity: np.ndarray
    gt_normalization: np.ndarray = field(repr=False)
    pred_points: np.ndarray = field(repr=False)
    gt_points: np.ndarray = field(repr=False)
    align_error: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """Exactly `JSON_KEYS`, JSON-ready (similarity as a nested list of 4 rows)."""
        out = {k: getattr(self, k) for k in JSON_KEYS}
        out["similarity"] = (np.asarray(self.similarity, dtype=np.float64) + 0.0).tolist()  # no -0.0
        out["samples"] = int(self.samples)
        out["aligned"] = bool(self.aligned)
        out["threshold"] = float(self.threshold)
        out["scale"] = float(self.scale)
        return out


def _split(shape: Any, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(vertices [V, 3], faces [F, 3] or None) from a `(vertices, faces)` tuple or a bare `[N, 3]` array."""
    if isinstance(shape, tuple) and len(shape) == 2:
        v, f = shape
        f = None if f is None or np.asarray(f).size == 0 else np.asarray(f)
    else:
        v, f = shape, None
    v = np.asarray(v, dtype=np.float64)
    check_shape(v, "[V, 3]", f"{name}: vertices")
    if len(v) == 0:
        raise InputError(f"{name}: has no vertices")
    if not np.isfinite(v).all():
        raise InputError(f"{name}: vertices contain NaN or infinite values")
    return v, f


def _referenced(v: np.ndarray, f: np.ndarray | None) -> np.ndarray:
    if f is None:
        return v
    f = np.asarray(f, dtype=np.int64).ravel()
    if f.min() < 0 or f.max() >= len(v):
        return v  # sample_surface reports the bad indices
    used = np.zeros(len(v), dtype=bool)
    used[f] = True
    return v[used]


def evaluate_meshes(
    pred: Any,
    gt_mesh: Any,
    samples: int = 100_000,
    threshold: float = 0.1,
    align: bool = True,
    seed: int = 0,
    yaw_starts: int = 4,
    pred_name: str = "pred",
    gt_name: str = "gt",
) -> EvalResult:
    """Chamfer-L1 / F-score of a prediction against a ground-truth mesh (protocol in the module doc).

    Args:
        pred: `(vertices [V, 3], faces [F, 3])` mesh, or a point cloud: `[N, 3]` or `(points, None)`.
        gt_mesh: `(vertices [V, 3], faces [F, 3])`, F ≥ 1.
        samples: area-uniform samples per mesh.
        threshold: F-score distance τ in the normalised GT frame (longest side 2).
        align: fit a similarity by multi-start scaled ICP (True) or trust PRED's frame (False).
        seed: sampling / subsampling seed.
        yaw_starts: 4 (0/90/180/270° about +Y) or 24 (cube rotation group).
        pred_name, gt_name: how error messages name the inputs (e.g. file names).

    Raises:
        InputError: GT without faces, degenerate meshes, bad shapes, non-positive samples/threshold.
    """
    if int(samples) < 1:
        raise InputError(f"--samples: must be at least 1, got {samples}")
    if not threshold > 0:
        raise InputError(f"--threshold: must be positive, got {threshold}")
    gv, gf = _split(gt_mesh, gt_name)
    if gf is None:
        raise InputError(f"{gt_name}: ground truth must be a mesh with faces, got a point set")
    gt_pts, _ = sample_surface(gv, gf, samples, seed, name=gt_name)
    _, N_gt = normalize_to_cube(_referenced(gv, gf))
    gt_n = apply_similarity(N_gt, gt_pts)

    pv, pf = _split(pred, pred_name)
    if pf is None:
        pred_pts = subsample(pv, samples, seed + 1)
    else:
        pred_pts, _ = sample_surface(pv, pf, samples, seed + 1, name=pred_name)

    align_error = None
    if align:
        _, N_pred = normalize_to_cube(_referenced(pv, pf))
        S_icp, align_error = align_multistart(
            apply_similarity(N_pred, pred_pts), gt_n, yaw_starts=yaw_starts, up_axis=1, seed=seed
        )
        similarity = S_icp @ N_pred
    else:
        similarity = N_gt
    pred_n = apply_similarity(similarity, pred_pts)
    m = evaluate_points(pred_n, gt_n, threshold)
    return EvalResult(
        **m,
        threshold=float(threshold),
        samples=int(samples),
        aligned=bool(align),
        scale=similarity_scale(similarity),
        similarity=similarity,
        gt_normalization=N_gt,
        pred_points=pred_n,
        gt_points=gt_n,
        align_error=align_error,
    )


def error_per_vertex(pred_vertices: Any, gt_samples: Any, gt_surface_distance: Any = None) -> np.ndarray:
    """`[V]` error of each predicted vertex (method.md §6), in the units of the inputs.

    Args:
        pred_vertices: `[V, 3]` predicted vertices, already in the normalised GT frame.
        gt_samples: `[n, 3]` dense GT surface samples (same frame).
        gt_surface_distance: optional callable `points [V, 3] -> [V]` distance to the GT surface; default
            the distance to the nearest GT sample (an upper bound that tightens with n).

    error[v] = max(distance of v to the GT surface,
                   max distance from the GT samples whose nearest predicted vertex is v (0 if none)),
    so a vertex is also coloured by the GT parts it is responsible for but misses.
    """
    pv = np.asarray(pred_vertices, dtype=np.float64)
    gs = np.asarray(gt_samples, dtype=np.float64)
    check_shape(pv, "[V, 3]", "pred_vertices")
    check_shape(gs, "[n, 3]", "gt_samples")
    if len(pv) == 0 or len(gs) == 0:
        raise InputError("error_per_vertex: needs non-empty vertices and GT samples")
    if gt_surface_distance is None:
        d_surface, _ = build_tree(gs).query(pv, k=1, workers=WORKERS)
    else:
        d_surface = np.asarray(gt_surface_distance(pv), dtype=np.float64)
        check_shape(d_surface, f"[{len(pv)}]", "gt_surface_distance(pred_vertices)")
    d_back, owner = build_tree(pv).query(gs, k=1, workers=WORKERS)
    responsible = np.zeros(len(pv))
    np.maximum.at(responsible, owner, d_back)
    return np.maximum(d_surface, responsible)


def error_colormap(errors: Any, vmax: float = 0.1) -> np.ndarray:
    """`[V, 3]` uint8 viridis colours of `errors [V]` clipped to [0, vmax] (dark purple 0 → yellow vmax)."""
    e = np.asarray(errors, dtype=np.float64)
    if not vmax > 0:
        raise InputError(f"vmax: must be positive, got {vmax}")
    x = np.clip(np.nan_to_num(e, nan=vmax) / vmax, 0.0, 1.0) * (len(VIRIDIS_LUT) - 1)
    lo = np.minimum(np.floor(x).astype(np.int64), len(VIRIDIS_LUT) - 2)
    w = (x - lo)[..., None]
    rgb = (1 - w) * VIRIDIS_LUT[lo] + w * VIRIDIS_LUT[lo + 1]
    return np.round(rgb).astype(np.uint8)


def error_vertex_colors(
    result: EvalResult, pred_vertices: Any, vmax: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices in the normalised GT frame [V, 3], errors [V], uint8 colours [V, 3]) for PRED's vertices."""
    v_n = apply_similarity(result.similarity, np.asarray(pred_vertices, dtype=np.float64))
    err = error_per_vertex(v_n, result.gt_points)
    return v_n, err, error_colormap(err, vmax)
