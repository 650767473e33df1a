"""Matches facebookresearch/vggt/vggt/heads/camera_head.py@e569633 (keys `trunk.{i}.*`, `token_norm`,
`trunk_norm`, `empty_pose_tokens`, `embed_pose`, `poseLN_modulation.1`, `pose_branch.fc{1,2}`).

Camera head: iterative refinement of the 9-value `absT_quaR_FoV` pose encoding from the camera tokens.
"""

from __future__ import annotations

import torch
from torch import nn

from rpg_cli.models.vggt.heads.head_act import activate_pose
from rpg_cli.models.vggt.layers.block import Block
from rpg_cli.models.vggt.layers.mlp import Mlp


class CameraHead(nn.Module):
    """`forward(tokens list of [B, S, P, C]) -> list of num_iterations [B, S, 9]` (activated encodings).

    The trunk attends across the S frames of a scene. Updates accumulate on pre-activation values; the
    normalised camera tokens stay fixed across iterations.
    """

    def __init__(self, dim_in: int = 2048, trunk_depth: int = 4, pose_encoding_type: str = "absT_quaR_FoV",
                 num_heads: int = 16, mlp_ratio: float = 4, init_values: float = 0.01, trans_act: str = "linear",
                 quat_act: str = "linear", fl_act: str = "relu") -> None:
        super().__init__()
        if pose_encoding_type != "absT_quaR_FoV":
            raise ValueError(f"Unsupported camera encoding type: {pose_encoding_type}")
        self.target_dim = 9
        self.trans_act, self.quat_act, self.fl_act = trans_act, quat_act, fl_act
        self.trunk = nn.Sequential(*[Block(dim_in, num_heads, mlp_ratio=mlp_ratio, init_values=init_values)
                                     for _ in range(trunk_depth)])
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, self.target_dim))
        self.embed_pose = nn.Linear(self.target_dim, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in, bias=True))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, hidden_features=dim_in // 2, out_features=self.target_dim)

    def forward(self, aggregated_tokens_list: list[torch.Tensor], num_iterations: int = 4) -> list[torch.Tensor]:
        cam = self.token_norm(aggregated_tokens_list[-1][:, :, 0])
        b, s, _ = cam.shape
        raw = None
        outputs = []
        for _ in range(num_iterations):
            if raw is None:
                inp = self.embed_pose(self.empty_pose_tokens.expand(b, s, -1))
            else:
                inp = self.embed_pose(raw.detach())
            shift, scale, gate = self.poseLN_modulation(inp).chunk(3, dim=-1)
            m = gate * (self.adaln_norm(cam) * (1 + scale) + shift) + cam
            m = self.trunk(m)
            delta = self.pose_branch(self.trunk_norm(m))
            raw = delta if raw is None else raw + delta
            outputs.append(activate_pose(raw, self.trans_act, self.quat_act, self.fl_act))
        return outputs
