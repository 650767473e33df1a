"""VGGT-1B / CA-VGGT re-implementation (checkpoint layout of facebook/VGGT-1B)."""

from rpg_cli.models.vggt.pose_enc import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri
from rpg_cli.models.vggt.preprocess import preprocess_images
from rpg_cli.models.vggt.vggt import VGGT, from_pretrained, read_config, save_pretrained, weights_identity

__all__ = ["VGGT", "from_pretrained", "save_pretrained", "preprocess_images", "extri_intri_to_pose_encoding",
           "pose_encoding_to_extri_intri", "read_config", "weights_identity"]
