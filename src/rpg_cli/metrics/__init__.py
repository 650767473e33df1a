"""Evaluation metrics: surface sampling, Chamfer-L1 / F-score, the evaluation protocol, error colouring.

A flat namespace (STYLE: point-cloud-utils): `from rpg_cli.metrics import chamfer_l1, evaluate_meshes`.
"""

from rpg_cli.metrics.distance import (
    chamfer_l1,
    chamfer_l1_sum,
    evaluate_points,
    nearest_distances,
    precision_recall_fscore,
)
from rpg_cli.metrics.evaluate import (
    EvalResult,
    error_colormap,
    error_per_vertex,
    error_vertex_colors,
    evaluate_meshes,
)
from rpg_cli.metrics.sampling import face_areas, sample_surface, subsample

__all__ = [
    "EvalResult",
    "chamfer_l1",
    "chamfer_l1_sum",
    "error_colormap",
    "error_per_vertex",
    "error_vertex_colors",
    "evaluate_meshes",
    "evaluate_points",
    "face_areas",
    "nearest_distances",
    "precision_recall_fscore",
    "sample_surface",
    "subsample",
]
