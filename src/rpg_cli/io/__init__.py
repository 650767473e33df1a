"""File input/output: point clouds (PLY/NPY/NPZ), meshes (PLY/OBJ/GLB/STL), images."""

from rpg_cli.io.mesh import MESH_FORMATS, load_mesh, mesh_bytes, save_mesh
from rpg_cli.io.pointcloud import (
    PointCloud,
    atomic_write_bytes,
    load_point_cloud,
    point_cloud_ply_bytes,
    read_ply_vertices,
    save_point_cloud,
    validate_point_cloud,
)
