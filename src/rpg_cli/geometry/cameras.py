"""Camera utilities (pure torch) and the dataset -> canonical frame rule.

Conventions: OpenCV camera axes (x right, y down, z forward); extrinsics are camera-from-world
`w2c` [..., 3, 4] or [..., 4, 4]; intrinsics [..., 3, 3] in pixels of the image they are used with,
with pixel centres at integer + 0.5 (the top-left pixel spans [0, 1]², its centre is (0.5, 0.5)).
Canonical cube [-1, 1]³, Y-up. The `transforms.json` world is Z-up in [-0.5, 0.5] and maps to the
canonical cube by (x, y, z) -> 2·(x, z, −y) (`DATASET_TO_CANONICAL`), followed by the method.md §4
yaw rotation fixed by the reference view (`canonical_yaw_rotation`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError

#: 4x4 similarity, dataset world (x, y, z) -> canonical 2·(x, z, −y)
DATASET_TO_CANONICAL = torch.tensor(
    [[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0], [0.0, -2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

#: multiplies an OpenGL/Blender camera-to-world on the right to flip the camera's y and z axes
_GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))


def _as_4x4(m: torch.Tensor, name: str) -> torch.Tensor:
    """[..., 3, 4] or [..., 4, 4] -> [..., 4, 4] (bottom row 0 0 0 1 appended when missing)."""
    if m.dim() < 2 or tuple(m.shape[-2:]) not in ((3, 4), (4, 4)):
        raise InputError(f"{name} must have shape [..., 3, 4] or [..., 4, 4], got {list(m.shape)}")
    if m.shape[-2] == 4:
        return m
    bottom = torch.zeros(*m.shape[:-2], 1, 4, dtype=m.dtype, device=m.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([m, bottom], dim=-2)


def invert_se3(m: torch.Tensor) -> torch.Tensor:
    """[..., 3, 4] or [..., 4, 4] rigid transform -> its inverse, same shape ([R | t] -> [Rᵀ | −Rᵀt])."""
    m4 = _as_4x4(m, "transform")
    r, t = m4[..., :3, :3], m4[..., :3, 3:]
    rt = r.transpose(-1, -2)
    out = torch.zeros_like(m4)
    out[..., :3, :3] = rt
    out[..., :3, 3:] = -rt @ t
    out[..., 3, 3] = 1.0
    return out if m.shape[-2] == 4 else out[..., :3, :]


def opengl_to_opencv_c2w(c2w: torch.Tensor) -> torch.Tensor:
    """[..., 4, 4] (or [..., 3, 4]) OpenGL/Blender camera-to-world -> OpenCV camera-to-world.

    Flips the camera's y and z axes (columns 1 and 2 of the rotation); the centre is unchanged.
    """
    m4 = _as_4x4(c2w, "c2w")
    out = m4 @ _GL_TO_CV.to(m4)
    return out if c2w.shape[-2] == 4 else out[..., :3, :]


def intrinsics_from_fov(fov_x: float | torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Horizontal field of view (radians, full angle) -> K [3, 3] (or [..., 3, 3] for a tensor fov).

    fx = fy = ½·W / tan(½·fov_x), principal point at the image centre (W/2, H/2).
    """
    fov = torch.as_tensor(fov_x, dtype=torch.float32)
    if not bool(torch.isfinite(fov).all()) or bool(((fov <= 0) | (fov >= math.pi)).any()):
        raise InputError(f"camera_angle_x: must be in (0, pi) radians, got {fov_x}")
    if int(width) < 1 or int(height) < 1:
        raise InputError(f"image size: must be positive, got {width}x{height}")
    f = 0.5 * float(width) / torch.tan(0.5 * fov)
    k = torch.zeros(*fov.shape, 3, 3, dtype=torch.float32)
    k[..., 0, 0] = f
    k[..., 1, 1] = f
    k[..., 0, 2] = 0.5 * float(width)
    k[..., 1, 2] = 0.5 * float(height)
    k[..., 2, 2] = 1.0
    return k


def camera_centers(w2c: torch.Tensor) -> torch.Tensor:
    """[..., 3|4, 4] camera-from-world -> [..., 3] camera centres in the world (−Rᵀt)."""
    m4 = _as_4x4(w2c, "w2c")
    r, t = m4[..., :3, :3], m4[..., :3, 3:]
    return (-r.transpose(-1, -2) @ t)[..., 0]


