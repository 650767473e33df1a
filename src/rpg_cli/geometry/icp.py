"""Similarity alignment of point sets: cube normalisation, Umeyama, scaled ICP, multi-start search.

Evaluation protocol (`inversion_and_eval.md` §5): predictions are aligned to the ground truth by scaled
point-to-point ICP initialised from 4 rotations about the up axis (+Y in the canonical frame).

Conventions:
- A similarity is a 4×4 matrix `S = [[s·R, t], [0, 0, 0, 1]]` acting on column vectors:
  `p' = s·R·p + t`; `apply_similarity(S, points [N, 3])` applies it to row-stacked points.
- NumPy in, NumPy out (float64). These functions sit at the evaluation boundary, on points loaded from
  files, and their engine is scipy's cKDTree; torch would only add copies.
- Deterministic: the only randomness is the seeded subsampling in `align_multistart`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError

WORKERS = -1  # cKDTree query threads: all cores


def _points(x: Any, name: str) -> np.ndarray:
    p = np.asarray(x, dtype=np.float64)
    check_shape(p, "[N, 3]", name)
    if len(p) < 3:
        raise InputError(f"{name}: need at least 3 points, got {len(p)}")
    if not np.isfinite(p).all():
        raise InputError(f"{name}: contains NaN or infinite values")
    return p


def apply_similarity(S: Any, points: Any) -> np.ndarray:
    """`[N, 3]` points mapped by the 4×4 (similarity or affine) matrix `S`: p' = S[:3, :3]·p + S[:3, 3]."""
    S = np.asarray(S, dtype=np.float64)
    check_shape(S, "[4, 4]", "S")
    p = np.asarray(points, dtype=np.float64)
    return p @ S[:3, :3].T + S[:3, 3]


def similarity_scale(S: Any) -> float:
    """The uniform scale s of a similarity `S [4, 4]` (cube root of det of its 3×3 block)."""
    return float(np.cbrt(np.linalg.det(np.asarray(S, dtype=np.float64)[:3, :3])))


def normalize_to_cube(points: Any) -> tuple[np.ndarray, np.ndarray]:
    """Centre the bounding box at the origin and scale its longest side to 2, i.e. into [-1, 1]³.

    Args:
        points: `[N, 3]`.

    Returns:
        `points' [N, 3]` and the similarity `S [4, 4]` with points' = apply_similarity(S, points)
        (no rotation: S = [[k·I, −k·c], [0, 1]], c the bbox centre, k = 2 / longest side).

    Raises:
        InputError: empty input, non-finite values, or a zero-size bounding box.
    """
    p = np.asarray(points, dtype=np.float64)
    check_shape(p, "[N, 3]", "points")
    if len(p) == 0 or not np.isfinite(p).all():
        raise InputError("points: need a non-empty, finite point set to normalise")
    lo, hi = p.min(axis=0), p.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0:
        raise InputError("points: bounding box has zero size (all points coincide)")
    k = 2.0 / extent
    S = np.eye(4)
    S[:3, :3] *= k
    S[:3, 3] = -k * 0.5 * (lo + hi)
    return apply_similarity(S, p), S


def umeyama(src: Any, dst: Any, with_scale: bool = True) -> np.ndarray:
    """Least-squares similarity `S [4, 4]` minimising Σ‖S(src_i) − dst_i‖² (Umeyama 1991).

    Args:
        src, dst: `[N, 3]` corresponding points (N ≥ 3, not all collinear for a unique rotation).
        with_scale: fit s (else s = 1, a rigid fit).

    The rotation is proper (det R = +1): the reflection case is fixed by the sign matrix E.
    """
    X = np.asarray(src, dtype=np.float64)
    Y = np.asarray(dst, dtype=np.float64)
    mx, my = X.mean(axis=0), Y.mean(axis=0)
    Xc, Yc = X - mx, Y - my
    var_x = float((Xc**2).sum(axis=1).mean())
    if not var_x > 0:
        raise InputError("source: points coincide; a similarity cannot be fitted")
    cov = Yc.T @ Xc / len(X)
    U, D, Vt = np.linalg.svd(cov)
    e = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        e[2] = -1.0
    R = (U * e) @ Vt
    s = float((D * e).sum() / var_x) if with_scale else 1.0
    S = np.eye(4)
    S[:3, :3] = s * R
    S[:3, 3] = my - s * R @ mx
    return S


