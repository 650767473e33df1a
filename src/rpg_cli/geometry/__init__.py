"""Geometry: pure torch functions sharing one convention (OpenCV axes, camera-from-world, XYZW)."""

from rpg_cli.geometry.cameras import (
    DATASET_TO_CANONICAL,
    DatasetCameras,
    camera_centers,
    canonical_yaw_k,
    canonical_yaw_rotation,
    dataset_cameras_to_canonical,
    intrinsics_from_fov,
    invert_se3,
    load_transforms,
    opengl_to_opencv_c2w,
    project_points,
    rot_y_quarter,
    transform_cameras,
)
from rpg_cli.geometry.fps import farthest_point_sample, farthest_point_sample_bruteforce
from rpg_cli.geometry.knn import knn_indices, knn_mean_confidence
from rpg_cli.geometry.plucker import patch_ray_embedding, ray_map
