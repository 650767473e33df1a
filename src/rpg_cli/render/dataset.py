"""Dataset writer: a mesh -> `render_cond/` exactly in the layout of ../shared/data/real.

Layout written (`../shared/data/README.md`, hunyuan3d21.md §7.4–7.5):
- `NNN.png`: RGBA renders, transparent background;
- `transforms.json`: top-level `aabb` [[-.5]³, [.5]³], `scale`, `offset` (normalised = scale·p + offset,
  in the Z-up world), and per frame `file_path`, `camera_angle_x`, `proj_type` 0, `azimuth`,
  `elevation`, `cam_dis`, `transform_matrix` (4×4 Blender/OpenGL camera-to-world, Z-up world);
- `mesh.ply`: the normalised mesh, Y-up, in [-0.5, 0.5].

Frames: the input mesh is Y-up (glTF/PLY convention, like the canonical cube). Its point (x, y, z) is
the Z-up world point (x, −z, y); the world is normalised so the longest side of its bounding box is 1,
centred at the origin; `mesh.ply` holds world (x, y, z) as (x, z, −y).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError
from rpg_cli.io.mesh import mesh_bytes
from rpg_cli.render.appearance import Appearance
from rpg_cli.render.protocols import CameraSet, make_cameras
from rpg_cli.render.raster import render_views

Tensor = torch.Tensor
_GL_FLIP = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))
_YUP_TO_WORLD = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # d -> R·d as `yup_to_world`


def yup_to_world(p: Tensor) -> Tensor:
    """[N, 3] Y-up mesh points (x, y, z) -> Z-up world points (x, −z, y)."""
    return torch.stack([p[:, 0], -p[:, 2], p[:, 1]], -1)


def world_to_yup(p: Tensor) -> Tensor:
    """[N, 3] Z-up world points (x, y, z) -> Y-up mesh points (x, z, −y)."""
    return torch.stack([p[:, 0], p[:, 2], -p[:, 1]], -1)


def normalise_world(world: Tensor) -> tuple[Tensor, float, Tensor]:
    """[N, 3] world points -> (normalised [N, 3], scale, offset [3]) with normalised = scale·p + offset,
    the bounding box centred at the origin and its longest side 1."""
    lo, hi = world.min(0).values, world.max(0).values
    ext = float((hi - lo).max())
    if not ext > 0 or not np.isfinite(ext):
        raise InputError("mesh: degenerate (zero or non-finite extent)")
    scale = 1.0 / ext
    offset = -scale * (lo + hi) / 2
    return world * scale + offset, scale, offset


def c2w_opengl(w2c: Tensor) -> Tensor:
    """OpenCV w2c [V, 4, 4] -> Blender/OpenGL camera-to-world [V, 4, 4] (`transform_matrix`)."""
    return torch.linalg.inv(w2c.double()).float() @ _GL_FLIP


def write_render_cond(
    out_dir: str | Path, vertices, faces, views: int = 24, protocol: str = "bench", size: int = 512,
    seed: int = 0, colors=None, cameras: CameraSet | None = None, appearance: Appearance | None = None,
) -> Path:
    """Render a Y-up mesh (vertices [V, 3], faces [F, 3]) into `out_dir/render_cond/`; returns that path.

    `colors`: vertex colours [V, 3] (RGB in [0, 1] or uint8) or None (grey). `cameras` overrides the
    protocol (dataset-world CameraSet). `appearance` (materials per face, lights in the input mesh's
    frame, textures in its `tex_coords` or else the input vertices' frame) replaces `colors` in the
    renders; `mesh.ply` still gets `colors`. The folder is built in a temporary sibling and renamed into
    place, so a crash never leaves a half-written `render_cond/`; an existing one is replaced.
    """
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.long)
    check_shape(v, "[V, 3]", "vertices")
    check_shape(f, "[F, 3]", "faces")
    if f.shape[0] == 0:
        raise InputError("mesh: has no faces")
    if not bool(torch.isfinite(v).all()):
        raise InputError("mesh: has non-finite vertices")
    world, scale, offset = normalise_world(yup_to_world(v))
    cams = cameras if cameras is not None else make_cameras(protocol, views, size, seed)
    if appearance is None:
        results = render_views(world, f, cams.K, cams.w2c, cams.width, cams.height, vertex_colors=colors)
    else:
        app = replace(appearance, lighting=appearance.lighting.rotated(_YUP_TO_WORLD),
                      tex_coords=appearance.tex_coords if appearance.tex_coords is not None else v)
        results = render_views(world, f, cams.K, cams.w2c, cams.width, cams.height, appearance=app)
    c2w = c2w_opengl(cams.w2c)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    final = out / "render_cond"
    tmp = Path(tempfile.mkdtemp(prefix=".render_cond.", suffix=".tmp", dir=out))
    try:
        frames = []
        for i, r in enumerate(results):
            name = f"{i:03d}.png"
            Image.fromarray(r.rgba.numpy(), mode="RGBA").save(tmp / name)
            frames.append({
                "file_path": name,
                "camera_angle_x": float(cams.fov[i]),
                "proj_type": 0,
                "azimuth": float(cams.azimuth[i]),
                "elevation": float(cams.elevation[i]),
                "cam_dis": float(cams.cam_dis[i]),
                "transform_matrix": c2w[i].tolist(),
            })
        meta = {
            "aabb": [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]],
            "scale": scale,
            "offset": offset.tolist(),
            "frames": frames,
        }
        (tmp / "transforms.json").write_text(json.dumps(meta, indent=1))
        cols = None
        if colors is not None:
            c = torch.as_tensor(np.asarray(colors))
            cols = (c.float() * 255 + 0.5).clamp(0, 255).to(torch.uint8) if c.dtype != torch.uint8 else c
            cols = cols.numpy()
        (tmp / "mesh.ply").write_bytes(mesh_bytes(world_to_yup(world).numpy(), f.numpy(), "ply", cols))
        os.chmod(tmp, 0o755)
        old = None
        if final.exists():
            old = out / f".render_cond.old.{os.getpid()}"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