def canonical_yaw_k(c0: torch.Tensor) -> int:
    """Reference camera centre [3] (Y-up) -> k = round(φ₀ / 90°), φ₀ = atan2(c₀.x, c₀.z).

    φ₀ is the angle about +Y measured from +Z towards +X; halves round up (45° -> k = 1).
    """
    check_shape(c0, "[3]", "c0")
    phi = math.degrees(math.atan2(float(c0[0]), float(c0[2])))
    return int(math.floor(phi / 90.0 + 0.5))


def rot_y_quarter(k: int) -> torch.Tensor:
    """-> [3, 3] exact rot_Y(k·90°) (maps +Z towards +X for k > 0), float32 integer entries."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][int(k) % 4]
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float32)


def canonical_yaw_rotation(c0: torch.Tensor) -> torch.Tensor:
    """Reference camera centre [3] (Y-up) -> R [3, 3] = rot_Y(−k·90°), bringing φ₀ into [−45°, 45°]."""
    return rot_y_quarter(-canonical_yaw_k(c0))


def _similarity_parts(s: torch.Tensor) -> tuple[float, torch.Tensor, torch.Tensor]:
    check_shape(s, "[4, 4]", "similarity")
    a = s[:3, :3].to(torch.float64)
    det = float(torch.linalg.det(a))
    if not det > 0:
        raise InputError(f"similarity: linear part must have positive determinant, got {det}")
    scale = det ** (1.0 / 3.0)
    r = a / scale
    if float((r @ r.T - torch.eye(3, dtype=torch.float64)).abs().max()) > 1e-4:
        raise InputError("similarity: linear part is not a scaled rotation")
    return scale, r, s[:3, 3].to(torch.float64)


def transform_cameras(w2c: torch.Tensor, similarity: torch.Tensor) -> torch.Tensor:
    """w2c [..., 3|4, 4], S [4, 4] (X' = s·R·X + t) -> w2c' [same shape] for the transformed world.

    R_c' = R_c·Rᵀ and t_c' = s·t_c − R_c·Rᵀ·t: camera coordinates are scaled by s (so depths follow
    the world's scale) and every transformed point projects to the same pixel as before.
    """
    m4 = _as_4x4(w2c, "w2c")
    scale, r, t = _similarity_parts(similarity)
    rc = m4[..., :3, :3].to(torch.float64)
    tc = m4[..., :3, 3].to(torch.float64)
    rn = rc @ r.T
    tn = scale * tc - (rn @ t[:, None])[..., 0]
    out = m4.clone()
    out[..., :3, :3] = rn.to(m4.dtype)
    out[..., :3, 3] = tn.to(m4.dtype)
    return out if w2c.shape[-2] == 4 else out[..., :3, :]


def dataset_cameras_to_canonical(
    w2c: torch.Tensor, ref_index: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """w2c [V, 3|4, 4] in the dataset's Z-up world -> (w2c' [V, same], S_world_to_canonical [4, 4]).

    S = [rot_Y(−k·90°) | 0] · DATASET_TO_CANONICAL with k from the reference camera (method.md §4);
    a dataset world point X maps to the canonical point S·X, and w2c' projects it to the same pixel.
    """
    if w2c.dim() != 3:
        raise InputError(f"w2c must have shape [V, 3|4, 4], got {list(w2c.shape)}")
    if not 0 <= int(ref_index) < w2c.shape[0]:
        raise InputError(f"ref_index: must be in [0, {w2c.shape[0] - 1}], got {ref_index}")
    s0 = DATASET_TO_CANONICAL.to(torch.float32)
    c0 = camera_centers(transform_cameras(w2c[int(ref_index)], s0).to(torch.float32))
    yaw = torch.eye(4)
    yaw[:3, :3] = canonical_yaw_rotation(c0)
    s = yaw @ s0
    return transform_cameras(w2c, s), s


@dataclass
class DatasetCameras:
    """Cameras of a `transforms.json` (render_cond layout).

    files: image paths (absolute) per view; w2c [V, 4, 4] OpenCV camera-from-world in the dataset's
    Z-up world; intrinsics [V, 3, 3] for images of `width` x `height` pixels; aabb [2, 3], scale and
    offset [3] as stored (normalisation done at render time; None when absent).
    """

    files: list[str]
    w2c: torch.Tensor
    intrinsics: torch.Tensor
    width: int
    height: int
    aabb: torch.Tensor | None
    scale: float | None
    offset: torch.Tensor | None


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read image size ({e})") from None


def _pinhole(frame: dict, path: Path, j: int) -> torch.Tensor | None:
    """A frame's `fl_x, fl_y, cx, cy` (with `w`, `h`) as K [3, 3], or None when it does not give them all."""
    keys = ("fl_x", "fl_y", "cx", "cy", "w", "h")
    if not all(k in frame for k in keys):
        return None
    try:
        fx, fy, cx, cy, w, h = (float(frame[k]) for k in keys)
    except (TypeError, ValueError):
        raise InputError(f"{path}: frame {j} has non-numeric fl_x/fl_y/cx/cy/w/h") from None
    if not (fx > 0 and fy > 0 and w >= 1 and h >= 1) or not all(map(math.isfinite, (cx, cy))):
        raise InputError(f"{path}: frame {j} intrinsics must be positive and finite")
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def load_transforms(
    path: str | Path, width: int | None = None, height: int | None = None
) -> DatasetCameras:
    """`transforms.json` (or the folder holding it) -> DatasetCameras.

    Each frame's `transform_matrix` is a Blender/OpenGL camera-to-world (Z-up world); `camera_angle_x`
    (per frame or top level) the full horizontal FOV. A frame with nerfstudio's `fl_x`, `fl_y`, `cx`,
    `cy`, `w`, `h` (as `rpg reconstruct --save-cameras` writes) uses those intrinsics instead. The
    image size is taken from `w`/`h` when every frame has them, else read from the image files,
    unless `width` and `height` are both given.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "transforms.json"
    try:
        meta = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"{p}: file not found") from None
    except (OSError, ValueError) as e:
        raise InputError(f"{p}: not a readable JSON file ({e})") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{p}: no 'frames' list")
    files, c2ws, fovs = [], [], []
    for j, fr in enumerate(frames):
        try:
            fp = fr["file_path"]
            m = torch.tensor(fr["transform_matrix"], dtype=torch.float64)
            fov = float(fr.get("camera_angle_x", meta.get("camera_angle_x")))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{p}: frame {j} lacks file_path/transform_matrix/camera_angle_x ({e})") from None
        if tuple(m.shape) != (4, 4) or not bool(torch.isfinite(m).all()):
            raise InputError(f"{p}: frame {j} transform_matrix must be a finite 4x4 matrix")
        f = p.parent / fp
        if not f.suffix and not f.exists() and f.with_suffix(".png").exists():
            f = f.with_suffix(".png")
        files.append(str(f.resolve()))
        c2ws.append(m)
        fovs.append(fov)
    pinhole = [_pinhole(fr, p, j) for j, fr in enumerate(frames)]
    if width is None or height is None:
        if all(k is not None for k in pinhole):
            sizes = {(int(fr["w"]), int(fr["h"])) for fr in frames}
        else:
            sizes = {_image_size(Path(f)) for f in files}
        if len(sizes) != 1:
            raise InputError(f"{p}: images have different sizes {sorted(sizes)}")
        width, height = sizes.pop()
    c2w = torch.stack(c2ws)
    w2c = invert_se3(opengl_to_opencv_c2w(c2w)).to(torch.float32)
    k = intrinsics_from_fov(torch.tensor(fovs), int(width), int(height))
    for j, kj in enumerate(pinhole):
        if kj is not None:  # nerfstudio-style per-frame intrinsics win over camera_angle_x
            k[j] = kj.to(k.dtype)
    aabb = torch.tensor(meta["aabb"], dtype=torch.float32) if "aabb" in meta else None
    offset = torch.tensor(meta["offset"], dtype=torch.float32) if "offset" in meta else None
    scale = float(meta["scale"]) if "scale" in meta else None
    return DatasetCameras(files, w2c, k, int(width), int(height), aabb, scale, offset)


def project_points(
    points: torch.Tensor, intrinsics: torch.Tensor, w2c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """[N, 3] world points, K [3, 3], w2c [3|4, 4] -> (uv [N, 2] pixel coordinates, depth [N])."""
    check_shape(points, "[N, 3]", "points")
    check_shape(intrinsics, "[3, 3]", "intrinsics")
    m4 = _as_4x4(w2c, "w2c")
    xc = points @ m4[:3, :3].T + m4[:3, 3]
    z = xc[:, 2]
    uvw = xc @ intrinsics.T
    return uvw[:, :2] / uvw[:, 2:3], z
