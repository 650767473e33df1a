"""Exact farthest point sampling (FPS).

`farthest_point_sample(points [N, 3], k, start=0) -> idx [k]` returns exactly the indices of the
textbook algorithm: keep the running minimum squared distance `d` of every point to the chosen set,
then pick `argmax(d)` (ties broken by the lowest index, as `torch.argmax`). Squared distances are
float32 ``((x-cx)^2 + (y-cy)^2) + (z-cz)^2`` with separate, unfused, correctly rounded operations, so
the fast path, `farthest_point_sample_bruteforce` and any plain torch loop written with the same
formula produce bit-identical distances and therefore identical indices.

The fast path sorts the points along a Morton (Z-order) curve into blocks of `block` points and keeps
a bounding sphere (centre, radius) and the current maximum of `d` per block. A new centre c can only
lower `d` inside a block when |c − centre| < sqrt(max d) + radius, so the other blocks are skipped
(the bound is enlarged by a relative margin so float rounding can never skip a block that needs
updating). Work per step falls with the covering radius, so large clouds gain most (400k -> 2,048:
~0.45 s against ~2 s brute force; 81,920 -> 2,048: ~0.23 s against ~0.26 s, CPU time).

The per-step loop is sequential with many small operations, so it runs in NumPy (single-threaded,
about 1 µs per call instead of torch's ~5-10 µs and free of intra-op thread contention); tensors go in
and come out.
"""

from __future__ import annotations

import numpy as np
import torch

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError

_BLOCK = 256
_BRUTE_BELOW = 32768  # below this many points the plain loop has less per-step overhead
_MARGIN = 1e-4  # relative safety margin of the box-distance lower bound


def _check(points: torch.Tensor, k: int, start: int) -> np.ndarray:
    check_shape(points, "[N, 3]", "points")
    n = points.shape[0]
    if n == 0:
        raise InputError("points: empty point cloud")
    if not 1 <= int(k) <= n:
        raise InputError(f"k: must be in [1, {n}] (number of points), got {k}")
    if not 0 <= int(start) < n:
        raise InputError(f"start: must be in [0, {n - 1}], got {start}")
    p = torch.as_tensor(points).detach().to(device="cpu", dtype=torch.float32).numpy()
    if not np.isfinite(p).all():
        raise InputError("points: contains NaN or infinite values")
    return p


