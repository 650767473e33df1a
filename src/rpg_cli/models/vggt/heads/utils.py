"""Matches facebookresearch/vggt/vggt/heads/utils.py@e569633.

Sinusoidal UV position embedding of the DPT heads (no parameters).
"""

from __future__ import annotations

import torch


def create_uv_grid(width: int, height: int, aspect_ratio: float | None = None,
                   dtype: torch.dtype = torch.float32, device: torch.device | None = None) -> torch.Tensor:
    """`[height, width, 2]` (u, v): centres spanning ±ar/√(ar²+1) horizontally and ±1/√(ar²+1) vertically."""
    ar = float(width) / float(height) if aspect_ratio is None else aspect_ratio
    diag = (ar ** 2 + 1.0) ** 0.5
    span_x, span_y = ar / diag, 1.0 / diag
    xs = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, steps=width,
                        dtype=dtype, device=device)
    ys = torch.linspace(-span_y * (height - 1) / height, span_y * (height - 1) / height, steps=height,
                        dtype=dtype, device=device)
    uu, vv = torch.meshgrid(xs, ys, indexing="xy")
    return torch.stack((uu, vv), dim=-1)


def make_sincos_pos_embed(embed_dim: int, pos: torch.Tensor, omega_0: float = 100) -> torch.Tensor:
    """`pos [M]` -> `[M, embed_dim]` = [sin(pos·ω_k), cos(pos·ω_k)], ω_k = omega_0^(-k/(embed_dim/2)); float64 inside."""
    wide = torch.float32 if pos.device.type == "mps" else torch.float64
    omega = torch.arange(embed_dim // 2, dtype=wide, device=pos.device) / (embed_dim / 2.0)
    omega = 1.0 / omega_0 ** omega
    angles = pos.reshape(-1).to(wide)[:, None] * omega[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1).float()


def position_grid_to_embed(pos_grid: torch.Tensor, embed_dim: int, omega_0: float = 100) -> torch.Tensor:
    """`[H, W, 2]` -> `[H, W, embed_dim]`: first half encodes u, second half v."""
    h, w, g = pos_grid.shape
    flat = pos_grid.reshape(-1, g)
    emb = torch.cat([make_sincos_pos_embed(embed_dim // 2, flat[:, 0], omega_0),
                     make_sincos_pos_embed(embed_dim // 2, flat[:, 1], omega_0)], dim=-1)
    return emb.view(h, w, embed_dim)
