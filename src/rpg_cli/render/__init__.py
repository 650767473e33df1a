"""CPU renderer (`render_mesh`, `render_views`; flat colours, or materials / textures / gloss /
transparency through an `Appearance`), camera protocols (`bench`, `train`) and the `render_cond/`
dataset writer (`write_render_cond`)."""

from __future__ import annotations

from rpg_cli.render.appearance import Appearance, DirectionalLight, Lighting, Material
from rpg_cli.render.dataset import write_render_cond
from rpg_cli.render.protocols import PROTOCOLS, CameraSet, bench_cameras, look_at_w2c, make_cameras, train_cameras
from rpg_cli.render.raster import Light, RenderResult, available_backends, rasterize, render_mesh, render_views

__all__ = [
    "PROTOCOLS", "Appearance", "CameraSet", "DirectionalLight", "Light", "Lighting", "Material", "RenderResult",
    "available_backends", "bench_cameras", "look_at_w2c", "make_cameras", "rasterize", "render_mesh", "render_views", "train_cameras", "write_render_cond",
]
