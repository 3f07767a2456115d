"""VGGT's pose encoding, both ways, and the unprojection of its depth maps (VGGT.md §7.4-7.6).

A pose encoding is [t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]: the translation and
rotation of the camera-from-world map (OpenCV axes), the quaternion scalar last, the FoVs in
radians, vertical first, for the model input size (H, W). Decoding puts the principal point at
(W/2, H/2); encoding keeps only the focal lengths (a principal point elsewhere is not encoded).
"""

from __future__ import annotations

import torch
from torch import Tensor


def quaternion_to_matrix(quaternion: Tensor) -> Tensor:
    """(..., 4) XYZW (scalar last, need not be unit) -> (..., 3, 3) rotation, s = 2 / |q|^2."""
    x, y, z, w = quaternion.unbind(-1)
    s = 2.0 / (quaternion * quaternion).sum(-1)
    rows = (
        1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),
        s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w),
        s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*quaternion.shape[:-1], 3, 3)


def pose_encoding_to_extri_intri(pose_enc: Tensor, image_size_hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Decode (B, S, 9) pose encodings for the model input size (H, W).

    Returns extrinsics (B, S, 3, 4) = [R | t], camera-from-world in OpenCV axes, and
    intrinsics (B, S, 3, 3) with f_y = (H/2)/tan(fov_h/2), f_x = (W/2)/tan(fov_w/2) and the
    principal point (W/2, H/2), no skew.
    """
    if pose_enc.shape[-1] != 9:
        raise ValueError(f"pose_enc must end in 9 values, got {tuple(pose_enc.shape)}")
    height, width = image_size_hw
    rotation = quaternion_to_matrix(pose_enc[..., 3:7])
    extrinsics = torch.cat((rotation, pose_enc[..., :3, None]), dim=-1)
    fy = (height / 2.0) / torch.tan(pose_enc[..., 7] / 2.0)
    fx = (width / 2.0) / torch.tan(pose_enc[..., 8] / 2.0)
    intrinsics = torch.zeros(*pose_enc.shape[:-1], 3, 3, dtype=pose_enc.dtype, device=pose_enc.device)
    intrinsics[..., 0, 0], intrinsics[..., 1, 1] = fx, fy
    intrinsics[..., 0, 2], intrinsics[..., 1, 2] = width / 2.0, height / 2.0
    intrinsics[..., 2, 2] = 1.0
    return extrinsics, intrinsics


def matrix_to_quaternion(rotation: Tensor) -> Tensor:
    """(..., 3, 3) rotation -> (..., 4) unit quaternion XYZW with q_w >= 0.

    Of the four ways to read q from R (each dividing by one of 2|w|, 2|x|, 2|y|, 2|z|, which
    come from the diagonal: 4w^2 = 1 + R00 + R11 + R22, 4x^2 = 1 + R00 - R11 - R22, ...) the one
    with the largest divisor is used, so no near-zero divisor loses precision; the sign is
    then fixed so that the scalar part is not negative.
    """
    if rotation.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must be (..., 3, 3), got {tuple(rotation.shape)}")
    m = rotation
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    twice = torch.sqrt(
        torch.stack((1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), dim=-1).clamp(
            min=0
        )
    )  # 2|w|, 2|x|, 2|y|, 2|z|
    # Candidate k as (w, x, y, z) * 2 * twice[k]: the products 4wx, 4xy, ... read off R.
    candidates = torch.stack(
        (
            torch.stack((twice[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01), dim=-1),
            torch.stack((m21 - m12, twice[..., 1] ** 2, m10 + m01, m02 + m20), dim=-1),
            torch.stack((m02 - m20, m10 + m01, twice[..., 2] ** 2, m12 + m21), dim=-1),
            torch.stack((m10 - m01, m20 + m02, m21 + m12, twice[..., 3] ** 2), dim=-1),
        ),
        dim=-2,
    ) / (2 * twice[..., None].clamp(min=torch.finfo(rotation.dtype).tiny))
    best = twice.argmax(dim=-1)
    wxyz = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    wxyz = torch.where(wxyz[..., :1] < 0, -wxyz, wxyz)
    return torch.cat((wxyz[..., 1:], wxyz[..., :1]), dim=-1)


def extri_intri_to_pose_encoding(extrinsics: Tensor, intrinsics: Tensor, image_size_hw: tuple[int, int]) -> Tensor:
    """Encode cameras for the model input size (H, W): the inverse of :func:`pose_encoding_to_extri_intri`.

    ``extrinsics`` (..., 3, 4) = [R | t] camera-from-world (OpenCV axes), ``intrinsics``
    (..., 3, 3). Returns (..., 9): t, the quaternion of R (XYZW, q_w >= 0), fov_h =
    2 atan((H/2)/f_y) and fov_w = 2 atan((W/2)/f_x). The principal point is not encoded.
    """
    if extrinsics.shape[-2:] != (3, 4) or intrinsics.shape[-2:] != (3, 3):
        raise ValueError(
            f"extrinsics must be (..., 3, 4) and intrinsics (..., 3, 3), got "
            f"{tuple(extrinsics.shape)} and {tuple(intrinsics.shape)}"
        )
    height, width = image_size_hw
    fov_h = 2 * torch.atan((height / 2.0) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((width / 2.0) / intrinsics[..., 0, 0])
    quaternion = matrix_to_quaternion(extrinsics[..., :3, :3])
    return torch.cat((extrinsics[..., :3, 3], quaternion, fov_h[..., None], fov_w[..., None]), dim=-1)


def unproject_depth_map(depth: Tensor, extrinsics: Tensor, intrinsics: Tensor) -> Tensor:
    """World points (..., H, W, 3) from z-depth (..., H, W[, 1]) and (..., 3, 4) / (..., 3, 3) cameras.

    Pixel (u, v) = (column, row) integer indices (no +0.5): camera point
    ((u - c_x) d / f_x, (v - c_y) d / f_y, d), world point R^T (camera point - t).
    """
    if depth.shape[-1] == 1 and depth.ndim == extrinsics.ndim + 1:
        depth = depth[..., 0]
    height, width = depth.shape[-2:]
    v, u = torch.meshgrid(
        torch.arange(height, dtype=depth.dtype, device=depth.device),
        torch.arange(width, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    k = intrinsics[..., None, None, :, :]
    x = (u - k[..., 0, 2]) * depth / k[..., 0, 0]
    y = (v - k[..., 1, 2]) * depth / k[..., 1, 1]
    cam = torch.stack((x, y, depth), dim=-1)
    rotation, translation = extrinsics[..., None, None, :, :3], extrinsics[..., None, None, :, 3]
    return ((cam - translation)[..., None, :] @ rotation)[..., 0, :]
