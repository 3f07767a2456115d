"""The VGGT model: aggregator plus camera, depth and point heads (pose encodings: :mod:`.pose`).

``VGGT(cfg)(images)`` returns the official prediction dict (VGGT.md §8). Pose encodings are
[t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]: the translation and rotation of the
camera-from-world map (OpenCV axes), the quaternion scalar last, the FoVs in radians, vertical
first. Frame 0's camera defines the world frame.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from .aggregator import Aggregator
from .config import VGGTConfig, vggt_preset_config
from .heads import CameraHead, DPTHead
from .pose import pose_encoding_to_extri_intri, quaternion_to_matrix, unproject_depth_map

__all__ = ["VGGT", "build_vggt", "pose_encoding_to_extri_intri", "quaternion_to_matrix", "unproject_depth_map"]


class VGGT(nn.Module):
    """Visual Geometry Grounded Transformer (without the track head). Eval mode for inference."""

    def __init__(self, cfg: VGGTConfig):
        super().__init__()
        self.config = cfg
        self.aggregator = Aggregator(cfg)
        dim_in = cfg.head_dim_in
        self.camera_head = (
            CameraHead(dim_in, cfg.camera_trunk_depth, cfg.camera_num_heads) if cfg.enable_camera else None
        )
        self.point_head = self._dpt_head(cfg, 4, "inv_log") if cfg.enable_point else None
        self.depth_head = self._dpt_head(cfg, 2, "exp") if cfg.enable_depth else None

    @staticmethod
    def _dpt_head(cfg: VGGTConfig, output_dim: int, activation: str) -> DPTHead:
        return DPTHead(
            cfg.head_dim_in,
            output_dim,
            activation,
            patch_size=cfg.patch_size,
            features=cfg.dpt_features,
            out_channels=cfg.dpt_out_channels,
            layers=cfg.dpt_layers,
        )

    def _check_images(self, images: Tensor) -> Tensor:
        if images.ndim == 4:
            images = images.unsqueeze(0)
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, S, 3, H, W) or (S, 3, H, W), got {tuple(images.shape)}")
        if not images.is_floating_point():
            raise ValueError(f"images must be floats in [0, 1], got dtype {images.dtype}")
        height, width = images.shape[-2:]
        p = self.config.patch_size
        if height % p or width % p:
            raise ValueError(f"image size {height}x{width} is not a multiple of the patch {p}")
        return images

    def forward(self, images: Tensor) -> dict[str, Any]:
        """Predict cameras, depth and points for each sequence of frames.

        ``images``: (B, S, 3, H, W) float in [0, 1] (a 4-D (S, 3, H, W) input gets B = 1); H and
        W multiples of the patch (14). Returns, for the enabled heads:

        - ``pose_enc`` (B, S, 9): the last camera iteration; ``pose_enc_list``: all 4, each (B, S, 9);
        - ``depth`` (B, S, H, W, 1) > 0 (z-depth, up to scale) and ``depth_conf`` (B, S, H, W) >= 1;
        - ``world_points`` (B, S, H, W, 3) in frame 0's camera frame and ``world_points_conf``
          (B, S, H, W) >= 1;
        - ``images`` (B, S, 3, H, W), the batched input, in eval mode only.

        The heads run in float32 with autocast disabled; the aggregator may run under autocast.
        """
        images = self._check_images(images)
        tokens, patch_start_idx = self.aggregator(images)
        predictions: dict[str, Any] = {}
        with torch.autocast(device_type=images.device.type, enabled=False):
            if self.camera_head is not None:
                poses = self.camera_head(tokens)
                predictions["pose_enc"] = poses[-1]
                predictions["pose_enc_list"] = poses
            if self.depth_head is not None:
                depth, depth_conf = self.depth_head(tokens, images, patch_start_idx)
                predictions["depth"], predictions["depth_conf"] = depth, depth_conf
            if self.point_head is not None:
                points, points_conf = self.point_head(tokens, images, patch_start_idx)
                predictions["world_points"], predictions["world_points_conf"] = points, points_conf
        if not self.training:
            predictions["images"] = images
        return predictions


def build_vggt(preset: str | VGGTConfig = "vggt-1b", **overrides: Any) -> VGGT:
    """A randomly initialised VGGT from a preset name (``vggt-1b``, ``vggt-tiny``) or a config."""
    cfg = vggt_preset_config(preset, **overrides) if isinstance(preset, str) else preset.replace(**overrides)
    return VGGT(cfg)
