"""Dense and hierarchical (coarse-to-fine) decoding of an SDF callable on the Hunyuan3D-2.1 grid.

Grid (reference §2.1, upstream `generate_dense_grid_points`): the box [-b, b]^3 (b = `bounds`, default
1.01) sampled with R + 1 points per axis, `axis = linspace(-b, b, R + 1)` in float32, `ij` indexing, so
`grid[i, j, k]` is the value at `(axis[i], axis[j], axis[k])`. R is the upstream `octree_resolution`: it
counts cells, the grid has (R + 1)^3 points. Presets: 196, 256 (default), 384 (upstream pipeline default).

Both decoders take any `sdf_fn(xyz [M, 3] float32) -> [M]` (positive inside, surface at `level`), e.g.
`ShapeVAE.sdf_fn(tokens)` or an analytic SDF, call it on at most `batch_size` points at a time and write into
one preallocated float32 grid, so R = 384 stays within a few hundred MB.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from rpg_cli.errors import InputError

SdfFn = Callable[[Tensor], Tensor]
RESOLUTIONS = (196, 256, 384)
"""Presets for the grid resolution R (cells per axis)."""
DEFAULT_BOUNDS = 1.01
DEFAULT_BATCH = 8000
"""Upstream pipeline `num_chunks`."""


@dataclasses.dataclass(frozen=True)
class Volume:
    """A decoded grid. `grid [R+1, R+1, R+1]` float32 over [-bounds, bounds]^3 (`ij` indexing).

    `num_queries` counts the points passed to `sdf_fn`; `resolution` is R (cells per axis).
    """

    grid: Tensor
    bounds: float
    num_queries: int

    @property
    def resolution(self) -> int:
        return self.grid.shape[0] - 1


def grid_axis(resolution: int, bounds: float = DEFAULT_BOUNDS) -> Tensor:
    """`[R + 1]` float32 coordinates of one grid axis, bit-identical to `np.linspace(-b, b, R + 1, dtype=float32)`.

    Computed in float64 as `start + i * step` with the last point set to `stop`, then cast (numpy's recipe).
    """
    if int(resolution) < 1:
        raise InputError(f"resolution: must be a positive number of cells, got {resolution}")
    if not bounds > 0:
        raise InputError(f"bounds: must be positive, got {bounds}")
    n = int(resolution) + 1
    step = (2.0 * bounds) / (n - 1)
    axis = torch.arange(n, dtype=torch.float64) * step - bounds
    axis[-1] = bounds
    return axis.to(torch.float32)


def grid_points(resolution: int, bounds: float = DEFAULT_BOUNDS) -> Tensor:
    """All grid points `[(R+1)^3, 3]` float32, flattened in `ij` order (x slowest). Small R only."""
    a = grid_axis(resolution, bounds)
    return torch.stack(torch.meshgrid(a, a, a, indexing="ij"), dim=-1).reshape(-1, 3)


def _points_at(axis: Tensor, flat: Tensor) -> Tensor:
    """Flat `ij` indices `[M]` into an `(n, n, n)` grid -> coordinates `[M, 3]`."""
    n = axis.shape[0]
    # index_select, not axis[idx]: advanced indexing is ~100x slower on the CPU build
    return torch.stack((axis.index_select(0, flat // (n * n)), axis.index_select(0, (flat // n) % n),
                        axis.index_select(0, flat % n)), dim=-1)


def _evaluate(sdf_fn: SdfFn, axis: Tensor, flat: Tensor, out: Tensor, batch_size: int) -> None:
    """Write `sdf_fn` at the flat indices `flat` into the flat float32 view `out`, `batch_size` at a time."""
    for s in range(0, flat.shape[0], batch_size):
        idx = flat[s:s + batch_size]
        values = sdf_fn(_points_at(axis, idx))
        if values.shape != idx.shape:
            raise InputError(f"sdf_fn: must map [M, 3] to [M], got {list(values.shape)} for M={idx.shape[0]}")
        out.index_copy_(0, idx, values.detach().to(device=out.device, dtype=torch.float32))


def _check_batch(batch_size: int) -> int:
    if int(batch_size) < 1:
        raise InputError(f"batch_size: must be >= 1, got {batch_size}")
    return int(batch_size)


def decode_dense(sdf_fn: SdfFn, resolution: int = 256, bounds: float = DEFAULT_BOUNDS,
                 batch_size: int = DEFAULT_BATCH) -> Volume:
    """Evaluate `sdf_fn` at every grid point (upstream `VanillaVolumeDecoder`).

    Returns a `Volume` with `grid [R+1, R+1, R+1]` float32 and `num_queries = (R+1)^3`. Points are generated
    per batch from flat indices, so memory is the output grid plus one batch.
    """
    batch_size = _check_batch(batch_size)
    axis = grid_axis(resolution, bounds)
    n = axis.shape[0]
    grid = torch.empty(n * n * n, dtype=torch.float32)
    for s in range(0, grid.shape[0], batch_size):
        flat = torch.arange(s, min(s + batch_size, grid.shape[0]))
        _evaluate(sdf_fn, axis, flat, grid, batch_size)
    return Volume(grid.view(n, n, n), float(bounds), n * n * n)


def resolution_ladder(resolution: int, min_resolution: int = 63) -> list[int]:
    """Coarse-to-fine resolutions (upstream `HierarchicalVolumeDecoding`): halve R while >= min, reverse.

    256 -> [64, 128, 256]; 384 -> [96, 192, 384]; 196 -> [98, 196]; R < min_resolution -> [R].
    """
    r = int(resolution)
    ladder = [r] if r < min_resolution else []
    while r >= min_resolution:
        ladder.append(r)
        r //= 2
    return ladder[::-1]


def _dilate(mask: Tensor, steps: int) -> Tensor:
    """Grow a bool `[n, n, n]` mask by `steps` voxels (3x3x3 box each step)."""
    for _ in range(max(steps, 0)):
        for dim in range(3):  # a box dilation is separable: one 3-wide max per axis
            grown = mask.clone()
            m = mask.shape[dim] - 1
            grown.narrow(dim, 1, m).logical_or_(mask.narrow(dim, 0, m))
            grown.narrow(dim, 0, m).logical_or_(mask.narrow(dim, 1, m))
            mask = grown
    return mask


def near_surface_mask(grid: Tensor, level: float = 0.0, band: float | None = 0.95) -> Tensor:
    """Bool `[n, n, n]`: points whose sign (of value - level) differs from a 6-neighbour, or |value - level| < band.

    `band=None` uses the sign test alone. Upstream uses band 0.95 on VAE logits.
    """
    inside = grid > level
    mask = torch.zeros_like(inside)
    for dim in range(3):
        a = inside.narrow(dim, 1, inside.shape[dim] - 1)
        b = inside.narrow(dim, 0, inside.shape[dim] - 1)
        change = a != b
        mask.narrow(dim, 1, mask.shape[dim] - 1).logical_or_(change)
        mask.narrow(dim, 0, mask.shape[dim] - 1).logical_or_(change)
    if band is not None:
        mask |= (grid - level).abs() < band
    return mask


def decode_hierarchical(sdf_fn: SdfFn, resolution: int = 256, bounds: float = DEFAULT_BOUNDS,
                        batch_size: int = DEFAULT_BATCH, level: float = 0.0, band: float | None = 0.95,
                        min_resolution: int = 63, dilation: int = 1) -> Volume:
    """Coarse-to-fine decoding (FlashVDM idea, reference §2.3); same grid and output as `decode_dense`.

    1. Decode the coarsest level of `resolution_ladder(resolution, min_resolution)` densely.
    2. At each finer level: mark the current level's points near the surface (`near_surface_mask`: sign
       change against a 6-neighbour or |value - level| < band), grow the mask by `dilation` voxels, carry it
       to the finer grid (nearest point), grow it by `dilation` fine voxels, and decode only marked points.
       Points that coincide with already decoded coarse points (R_fine = 2 R_coarse, even indices) reuse
       those values. Every other point gets the trilinear interpolation of the coarser grid, which has the
       correct sign away from the surface (no surface passes there at the coarse scale).
    Returns a `Volume` with `grid [R+1]^3` float32 (dense, no NaN) and the number of `sdf_fn` queries.
    `band` is in the field's units: 0.95 suits VAE logits (upstream); for a metric SDF use a few coarse
    cell sizes (or None). Surface details thinner than a coarse cell can be missed, as upstream.
    """
    batch_size = _check_batch(batch_size)
    ladder = resolution_ladder(resolution, min_resolution)
    coarse = decode_dense(sdf_fn, ladder[0], bounds, batch_size)
    grid, queries = coarse.grid, coarse.num_queries
    for prev, r in zip(ladder[:-1], ladder[1:]):
        mask = _dilate(near_surface_mask(grid, level, band), dilation)
        n = r + 1
        axis = grid_axis(r, bounds)
        # carry the mask to the finer grid: fine point i -> nearest coarse point round(i * prev / r)
        near = torch.round(torch.arange(n, dtype=torch.float64) * prev / r).long()
        fine_mask = mask.index_select(0, near).index_select(1, near).index_select(2, near)
        fine_mask = _dilate(fine_mask, dilation)
        fine = F.interpolate(grid[None, None], size=(n, n, n), mode="trilinear", align_corners=True)[0, 0]
        fine = fine.contiguous()
        if r == 2 * prev:  # reuse the exact coarse values on the shared points
            fine[::2, ::2, ::2] = grid
            fine_mask[::2, ::2, ::2] = False
        flat = torch.nonzero(fine_mask.reshape(-1)).squeeze(1)
        _evaluate(sdf_fn, axis, flat, fine.view(-1), batch_size)
        grid, queries = fine, queries + int(flat.shape[0])
    return Volume(grid, float(bounds), queries)