def _axis_rotation(axis: int, angle: float) -> np.ndarray:
    """3×3 right-handed rotation by `angle` radians about coordinate axis `axis` (0 x, 1 y, 2 z)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def yaw_rotations(n: int = 4, up_axis: int = 1) -> np.ndarray:
    """`[n, 3, 3]` rotations by k·360°/n (k = 0..n−1) about the up axis (default 1 = +Y)."""
    if up_axis not in (0, 1, 2):
        raise InputError(f"up_axis: must be 0, 1 or 2, got {up_axis}")
    return np.stack([_axis_rotation(up_axis, 2 * np.pi * k / n) for k in range(n)])


def cube_rotations() -> np.ndarray:
    """`[24, 3, 3]` the rotation group of the cube: signed permutation matrices with det +1.

    The identity comes first.
    """
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.stack(out)


@dataclass(frozen=True)
class IcpResult:
    """Outcome of one scaled-ICP run.

    S: `[4, 4]` similarity source → target. rms: root-mean-square correspondence distance under S
    (over the pairs used, i.e. after trimming). chamfer: ½·(mean d(S·src→tgt) + mean d(tgt→S·src)),
    untrimmed. iterations: Umeyama updates accepted.
    """

    S: np.ndarray
    rms: float
    chamfer: float
    iterations: int


class _Matcher:
    """Correspondences of a similarity, from two KD-trees built once (target and untransformed source).

    Forward pairs (src_i, nearest target of S·src_i). With `symmetric`, also backward pairs
    (nearest source of S⁻¹·tgt_k, tgt_k): a similarity preserves nearest-neighbour order up to the
    factor s, so the source tree never needs rebuilding.
    """

    def __init__(self, src: np.ndarray, tgt: np.ndarray, symmetric: bool, trim: float):
        self.src, self.tgt, self.symmetric, self.trim = src, tgt, symmetric, trim
        self.tgt_tree = cKDTree(tgt)
        self.src_tree = cKDTree(src) if symmetric else None

    def _keep(self, d: np.ndarray) -> np.ndarray:
        if self.trim >= 1.0:
            return np.arange(len(d))
        k = max(3, int(round(self.trim * len(d))))
        return np.argpartition(d, k - 1)[:k]

    def __call__(self, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(src pairs [K, 3], tgt pairs [K, 3], rms over pairs, untrimmed symmetric chamfer)."""
        d_f, j = self.tgt_tree.query(apply_similarity(S, self.src), k=1, workers=WORKERS)
        keep = self._keep(d_f)
        a, b, d = [self.src[keep]], [self.tgt[j[keep]]], [d_f[keep]]
        chamfer = float(d_f.mean())
        if self.symmetric:
            s = similarity_scale(S)
            d_b, i = self.src_tree.query(apply_similarity(np.linalg.inv(S), self.tgt), k=1, workers=WORKERS)
            d_b = d_b * s
            keep_b = self._keep(d_b)
            a.append(self.src[i[keep_b]])
            b.append(self.tgt[keep_b])
            d.append(d_b[keep_b])
            chamfer = 0.5 * (chamfer + float(d_b.mean()))
        dd = np.concatenate(d)
        return np.concatenate(a), np.concatenate(b), float(np.sqrt((dd**2).mean())), chamfer


def _icp(
    matcher: _Matcher, init: np.ndarray, iters: int, tol: float, with_scale: bool
) -> IcpResult:
    S = np.asarray(init, dtype=np.float64)
    a, b, rms, chamfer = matcher(S)
    done = 0
    for _ in range(int(iters)):
        S_new = umeyama(a, b, with_scale=with_scale)
        a_new, b_new, rms_new, chamfer_new = matcher(S_new)
        if rms_new > rms:  # re-matching cannot increase the fitted residual unless trimming flips sets
            break
        improvement = rms - rms_new
        S, a, b, rms, chamfer = S_new, a_new, b_new, rms_new, chamfer_new
        done += 1
        if improvement < tol:
            break
    return IcpResult(S=S, rms=rms, chamfer=chamfer, iterations=done)


def scaled_icp(
    source: Any,
    target: Any,
    init: Any = None,
    iters: int = 50,
    tol: float = 1e-6,
    trim: float = 1.0,
    symmetric: bool = True,
    with_scale: bool = True,
) -> tuple[np.ndarray, float]:
    """Point-to-point ICP fitting a similarity (scale, rotation, translation) source → target.

    Args:
        source: `[N, 3]` points to move.
        target: `[M, 3]` points to reach (its KD-tree, and the source's, are built once).
        init: `[4, 4]` starting similarity (identity when None).
        iters: at most this many Umeyama updates.
        tol: stop when one update lowers the rms by less than this.
        trim: keep this fraction (0, 1] of the closest pairs per direction (1 = no trimming; < 1
            tolerates partial overlap).
        symmetric: also match every target point to its nearest moved source point (backward pairs),
            which stops the scale from shrinking onto part of the target. False = classic one-sided ICP.
        with_scale: fit the scale (False = rigid ICP).

    Each iteration matches pairs under the current S, then refits S from the *original* source points
    to their matches by Umeyama; an update that raises the rms is rejected.

    Returns:
        `S [4, 4]` (apply with `apply_similarity(S, source)`) and the rms correspondence distance under S.
    """
    src = _points(source, "source")
    tgt = _points(target, "target")
    if not 0 < trim <= 1:
        raise InputError(f"trim: must be in (0, 1], got {trim}")
    S0 = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    check_shape(S0, "[4, 4]", "init")
    res = _icp(_Matcher(src, tgt, symmetric, trim), S0, iters, tol, with_scale)
    return res.S, res.rms