def _sqdist(pt: np.ndarray, c: np.ndarray, t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """[3, ...] coordinates first, [3], two [...] buffers -> t = squared distances (float32)."""
    np.subtract(pt[0], c[0], out=t)
    np.square(t, out=t)
    np.subtract(pt[1], c[1], out=u)
    np.square(u, out=u)
    t += u
    np.subtract(pt[2], c[2], out=u)
    np.square(u, out=u)
    t += u
    return t


def farthest_point_sample_bruteforce(points: torch.Tensor, k: int, start: int = 0) -> torch.Tensor:
    """[N, 3] -> LongTensor [k]: reference O(N·k) FPS, same result as `farthest_point_sample`."""
    p = _check(points, k, start)
    n, k = p.shape[0], int(k)
    pt = np.ascontiguousarray(p.T)
    d = np.full(n, np.inf, np.float32)
    t, u = np.empty(n, np.float32), np.empty(n, np.float32)
    idx = np.empty(k, np.int64)
    i = int(start)
    for s in range(k):
        idx[s] = i
        np.minimum(d, _sqdist(pt, pt[:, i], t, u), out=d)
        i = int(d.argmax())
    return torch.from_numpy(idx)


def _morton_order(p: np.ndarray) -> np.ndarray:
    """[N, 3] -> [N] permutation sorting the points along a 10-bit-per-axis Morton curve."""
    lo = p.min(0)
    ext = max(float((p.max(0) - lo).max()), 1e-12)
    q = np.clip(np.round((p - lo) / ext * 1023), 0, 1023).astype(np.int64)
    code = np.zeros(len(p), np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return np.argsort(code, kind="stable")


def farthest_point_sample(
    points: torch.Tensor, k: int, start: int = 0, block: int | None = None
) -> torch.Tensor:
    """[N, 3] -> LongTensor [k] on the CPU: exact FPS from index `start` (`idx[0] == start`).

    Identical to `farthest_point_sample_bruteforce` (ties to the lowest index); points are used as
    float32. As in the textbook loop, once every distinct location is chosen (k > number of distinct
    points) every d is 0 and the remaining picks are index 0 again, so indices repeat.
    `block` (points per pruning block) changes only the speed, never the result; None picks the
    brute force below 32,768 points (where it is faster) and blocks of 256 above.
    About 0.25 s for 81,920 -> 2,048 points on one CPU core (single-threaded).
    """
    p = _check(points, k, start)
    n, k = p.shape[0], int(k)
    if block is None:
        if n < _BRUTE_BELOW:
            return farthest_point_sample_bruteforce(points, k, start)
        block = _BLOCK
    if int(block) < 1:
        raise InputError(f"block: must be >= 1, got {block}")
    block = int(block)
    if n <= block:
        return farthest_point_sample_bruteforce(points, k, start)
    order = _morton_order(p)
    nb = -(-n // block)
    pad = nb * block - n
    # padded slots repeat the last point but carry d = -1, so they are never chosen
    order_p = np.concatenate([order, np.repeat(order[-1:], pad)])
    pts = p[order_p].reshape(nb, block, 3)
    orig = order_p.reshape(nb, block)
    pts_b = np.ascontiguousarray(pts.transpose(0, 2, 1))  # [nb, 3, block]
    p64 = pts.astype(np.float64)
    centre = 0.5 * (p64.min(1) + p64.max(1))  # [nb, 3] bounding-sphere centre and radius
    radius = np.sqrt(((p64 - centre[:, None]) ** 2).sum(-1)).max(1) * (1.0 + 1e-6) + 1e-12
    minus2c, centre2 = -2.0 * centre, (centre**2).sum(1)
    d = np.full((nb, block), np.inf, np.float32)
    d.reshape(-1)[n:] = -1.0
    bmax = np.full(nb, np.inf, np.float32)
    # a centre c can lower d in a block only if |c - centre| < sqrt(bmax) + radius: reach is the
    # square of that bound, enlarged by the margin (float32 distances are exact to ~1e-7 relative)
    reach = np.full(nb, np.inf)
    grow = 1.0 + _MARGIN
    idx = np.empty(k, np.int64)
    i = int(start)
    for s in range(k):
        idx[s] = i
        if s == k - 1:
            break
        c = p[i]
        c64 = c.astype(np.float64)
        dc2 = minus2c @ c64
        dc2 += centre2
        dc2 += c64 @ c64
        act = np.flatnonzero(dc2 < reach)
        if len(act):
            diff = pts_b[act]
            diff -= c[None, :, None]
            np.square(diff, out=diff)
            t = diff[:, 0]
            t += diff[:, 1]
            t += diff[:, 2]  # ((x-cx)^2 + (y-cy)^2) + (z-cz)^2, as the brute force
            da = d[act]
            np.minimum(da, t, out=da)
            d[act] = da
            bm = da.max(1)
            bmax[act] = bm
            r = np.sqrt(bm, dtype=np.float64)
            r += radius[act]
            r *= r
            r *= grow
            reach[act] = r
        b = int(bmax.argmax())
        m = bmax[b]
        row = d[b]
        if np.count_nonzero(bmax == m) == 1:
            if np.count_nonzero(row == m) == 1:
                i = int(orig[b, int(row.argmax())])
            else:  # ties inside the block
                i = int(orig[b][row == m].min())
        else:  # ties across blocks: lowest original index wins
            cand = np.flatnonzero(bmax == m)
            i = int(orig[cand][d[cand] == m].min())
    return torch.from_numpy(idx)
