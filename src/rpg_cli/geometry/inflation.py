"""A closed surface from one silhouette: the mask inflated into a tube-and-blob solid ("Teddy", Igarashi,
Matsuoka & Tanaka, SIGGRAPH 1999; the local-thickness form of Hildebrand & Rüegsegger, J. Microsc. 1997).

One view's visual hull is the whole cone of its mask; it bounds nothing along the rays. The inflation is the
single-view stand-in: every part of the silhouette is given the round cross-section of the largest disc that
fits it there. With D(p) the distance of pixel p to the mask's boundary and M(p) the local thickness (the
radius of the largest inscribed disc that contains p), p sees a sphere of radius M through the disc's centre,
whose half-thickness along the ray at p is

    h(p) = √(D · (2M − D))

(a disc inflates to a ball, a strip of width w to a cylinder of radius w/2, and a thin limb stays thin where a
global radius would make it as fat as the body). The surface is symmetric about the plane through the origin
facing the camera (the framed object's centre): front sheet at camera depth d − h, back sheet at d + h, both on
the pixel's ray, so the solid's silhouette from that camera is the mask exactly. Pure numpy / torch (scipy
for the distance transforms); deterministic.
"""

from __future__ import annotations

import numpy as np
import torch

from rpg_cli.checks import check_shape


def local_thickness(mask: np.ndarray, levels: int = 32, smooth: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """mask `[H, W]` bool -> (D, M) float64 `[H, W]` in pixels: D the distance of each mask pixel's centre to
    the nearest background pixel's edge (0.5 on the rim), M the local thickness (radius of the largest disc of
    centre q and radius D(q) that contains the pixel), both 0 outside the mask.

    M is computed over `levels` radii r (geometric from 0.5 to max D, descending): the pixels covered by the
    discs of radius r about every q with D(q) ≥ r take M = r if no larger r covered them, a quantisation of at
    most one level (≤ 12 % at 32 levels), then smoothed over the mask by a Gaussian of `smooth` pixels
    (normalised by the mask's own blur, so the rim is not pulled to zero) and kept ≥ D."""
    from scipy.ndimage import distance_transform_edt

    mask = np.asarray(mask, bool)
    check_shape(mask, "[H, W]", "mask")
    D = np.where(mask, distance_transform_edt(mask) - 0.5, 0.0)
    M = np.zeros_like(D)
    dmax = float(D.max())
    if dmax <= 0.0:
        return D, M
    for r in np.geomspace(dmax, 0.5, levels) if dmax > 0.5 else [dmax]:
        centres = D >= r - 1e-9
        near = distance_transform_edt(~centres) <= r + 1.0  # within r (+ a pixel) of a centre of radius ≥ r
        M = np.where((M == 0.0) & near & mask, r, M)
    M = np.where(mask & (M == 0.0), D, M)
    if smooth > 0:  # the levels' steps would terrace the surface: average M over the mask (normalised)
        from scipy.ndimage import gaussian_filter

        w = gaussian_filter(mask.astype(np.float64), smooth)
        M = np.where(mask, gaussian_filter(M, smooth) / np.maximum(w, 1e-12), 0.0)
    return D, np.maximum(M, D)


def inflate_silhouette(mask: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor, depth: float
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The inflated solid of one view's mask, as two point maps on the pixels' rays.

    mask `[H, W]` bool, w2c `[4, 4]` (OpenCV, camera-from-world), K `[3, 3]` (the mask's pixels), `depth` the
    camera-space depth of the mid plane (the distance to the object's centre) -> (front `[H, W, 3]`, back
    `[H, W, 3]` float32 world points, half-thickness h `[H, W]` float32 in world units), zeros outside the
    mask. h is measured along the optical axis with the pixel size of the mid plane (depth / focal)."""
    check_shape(mask, "[H, W]", "mask")
    check_shape(w2c, "[4, 4]", "w2c")
    check_shape(K, "[3, 3]", "K")
    H, W = mask.shape
    m = mask.bool().cpu().numpy()
    D, M = local_thickness(m)
    h_px = np.sqrt(np.clip(D * (2.0 * M - D), 0.0, None))
    K = K.double()
    pixel = depth / float(torch.sqrt(K[0, 0] * K[1, 1]))
    h = torch.from_numpy(h_px) * pixel
    rows, cols = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5, torch.arange(W, dtype=torch.float64) + 0.5,
                                indexing="ij")
    ray = torch.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], torch.ones(H, W, dtype=torch.float64)], -1)
    R, t = w2c[:3, :3].double(), w2c[:3, 3].double()
    inside = torch.from_numpy(m)

    def sheet(z: torch.Tensor) -> torch.Tensor:
        cam = ray * z[..., None]
        world = (cam - t) @ R  # R^T (x - t), row vectors
        return torch.where(inside[..., None], world, torch.zeros_like(world)).float()

    front, back = sheet(depth - h), sheet(depth + h)
    return front, back, torch.where(inside, h, torch.zeros_like(h)).float()
