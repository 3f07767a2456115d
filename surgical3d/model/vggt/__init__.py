"""VGGT (Visual Geometry Grounded Transformer), checkpoint-compatible with ``facebook/VGGT-1B``.

``build_vggt(preset)`` makes a randomly initialised model (presets ``vggt-1b``, ``vggt-tiny``),
``load_vggt_checkpoint(path)`` rebuilds and strictly loads the official ``model.pt`` (its track
head dropped by name) or a safetensors copy, ``save_vggt_checkpoint(model, path)`` writes the
official layout. ``model(images)`` returns the official prediction dict; see ``VGGT.forward``.
The original VGGT-1B weights are under a non-commercial licence.
"""

from .config import VGGTConfig, register_vggt_preset, vggt_preset_config, vggt_preset_names
from .io import (
    TRACK_HEAD_PREFIX,
    LoadedVGGTCheckpoint,
    infer_vggt_config,
    is_vggt_state_dict,
    load_vggt_checkpoint,
    load_vggt_state_dict,
    save_vggt_checkpoint,
)
from .network import VGGT, build_vggt
from .pose import (
    extri_intri_to_pose_encoding,
    matrix_to_quaternion,
    pose_encoding_to_extri_intri,
    quaternion_to_matrix,
    unproject_depth_map,
)

__all__ = [
    "TRACK_HEAD_PREFIX",
    "VGGT",
    "LoadedVGGTCheckpoint",
    "VGGTConfig",
    "build_vggt",
    "extri_intri_to_pose_encoding",
    "infer_vggt_config",
    "is_vggt_state_dict",
    "load_vggt_checkpoint",
    "load_vggt_state_dict",
    "matrix_to_quaternion",
    "pose_encoding_to_extri_intri",
    "quaternion_to_matrix",
    "register_vggt_preset",
    "save_vggt_checkpoint",
    "unproject_depth_map",
    "vggt_preset_config",
    "vggt_preset_names",
]
