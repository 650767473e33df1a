"""Chamfer-L1 and F-score between point sets (`inversion_and_eval.md` §4–§5).

Definitions (P = prediction samples, G = ground-truth samples, distances Euclidean, unsquared):
  d_{P→G}(p) = min_g ‖p − g‖,  d_{G→P}(g) = min_p ‖g − p‖
  chamfer_l1     = ½·(mean_g d_{G→P} + mean_p d_{P→G})     (OccNet "Chamfer-L1", the reported CD)
  chamfer_l1_sum =     mean_g d_{G→P} + mean_p d_{P→G}
  precision = frac(d_{P→G} < τ), recall = frac(d_{G→P} < τ), F = 2PR / (P + R)  (0 when P + R = 0)

NumPy in (float64), Python floats out; nearest neighbours by scipy's cKDTree.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError

WORKERS = -1  # cKDTree query threads: all cores


def _points(x: Any, name: str) -> np.ndarray:
    p = np.asarray(x, dtype=np.float64)
    check_shape(p, "[N, 3]", name)
    if len(p) == 0:
        raise InputError(f"{name}: point set is empty")
    if not np.isfinite(p).all():
        raise InputError(f"{name}: contains NaN or infinite values")
    return p


def build_tree(points: np.ndarray) -> cKDTree:
    """cKDTree of `points [M, 3]` (scipy defaults; unbalanced trees build faster but query slower here)."""
    return cKDTree(points)


def nearest_distances(a: Any, b: Any, tree: cKDTree | None = None) -> np.ndarray:
    """`[N]` Euclidean distance from each point of `a [N, 3]` to its nearest point of `b [M, 3]`.

    `tree` may pass a prebuilt `cKDTree(b)` to avoid rebuilding it.
    """
    pa = _points(a, "a")
    if tree is None:
        tree = build_tree(_points(b, "b"))
    d, _ = tree.query(pa, k=1, workers=WORKERS)
    return d


def _both(pred_pts: Any, gt_pts: Any) -> tuple[np.ndarray, np.ndarray]:
    """(d_{P→G} [N], d_{G→P} [M])."""
    p = _points(pred_pts, "pred_pts")
    g = _points(gt_pts, "gt_pts")
    return nearest_distances(p, g), nearest_distances(g, p)


def chamfer_l1(pred_pts: Any, gt_pts: Any) -> float:
    """½·(mean d(gt→pred) + mean d(pred→gt)) for `pred_pts [N, 3]`, `gt_pts [M, 3]`."""
    d_pg, d_gp = _both(pred_pts, gt_pts)
    return 0.5 * (float(d_gp.mean()) + float(d_pg.mean()))


def chamfer_l1_sum(pred_pts: Any, gt_pts: Any) -> float:
    """mean d(gt→pred) + mean d(pred→gt) for `pred_pts [N, 3]`, `gt_pts [M, 3]`."""
    d_pg, d_gp = _both(pred_pts, gt_pts)
    return float(d_gp.mean()) + float(d_pg.mean())


def _prf(d_pg: np.ndarray, d_gp: np.ndarray, tau: float) -> tuple[float, float, float]:
    if not tau > 0:
        raise InputError(f"threshold: must be positive, got {tau}")
    precision = float((d_pg < tau).mean())
    recall = float((d_gp < tau).mean())
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return precision, recall, fscore


def precision_recall_fscore(pred_pts: Any, gt_pts: Any, tau: float = 0.1) -> tuple[float, float, float]:
    """(precision, recall, F-score) at distance threshold `tau` (strict `<`)."""
    return _prf(*_both(pred_pts, gt_pts), tau)


def evaluate_points(pred_pts: Any, gt_pts: Any, tau: float = 0.1) -> dict[str, float]:
    """All metrics from one pair of nearest-neighbour queries.

    Returns exactly the keys `chamfer_l1, chamfer_l1_sum, precision, recall, fscore` (Python floats).
    """
    d_pg, d_gp = _both(pred_pts, gt_pts)
    precision, recall, fscore = _prf(d_pg, d_gp, tau)
    acc, comp = float(d_pg.mean()), float(d_gp.mean())
    return {
        "chamfer_l1": 0.5 * (acc + comp),
        "chamfer_l1_sum": acc + comp,
        "precision": precision,
        "recall": recall,
        "fscore": fscore,
    }
