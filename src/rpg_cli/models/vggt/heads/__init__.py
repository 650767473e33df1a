"""VGGT heads: camera (iterative pose refinement) and DPT (depth / point map)."""

from rpg_cli.models.vggt.heads.camera_head import CameraHead
from rpg_cli.models.vggt.heads.dpt_head import DPTHead

__all__ = ["CameraHead", "DPTHead"]
