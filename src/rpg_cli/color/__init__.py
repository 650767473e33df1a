"""Vertex colours for a generated mesh, from the input views or from a coloured point cloud.

Pure torch functions, one concern per module:
- `projection`: vertices → pixels, bilinear image samples, visibility by a depth test;
- `weights`: facing, distance from the mask's edge, silhouette IoU, moment-based camera correction;
- `blend`: the weighted mean over views, diffusion over the mesh graph for unseen vertices;
- `points`: nearest-point colours, the mean foreground colour;
- `views`: the whole view-based colouring (`color_from_views`).

Colours are RGB in [0, 1] as the images store them (sRGB); the colouring step of the pipeline is
`stages/color.py`.
"""

from rpg_cli.color.blend import blend, diffuse, fill_unseen, mesh_edges
from rpg_cli.color.points import mean_color, nearest_point_colors
from rpg_cli.color.projection import inside_image, pixel_index, project, sample_bilinear, visible_by_depth
from rpg_cli.color.views import ViewColoring, ViewSettings, color_from_views, mean_edge_length
from rpg_cli.color.weights import (
    align_to_mask, facing, mask_edge_distance, quality_weight, silhouette_iou, warp_nearest,
)

__all__ = [
    "ViewColoring", "ViewSettings", "align_to_mask", "blend", "color_from_views", "diffuse", "facing",
    "fill_unseen", "inside_image", "mask_edge_distance", "mean_color", "mean_edge_length", "mesh_edges",
    "nearest_point_colors", "pixel_index", "project", "quality_weight", "sample_bilinear", "silhouette_iou",
    "visible_by_depth", "warp_nearest",
]
