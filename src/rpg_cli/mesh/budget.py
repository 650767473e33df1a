"""How many grid points one call of the SDF decoder gets: fixed on the CPU, sized to the free memory on CUDA."""

from __future__ import annotations

import torch

from rpg_cli.mesh.volume import DEFAULT_BATCH

MIN_BATCH = 1024
MAX_BATCH = 1 << 21


def decode_batch_size(
    device: str | torch.device,
    width: int,
    heads: int,
    tokens: int,
    dtype_bytes: int,
    fraction: float = 0.5,
    free_bytes: int | None = None,
) -> int:
    """Points per `sdf_fn` call.

    CPU: `DEFAULT_BATCH` (8000, upstream's `num_chunks`). CUDA: as many points as fit in `fraction` of the
    free device memory (`free_bytes`, default `torch.cuda.mem_get_info`), at an estimated
    `(12·width + heads·tokens)·dtype_bytes` per point: the geometry decoder's activations (query
    projection, q, attention output, the 4× MLP) plus the attention scores in case the kernel
    materialises them; clamped to [1024, 2²¹].
    """
    dev = torch.device(device)
    if dev.type != "cuda":
        return DEFAULT_BATCH
    if free_bytes is None:
        free_bytes, _total = torch.cuda.mem_get_info(dev)
    per_point = (12 * int(width) + int(heads) * int(tokens)) * int(dtype_bytes)
    n = int(fraction * free_bytes) // max(per_point, 1)
    return max(MIN_BATCH, min(MAX_BATCH, n))