def _subsample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """At most `n` rows of `points [N, 3]` (seeded, without replacement, original order kept)."""
    if len(points) <= n:
        return points
    idx = np.sort(np.random.default_rng(seed).choice(len(points), size=int(n), replace=False))
    return points[idx]


def _centred_start(R: np.ndarray, src: np.ndarray, tgt: np.ndarray, with_scale: bool) -> np.ndarray:
    """Similarity rotating `src` by R about its centroid, rescaled to `tgt`'s RMS radius, onto `tgt`'s centroid."""
    cs, ct = src.mean(axis=0), tgt.mean(axis=0)
    s = 1.0
    if with_scale:
        rs = np.sqrt(((src - cs) ** 2).sum(axis=1).mean())
        rt = np.sqrt(((tgt - ct) ** 2).sum(axis=1).mean())
        s = float(rt / rs) if rs > 0 else 1.0
    S = np.eye(4)
    S[:3, :3] = s * R
    S[:3, 3] = ct - s * R @ cs
    return S


def align_multistart(
    source: Any,
    target: Any,
    yaw_starts: int = 4,
    up_axis: int = 1,
    iters: int = 20,
    tol: float = 1e-5,
    trim: float = 1.0,
    max_points: int = 2500,
    probe_iters: int = 8,
    keep: int = 2,
    refine_points: int = 10000,
    refine_iters: int = 30,
    with_scale: bool = True,
    seed: int = 0,
) -> tuple[np.ndarray, float]:
    """Best scaled-ICP alignment of `source [N, 3]` onto `target [M, 3]` over several starting rotations.

    Args:
        yaw_starts: 4 → rotations by 0/90/180/270° about the up axis (the evaluation protocol);
            24 → the full rotation group of the cube (`cube_rotations`); any other n ≥ 1 → n equal yaw steps.
        up_axis: coordinate index of the up axis (1 = +Y, the canonical frame).
        iters, tol, trim, with_scale: as `scaled_icp`, for each start.
        max_points: seeded random subsample size of each set for the starts (speed).
        probe_iters, keep: every start runs `probe_iters` updates; only the `keep` lowest-error starts
            continue to `iters` (successive halving; keep ≥ number of starts disables the pruning).
        refine_points: subsample size for refining the winning start (`refine_iters` more updates);
            0 skips refinement.
        seed: seed of the subsampling.

    Each start rotates the source about its centroid, scales it to the target's RMS radius (both are
    similarity-equivariant for area-uniform samples) and puts it on the target's centroid; symmetric
    scaled ICP runs from there. The kept start is the one with the **lowest mean symmetric
    nearest-neighbour distance** ½·(mean d(S·src→tgt) + mean d(tgt→S·src)) on the subsamples, i.e. the
    Chamfer-L1 being minimised, not the ICP rms (which trimming can bias).

    Returns:
        `S [4, 4]` source → target and that error (on the refinement subsample when refined).
    """
    src_all = _points(source, "source")
    tgt_all = _points(target, "target")
    if yaw_starts == 24:
        rotations = cube_rotations()
    elif int(yaw_starts) >= 1:
        rotations = yaw_rotations(int(yaw_starts), up_axis)
    else:
        raise InputError(f"yaw_starts: must be a positive number of starts, got {yaw_starts}")
    src = _subsample(src_all, max_points, seed)
    tgt = _subsample(tgt_all, max_points, seed + 1)
    matcher = _Matcher(src, tgt, True, trim)
    probe = min(int(probe_iters), int(iters))
    runs = [_icp(matcher, _centred_start(R, src, tgt, with_scale), probe, tol, with_scale) for R in rotations]
    if iters > probe:  # successive halving: only the `keep` best starts run to `iters` updates
        runs = sorted(runs, key=lambda r: r.chamfer)[: max(1, int(keep))]
        runs = [_icp(matcher, r.S, iters - probe, tol, with_scale) for r in runs]
    best = min(runs, key=lambda r: r.chamfer)
    if refine_points > max_points and (len(src_all) > len(src) or len(tgt_all) > len(tgt)):
        src_r = _subsample(src_all, refine_points, seed + 2)
        tgt_r = _subsample(tgt_all, refine_points, seed + 3)
        best = _icp(_Matcher(src_r, tgt_r, True, trim), best.S, refine_iters, tol, with_scale)
    return best.S, best.chamfer
