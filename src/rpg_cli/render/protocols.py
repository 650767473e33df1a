"""Camera protocols `train` and `bench`, seeded, in the dataset world (Z-up, object in [-0.5, 0.5]).

Both return a `CameraSet`: OpenCV camera-from-world `w2c` [V, 4, 4] and intrinsics `K` [V, 3, 3]
(fx = fy = ½·W / tan(½·fov), principal point at the image centre), plus the `transforms.json`
fields `azimuth`, `elevation` (radians), `cam_dis` and `fov` (full horizontal FOV, radians).
Cameras look at the origin with world +Z as up (Blender TRACK_TO −Z, up Y), so the camera centre is
cam_dis·(cos el·cos az, cos el·sin az, sin el).

- `bench` (hunyuan3d21.md §7.6, as the shared real renders): a Hammersley sphere sequence with a
  random offset, elevation remapped as the reference script does, FOV in [10°, 70°] drawn so that
  1/r² is uniform, with r = (√3/2)/sin(fov/2): the bounding sphere of the [-0.5, 0.5] cube exactly
  fills the view.
- `train` (method.md §6): centres uniform on the sphere of radius 7.5 around an object in [-1, 1]
  (3.75 for our [-0.5, 0.5] frame; the images are the same), per-axis jitter U[−0.2, 0.2] (×0.5),
  FOV U[38°, 63°], looking at the origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from rpg_cli.errors import InputError

Tensor = torch.Tensor
PROTOCOLS = ("bench", "train")
DATASET_SCALE = 0.5  # dataset [-0.5, 0.5] = canonical [-1, 1] × 0.5


@dataclass
class CameraSet:
    """V cameras: w2c [V, 4, 4] (OpenCV), K [V, 3, 3], azimuth/elevation/cam_dis/fov [V], image size."""

    w2c: Tensor
    K: Tensor
    azimuth: Tensor
    elevation: Tensor
    cam_dis: Tensor
    fov: Tensor
    width: int
    height: int


def look_at_w2c(centers: Tensor, target: Tensor | None = None, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> Tensor:
    """Camera centres [V, 3] -> OpenCV w2c [V, 4, 4] looking at `target` [3] (origin) with world `up`.

    The camera x axis is horizontal (forward × up); at the poles (forward ∥ up) world +Y is used instead.
    """
    c = torch.as_tensor(centers, dtype=torch.float32)
    tgt = torch.zeros(3) if target is None else torch.as_tensor(target, dtype=torch.float32)
    fwd = tgt - c
    fwd = fwd / fwd.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    upv = torch.tensor(up, dtype=torch.float32).expand_as(fwd)
    right = torch.linalg.cross(fwd, upv)
    alt = torch.linalg.cross(fwd, torch.tensor([0.0, 1.0, 0.0]).expand_as(fwd))
    right = torch.where(right.norm(dim=-1, keepdim=True) < 1e-6, alt, right)
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.linalg.cross(fwd, right)
    R = torch.stack([right, down, fwd], dim=1)  # rows = camera axes in world
    w2c = torch.zeros(c.shape[0], 4, 4)
    w2c[:, :3, :3] = R
    w2c[:, :3, 3] = -(R @ c[:, :, None])[:, :, 0]
    w2c[:, 3, 3] = 1.0
    return w2c


def intrinsics(fov: Tensor, width: int, height: int) -> Tensor:
    """Full horizontal FOV [V] (radians) -> K [V, 3, 3], fx = fy = ½·W / tan(½·fov), centre (W/2, H/2)."""
    f = 0.5 * width / torch.tan(0.5 * fov)
    K = torch.zeros(fov.shape[0], 3, 3)
    K[:, 0, 0] = f
    K[:, 1, 1] = f
    K[:, 0, 2] = width / 2
    K[:, 1, 2] = height / 2
    K[:, 2, 2] = 1.0
    return K


def _radical_inverse2(i: int) -> float:
    out, f = 0.0, 0.5
    while i:
        out += f * (i & 1)
        i >>= 1
        f *= 0.5
    return out


def _spherical(az: Tensor, el: Tensor, r: Tensor) -> Tensor:
    return torch.stack([r * torch.cos(el) * torch.cos(az), r * torch.cos(el) * torch.sin(az), r * torch.sin(el)], -1)


def bench_cameras(views: int = 24, size: int = 512, seed: int = 0) -> CameraSet:
    """The benchmark protocol (see module doc): `views` cameras for `size`² images."""
    _check(views, size)
    g = torch.Generator().manual_seed(int(seed))
    off = torch.rand(2, generator=g, dtype=torch.float64)
    u = (torch.arange(views, dtype=torch.float64) + off[0]) / views
    u = torch.where(u < 0.25, 2 * u, 2 / 3 * u + 1 / 3)  # the reference script's elevation remap
    v = torch.tensor([_radical_inverse2(i) for i in range(views)], dtype=torch.float64) + off[1]
    el = torch.arccos(1 - 2 * u) - math.pi / 2
    az = 2 * math.pi * v
    r_lo = (math.sqrt(3) / 2) / math.sin(math.radians(70) / 2)
    r_hi = (math.sqrt(3) / 2) / math.sin(math.radians(10) / 2)
    inv_r2 = 1 / r_hi**2 + torch.rand(views, generator=g, dtype=torch.float64) * (1 / r_lo**2 - 1 / r_hi**2)
    r = 1 / torch.sqrt(inv_r2)
    fov = 2 * torch.arcsin((math.sqrt(3) / 2) / r)
    centers = _spherical(az, el, r).float()
    return CameraSet(look_at_w2c(centers), intrinsics(fov.float(), size, size), az.float(), el.float(),
                     r.float(), fov.float(), size, size)


def train_cameras(views: int = 24, size: int = 512, seed: int = 0) -> CameraSet:
    """The training protocol (see module doc): `views` cameras for `size`² images."""
    _check(views, size)
    g = torch.Generator().manual_seed(int(seed))
    d = torch.randn(views, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    jitter = (torch.rand(views, 3, generator=g, dtype=torch.float64) * 0.4 - 0.2)
    c = (7.5 * d + jitter) * DATASET_SCALE
    fov = torch.deg2rad(38 + 25 * torch.rand(views, generator=g, dtype=torch.float64))
    r = c.norm(dim=-1)
    el = torch.arcsin(c[:, 2] / r)
    az = torch.atan2(c[:, 1], c[:, 0])
    return CameraSet(look_at_w2c(c.float()), intrinsics(fov.float(), size, size), az.float(), el.float(),
                     r.float(), fov.float(), size, size)


def make_cameras(protocol: str, views: int = 24, size: int = 512, seed: int = 0) -> CameraSet:
    """`protocol` "bench" or "train" -> CameraSet."""
    if protocol == "bench":
        return bench_cameras(views, size, seed)
    if protocol == "train":
        return train_cameras(views, size, seed)
    raise InputError(f"--protocol: must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")


def _check(views: int, size: int) -> None:
    if int(views) < 1:
        raise InputError(f"--views: must be at least 1, got {views}")
    if int(size) < 8 or int(size) > 4096:
        raise InputError(f"--size: must be in [8, 4096], got {size}")
