"""Matches facebookresearch/vggt/vggt/heads/head_act.py@e569633 (no parameters).

Output activations of the VGGT heads (pure functions).
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def inverse_log_transform(y: torch.Tensor) -> torch.Tensor:
    """sign(y) * (exp(|y|) - 1)."""
    return torch.sign(y) * torch.expm1(torch.abs(y))


def base_pose_act(x: torch.Tensor, act_type: str = "linear") -> torch.Tensor:
    if act_type == "linear":
        return x
    if act_type == "inv_log":
        return inverse_log_transform(x)
    if act_type == "exp":
        return torch.exp(x)
    if act_type == "relu":
        return F.relu(x)
    raise ValueError(f"Unknown act_type: {act_type}")


def activate_pose(pred_pose_enc: torch.Tensor, trans_act: str = "linear", quat_act: str = "linear",
                  fl_act: str = "linear") -> torch.Tensor:
    """`[..., 9]` raw encoding -> activated: translation [:3], quaternion XYZW [3:7], FoV [7:] (radians)."""
    t = base_pose_act(pred_pose_enc[..., :3], trans_act)
    q = base_pose_act(pred_pose_enc[..., 3:7], quat_act)
    fov = base_pose_act(pred_pose_enc[..., 7:], fl_act)
    return torch.cat([t, q, fov], dim=-1)


def activate_head(out: torch.Tensor, activation: str = "norm_exp", conf_activation: str = "expp1"
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """`[N, C, H, W]` -> (prediction `[N, H, W, C-1]`, confidence `[N, H, W]`); the last channel is confidence."""
    fmap = out.permute(0, 2, 3, 1)
    xyz, conf = fmap[..., :-1], fmap[..., -1]
    if activation == "norm_exp":
        d = xyz.norm(dim=-1, keepdim=True).clamp(min=1e-8)
        pred = xyz / d * torch.expm1(d)
    elif activation == "norm":
        pred = xyz / xyz.norm(dim=-1, keepdim=True)
    elif activation == "exp":
        pred = torch.exp(xyz)
    elif activation == "relu":
        pred = F.relu(xyz)
    elif activation == "inv_log":
        pred = inverse_log_transform(xyz)
    elif activation == "xy_inv_log":
        xy, z = xyz.split([2, 1], dim=-1)
        z = inverse_log_transform(z)
        pred = torch.cat([xy * z, z], dim=-1)
    elif activation == "sigmoid":
        pred = torch.sigmoid(xyz)
    elif activation == "linear":
        pred = xyz
    else:
        raise ValueError(f"Unknown activation: {activation}")
    if conf_activation == "expp1":
        conf = 1 + conf.exp()
    elif conf_activation == "expp0":
        conf = conf.exp()
    elif conf_activation == "sigmoid":
        conf = torch.sigmoid(conf)
    else:
        raise ValueError(f"Unknown conf_activation: {conf_activation}")
    return pred, conf
