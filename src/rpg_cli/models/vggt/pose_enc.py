"""Matches facebookresearch/vggt/vggt/utils/pose_enc.py@e569633 and vggt/utils/rotation.py@e569633 (no parameters).

The 9-value `absT_quaR_FoV` camera encoding and its conversion to/from extrinsics and intrinsics.

Conventions: extrinsics are camera-from-world `[R | t]` with OpenCV camera axes (x right, y down,
z forward); quaternions are XYZW (scalar last); encoding = [t (3), q (4), fov_h, fov_w] in radians;
intrinsics in pixels of an image of size (H, W), principal point at (W/2, H/2) when decoding.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch.nn import functional as F


def quat_to_mat(quaternions: torch.Tensor) -> torch.Tensor:
    """`[..., 4]` XYZW (any norm; the 2/|q|² factor normalises) -> rotation `[..., 3, 3]`."""
    i, j, k, r = torch.unbind(quaternions, -1)
    two_s = 2.0 / (quaternions * quaternions).sum(-1)
    o = torch.stack((
        1 - two_s * (j * j + k * k), two_s * (i * j - k * r), two_s * (i * k + j * r),
        two_s * (i * j + k * r), 1 - two_s * (i * i + k * k), two_s * (j * k - i * r),
        two_s * (i * k - j * r), two_s * (j * k + i * r), 1 - two_s * (i * i + j * j),
    ), -1)
    return o.reshape(quaternions.shape[:-1] + (3, 3))


def _sqrt_positive_part(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x > 0, torch.sqrt(torch.clamp(x, min=0)), torch.zeros_like(x))


def mat_to_quat(matrix: torch.Tensor) -> torch.Tensor:
    """Rotation `[..., 3, 3]` -> unit quaternion `[..., 4]` XYZW with non-negative scalar part.

    Picks the best-conditioned of the four candidate formulas (largest |component|).
    """
    if matrix.shape[-2:] != (3, 3):
        raise ValueError(f"Invalid rotation matrix shape {tuple(matrix.shape)}")
    batch = matrix.shape[:-2]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = torch.unbind(matrix.reshape(batch + (9,)), dim=-1)
    q_abs = _sqrt_positive_part(torch.stack([
        1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], dim=-1))
    # candidates in (r, i, j, k) order, one per row
    cand = torch.stack([
        torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
    ], dim=-2)
    floor = torch.tensor(0.1, dtype=q_abs.dtype, device=q_abs.device)
    cand = cand / (2.0 * q_abs[..., None].max(floor))
    pick = F.one_hot(q_abs.argmax(dim=-1), num_classes=4).to(cand.dtype)
    rijk = (cand * pick[..., None]).sum(dim=-2)
    q = rijk[..., [1, 2, 3, 0]]
    return torch.where(q[..., 3:4] < 0, -q, q)


def extri_intri_to_pose_encoding(extrinsics: torch.Tensor, intrinsics: torch.Tensor,
                                 image_size_hw: Sequence[int], pose_encoding_type: str = "absT_quaR_FoV"
                                 ) -> torch.Tensor:
    """extrinsics `[B, S, 3, 4]` camera-from-world, intrinsics `[B, S, 3, 3]` -> encoding `[B, S, 9]` float32.

    fov_h = 2·atan((H/2)/fy), fov_w = 2·atan((W/2)/fx); the principal point is not encoded.
    """
    if pose_encoding_type != "absT_quaR_FoV":
        raise NotImplementedError(f"pose encoding {pose_encoding_type}")
    rot, t = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    quat = mat_to_quat(rot)
    h, w = (float(v) for v in image_size_hw)
    fov_h = 2 * torch.atan((h / 2) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((w / 2) / intrinsics[..., 0, 0])
    return torch.cat([t, quat, fov_h[..., None], fov_w[..., None]], dim=-1).float()


def pose_encoding_to_extri_intri(pose_encoding: torch.Tensor, image_size_hw: Sequence[int] | None = None,
                                 pose_encoding_type: str = "absT_quaR_FoV", build_intrinsics: bool = True
                                 ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """encoding `[..., 9]` -> (extrinsics `[..., 3, 4]` camera-from-world, intrinsics `[..., 3, 3]` or None).

    fx = (W/2)/tan(fov_w/2), fy = (H/2)/tan(fov_h/2), cx = W/2, cy = H/2 (float32).
    """
    if pose_encoding_type != "absT_quaR_FoV":
        raise NotImplementedError(f"pose encoding {pose_encoding_type}")
    t, quat = pose_encoding[..., :3], pose_encoding[..., 3:7]
    fov_h, fov_w = pose_encoding[..., 7], pose_encoding[..., 8]
    extrinsics = torch.cat([quat_to_mat(quat), t[..., None]], dim=-1)
    if not build_intrinsics:
        return extrinsics, None
    if image_size_hw is None:
        raise ValueError("image_size_hw is needed to build intrinsics")
    h, w = (float(v) for v in image_size_hw)
    intrinsics = torch.zeros(pose_encoding.shape[:-1] + (3, 3), device=pose_encoding.device)
    intrinsics[..., 0, 0] = (w / 2.0) / torch.tan(fov_w / 2.0)
    intrinsics[..., 1, 1] = (h / 2.0) / torch.tan(fov_h / 2.0)
    intrinsics[..., 0, 2] = w / 2
    intrinsics[..., 1, 2] = h / 2
    intrinsics[..., 2, 2] = 1.0
    return extrinsics, intrinsics
