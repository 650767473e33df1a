"""k-nearest-neighbour queries (scipy cKDTree) and the per-query confidence of method.md §3."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError


def _np32(x: torch.Tensor, name: str) -> np.ndarray:
    a = torch.as_tensor(x).detach().to(device="cpu", dtype=torch.float32).numpy()
    if not np.isfinite(a).all():
        raise InputError(f"{name}: contains NaN or infinite values")
    return a


def knn_indices(queries: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """[M, 3], [N, 3] -> LongTensor [M, min(k, N)]: indices into `points`, nearest first.

    Euclidean distance, exact (cKDTree); `k` is clipped to N.
    """
    check_shape(queries, "[M, 3]", "queries")
    check_shape(points, "[N, 3]", "points")
    if points.shape[0] == 0:
        raise InputError("points: empty point cloud")
    if int(k) < 1:
        raise InputError(f"k: must be >= 1, got {k}")
    kk = min(int(k), points.shape[0])
    q, p = _np32(queries, "queries"), _np32(points, "points")
    if q.shape[0] == 0:
        return torch.zeros((0, kk), dtype=torch.long)
    _, idx = cKDTree(p).query(q, k=kk)
    idx = np.asarray(idx, dtype=np.int64).reshape(q.shape[0], kk)
    return torch.from_numpy(idx)


def knn_mean_confidence(
    queries: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, k: int = 15
) -> torch.Tensor:
    """[M, 3], [N, 3], [N] -> [M] float32: mean confidence of each query's k nearest points of S.

    method.md §3: c_i = mean of `conf` over the 15 nearest points of the cloud S; `k` clipped to N.
    """
    check_shape(conf, "[N]", "conf")
    if conf.shape[0] != points.shape[0]:
        raise InputError(f"conf: length {conf.shape[0]} != number of points {points.shape[0]}")
    c = torch.as_tensor(conf).detach().to(device="cpu", dtype=torch.float32)
    if not bool(torch.isfinite(c).all()):
        raise InputError("conf: contains NaN or infinite values")
    idx = knn_indices(queries, points, k)
    return c[idx].mean(dim=1)
