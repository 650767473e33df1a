"""Crop boxes as image maps: the pixel affine of a `[x0, y0, x1, y1]` crop (ARCHITECTURE: image crop boxes).

A box is in original-image pixels (it may extend past the image = padding) and maps linearly onto the
output image: `u_out = (u_orig − x0) · W_out / (x1 − x0)`, likewise for v. Intrinsics follow as
`K_out = A @ K_orig`.
"""

from __future__ import annotations

import torch


def box_affine(box, out_w: int, out_h: int) -> torch.Tensor:
    """3×3 float64 map from original pixels to the output image of a crop box `[x0, y0, x1, y1]`."""
    x0, y0, x1, y1 = (float(b) for b in box)
    sx, sy = out_w / (x1 - x0), out_h / (y1 - y0)
    return torch.tensor([[sx, 0.0, -x0 * sx], [0.0, sy, -y0 * sy], [0.0, 0.0, 1.0]], dtype=torch.float64)
