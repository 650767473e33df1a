"""Bring VGGT-1B outputs (first-camera frame, arbitrary scale) into the canonical cube [-1, 1]³, Y-up.

Conventions: OpenCV camera axes (x right, y down, z forward), extrinsics camera-from-world
`[S, 3|4, 4]`; a similarity S `[4, 4]` maps X' = s·R·X + t. The camera's up direction in the world
is −(row 1 of R) (the camera's −y axis).
"""

from __future__ import annotations

import math

import torch

from rpg_cli.errors import InputError
from rpg_cli.geometry.cameras import camera_centers, transform_cameras
from rpg_cli.geometry.unproject import _percentile, _w2c_4x4


def estimate_up(w2c: torch.Tensor) -> torch.Tensor:
    """w2c `[S, 3|4, 4]` -> unit world up `[3]`: the normalised mean of the cameras' up vectors (−y axes)."""
    m4 = _w2c_4x4(w2c)
    ups = -m4[:, 1, :3].to(torch.float64)
    mean = ups.mean(dim=0)
    norm = float(mean.norm())
    if not math.isfinite(norm) or norm < 1e-6:
        raise InputError("w2c: camera up vectors cancel out; cannot estimate the up direction")
    return (mean / norm).to(torch.float32)


def rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Unit vectors `[3]`, `[3]` -> the smallest rotation `[3, 3]` (float64) with R·a = b."""
    a = a.to(torch.float64) / a.norm()
    b = b.to(torch.float64) / b.norm()
    v = torch.linalg.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-9:  # opposite: half turn about any axis perpendicular to a
        axis = torch.linalg.cross(a, torch.eye(3, dtype=torch.float64)[int(torch.argmin(a.abs()))])
        axis = axis / axis.norm()
        return 2.0 * torch.outer(axis, axis) - torch.eye(3, dtype=torch.float64)
    vx = torch.tensor([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + vx + vx @ vx / (1.0 + c)


def _rot_y(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)


def _robust_box(p: torch.Tensor, lo_q: float, hi_q: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-axis percentiles (`[3]`, `[3]`) of `[N, 3]`, linear interpolation as numpy."""
    lo = torch.stack([_percentile(p[:, i], lo_q) for i in range(3)])
    hi = torch.stack([_percentile(p[:, i], hi_q) for i in range(3)])
    return lo, hi


def canonicalize_vggt(points: torch.Tensor, w2c: torch.Tensor, percentiles: tuple[float, float] = (1.0, 99.0),
                      extent: float = 1.0, yaw: str | None = "first_camera"
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """points `[..., 3]` (e.g. `[N, 3]`), w2c `[S, 3|4, 4]` -> (points' `[..., 3]`, w2c' `[S, same]`, S `[4, 4]`).

    1. Rotate so the mean camera up (`estimate_up`) becomes +Y.
    2. yaw "first_camera": rotate about Y so camera 0's centre lies at azimuth 0 seen from the centre of
       the up-aligned box (on +Z; the final box centre may shift it by a few degrees, well inside the
       [−45°, 45°] rule of method.md §4); None: no yaw change.
    3. Centre the robust bounding box (per-axis `percentiles` of the finite points) at 0 and scale its
       longest side to 2·extent, i.e. [−extent, extent]. Outliers beyond the percentiles fall outside.
    Cameras follow the similarity (`geometry.cameras.transform_cameras`), so every point projects to
    the same pixel and depths scale by s.
    """
    if points.dim() < 1 or points.shape[-1] != 3:
        raise InputError(f"points must have shape [..., 3], got {list(points.shape)}")
    lo_q, hi_q = (float(q) for q in percentiles)
    if not 0.0 <= lo_q < hi_q <= 100.0:
        raise InputError(f"percentiles: need 0 <= low < high <= 100, got {percentiles}")
    if yaw not in ("first_camera", None):
        raise InputError(f"yaw: must be 'first_camera' or None, got {yaw!r}")
    m4 = _w2c_4x4(w2c)
    flat = points.reshape(-1, 3).to(torch.float64)
    finite = flat[torch.isfinite(flat).all(dim=-1)]
    if finite.shape[0] == 0:
        raise InputError("points: no finite point to canonicalize")

    rot = rotation_between(estimate_up(m4).to(torch.float64), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    lo, hi = _robust_box(finite @ rot.T, lo_q, hi_q)
    if yaw == "first_camera":
        c0 = rot @ camera_centers(m4[0]).to(torch.float64) - 0.5 * (lo + hi)
        if float(c0[0] ** 2 + c0[2] ** 2) > 1e-18:
            rot = _rot_y(-math.atan2(float(c0[0]), float(c0[2]))) @ rot
            lo, hi = _robust_box(finite @ rot.T, lo_q, hi_q)
    centre = 0.5 * (lo + hi)
    side = float((hi - lo).max())
    if not side > 0:
        raise InputError("points: degenerate extent; cannot scale to the canonical cube")
    s = 2.0 * float(extent) / side
    sim = torch.eye(4, dtype=torch.float64)
    sim[:3, :3] = s * rot
    sim[:3, 3] = -s * centre
    out = (points.to(torch.float64) @ sim[:3, :3].T + sim[:3, 3]).to(points.dtype)
    w2c_out = transform_cameras(w2c, sim)
    return out, w2c_out, sim.to(torch.float32)
