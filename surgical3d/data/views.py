"""One shard row → a pair of DUSt3R / MASt3R view dicts (decode, crop / resize, jitter, swap).

Frames (docs/DESIGN.md "Point maps"): ``pts3d`` of both views is in the camera frame of the first
view, ``X_first = inv(cam2world_first) · cam2world_view · (depth · K⁻¹ [u, v, 1])``, and
``camera_pose`` is the view's pose relative to the first view (identity for view 1,
``T_left_right`` for the right view of an unswapped pair). The first view is the left camera
unless the pair was swapped, so ``Regr3D`` gives the same target whether it reads ``pts3d``
directly or moves it by ``inv(camera_pose_1)``. The stored world pose stays in ``cam2world``.

Rows without right depth (pseudo-labels): the right view's ``depthmap`` is zeros,
``valid_mask`` all False and ``pts3d`` zeros, so it gives no supervision; such pairs are never
swapped, so view 1 always carries depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..dataset import MAX_SIDE, REQUIRED_COLUMNS, decode_bgr, decode_u16
from .geometry import CropResize, plan_crop, pointmap, resize_depth, resize_image, resize_nearest

#: DUSt3R's training ColorJitter(brightness, contrast, saturation, hue).
DUST3R_JITTER = (0.5, 0.5, 0.5, 0.1)

EYES = ("left", "right")


class RowDecodeError(ValueError):
    """A cell of a row cannot be decoded; ``column`` names it. Turned into ShardError by the caller."""

    def __init__(self, column: str, reason: str):
        self.column, self.reason = column, reason
        super().__init__(f"{column}: {reason}")


@dataclass(frozen=True)
class ViewOptions:
    """How a row becomes views.

    crop: "center" or "random" placement of the crop window (the same for both eyes, so a
    rectified pair stays rectified). color_jitter: (brightness, contrast, saturation, hue) as in
    torchvision's ColorJitter, drawn independently per view and applied to RGB only; None = off.
    swap_prob: probability that the right view becomes view 1. with_instances / with_confidence:
    add ``instance_mask`` (H, W) int32 and ``confidence`` (H, W) float32. hflip_prob: probability
    that the pair is mirrored left-right (:func:`mirror_view`, both views; a mirrored scene is a
    valid scene, seen by mirrored cameras). crop_zoom: (lo, hi), both >= 1: the crop window is
    the fitted one shrunk by a zoom drawn log-uniformly in [lo, hi] per pair (its pixels that many
    times finer: stereo disparities that many times larger at the same training size); (1, 1)
    draws nothing.
    """

    crop: str = "center"
    color_jitter: tuple[float, float, float, float] | None = None
    swap_prob: float = 0.0
    with_instances: bool = False
    with_confidence: bool = False
    hflip_prob: float = 0.0
    crop_zoom: tuple[float, float] = (1.0, 1.0)

    def draw_zoom(self, rng: np.random.Generator) -> float:
        """This pair's crop zoom (1.0 without drawing when the range is (1, 1))."""
        lo, hi = self.crop_zoom
        if lo == hi:
            return float(lo)
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))

    def columns(self) -> list[str]:
        """The shard columns these views read."""
        cols = list(REQUIRED_COLUMNS)
        if self.with_instances:
            cols += ["left_instances", "right_instances"]
        if self.with_confidence:
            cols += ["left_confidence", "right_confidence", "confidence_scale"]
        return cols


def _decode_bgr(row: dict[str, Any], column: str, W: int, H: int) -> np.ndarray:
    try:  # the header is checked against W x H (and the size limit) before decoding
        img = decode_bgr(row.get(column), (W, H))
    except ValueError as err:
        raise RowDecodeError(column, str(err)) from None
    if img is None:
        raise RowDecodeError(column, "is null")
    if img.shape[:2] != (H, W):
        raise RowDecodeError(column, f"is {img.shape[1]}x{img.shape[0]}, the row says {W}x{H}")
    return img


def _decode_u16(row: dict[str, Any], column: str, W: int, H: int) -> np.ndarray | None:
    try:
        img = decode_u16(row.get(column), (W, H))
    except ValueError as err:
        raise RowDecodeError(column, str(err)) from None
    if img is not None and img.shape != (H, W):
        raise RowDecodeError(column, f"is {img.shape[1]}x{img.shape[0]}, the row says {W}x{H}")
    return img


def _matrix(row: dict[str, Any], column: str, n: int) -> np.ndarray:
    value = row.get(column)
    if not isinstance(value, list | tuple | np.ndarray) or len(value) != n * n:
        raise RowDecodeError(column, f"must hold {n * n} numbers")
    try:
        M = np.asarray(value, dtype=np.float64).reshape(n, n)
    except (TypeError, ValueError):
        raise RowDecodeError(column, f"must hold {n * n} numbers") from None
    if not np.all(np.isfinite(M)):
        raise RowDecodeError(column, "holds non-finite numbers")
    return M


def _size(row: dict[str, Any], column: str) -> int:
    value = row.get(column)
    if not isinstance(value, int | np.integer) or isinstance(value, bool) or not 0 < value <= MAX_SIDE:
        raise RowDecodeError(column, f"= {value!r}: must be a whole number of pixels in 1..{MAX_SIDE}")
    return int(value)


def _scale(row: dict[str, Any], column: str, optional: bool = False) -> float | None:
    value = row.get(column)
    if value is None and optional:
        return None
    if not isinstance(value, float | int | np.floating) or isinstance(value, bool) or not 0 < value < np.inf:
        raise RowDecodeError(column, f"= {value!r}: must be a positive finite number")
    return float(value)


def color_jitter(
    bgr: np.ndarray,
    strength: tuple[float, float, float, float],
    rng: np.random.Generator,
) -> np.ndarray:
    """torchvision-style ColorJitter on a BGR image (H, W, 3) uint8 → float32 BGR in [0, 1].

    Factors: brightness and contrast and saturation uniform in [max(0, 1 - s), 1 + s], hue shift
    uniform in [-h, h] turns; applied in a random order like torchvision.
    """
    import cv2

    b, c, s, h = strength
    x: np.ndarray = bgr.astype(np.float32) * (1.0 / 255.0)
    fb, fc, fs = (float(rng.uniform(max(0.0, 1 - v), 1 + v)) for v in (b, c, s))
    fh = float(rng.uniform(-h, h))
    for op in rng.permutation(4):
        if op == 0 and b > 0:
            x *= fb
        elif op == 1 and c > 0:
            mean = float(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY).mean())
            x = (x - mean) * fc + mean
        elif op == 2 and s > 0:
            gray = cv2.cvtColor(x, cv2.COLOR_BGR2GRAY)[..., None]
            x = gray + (x - gray) * fs
        elif op == 3 and h > 0:
            hsv = cv2.cvtColor(x, cv2.COLOR_BGR2HSV)
            hsv[..., 0] = np.mod(hsv[..., 0] + fh * 360.0, 360.0)
            x = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
        np.clip(x, 0.0, 1.0, out=x)
    return x


def _normalised_rgb(bgr: np.ndarray, jitter: tuple[float, float, float, float] | None, rng: np.random.Generator):
    """BGR (H, W, 3) uint8 → torch (3, H, W) float32 RGB in [-1, 1] (DUSt3R's ImgNorm)."""
    import torch

    if jitter is None:
        chw = torch.from_numpy(np.ascontiguousarray(bgr.transpose(2, 0, 1)[::-1]))
        return chw.to(torch.float32).mul_(2.0 / 255.0).sub_(1.0)
    x = color_jitter(bgr, jitter, rng)
    chw = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)[::-1]))
    return chw.mul_(2.0).sub_(1.0)


def rgb_u8(img) -> np.ndarray:
    """A view's ``img`` (3, H, W) tensor in [-1, 1] → (H, W, 3) uint8 RGB: the exact inverse of
    the loader's normalisation (without colour jitter)."""
    x = (img.numpy().transpose(1, 2, 0) + 1.0) * 127.5
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


#: The mirror x -> -x of a camera (or world) frame, as a 4 x 4 transform.
MIRROR_X = np.diag([-1.0, 1.0, 1.0, 1.0])


def mirror_view(view: dict[str, Any]) -> dict[str, Any]:
    """The view of a left-right mirrored scene by a mirrored camera: every image-like array is
    flipped along its width (column ``u`` -> ``W - 1 - u``, exact under the pixel-centre
    convention), points have their x negated (the scene mirrored by x -> -x in view 1's frame),
    the intrinsics become ``A K diag(-1, 1, 1)`` with ``A`` the flip of pixel columns (``cx ->
    W - 1 - cx``, skew negated), and poses ``M T M`` with ``M = diag(-1, 1, 1, 1)`` (still
    rigid). Applied to both views of a pair it keeps the pair exact: each view's ``pts3d`` is
    still ``camera_pose · (depth · K⁻¹ [u, v, 1])``, and the right camera now sits on the left."""
    import torch

    W = int(view["true_shape"][1])
    out = dict(view)
    out["img"] = torch.flip(view["img"], dims=[-1])
    for key in ("depthmap", "valid_mask", "sky_mask", "instance_mask", "confidence"):
        if key in view:
            out[key] = np.ascontiguousarray(view[key][:, ::-1])
    pts = np.ascontiguousarray(view["pts3d"][:, ::-1])
    pts[..., 0] *= -1.0
    out["pts3d"] = pts
    K = view["camera_intrinsics"].astype(np.float64)
    flip_u = np.array([[-1.0, 0.0, W - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    out["camera_intrinsics"] = (flip_u @ K @ np.diag([-1.0, 1.0, 1.0])).astype(np.float32)
    for key in ("camera_pose", "cam2world"):
        out[key] = (MIRROR_X @ view[key].astype(np.float64) @ MIRROR_X).astype(np.float32)
    return out


def make_pair(
    row: dict[str, Any], resolution: tuple[int, int] | None, rng: np.random.Generator, options: ViewOptions
) -> tuple[dict[str, Any], dict[str, Any]]:
    """A shard row (dict of columns) → (view1, view2) DUSt3R view dicts at ``resolution`` (W, H)
    (None = stored size; a portrait image gets the transposed size).

    Each view: img (3, h, w) float32 tensor in [-1, 1]; true_shape (2,) int32 [h, w]; depthmap
    (h, w) float32 metres; camera_intrinsics (3, 3) float32; camera_pose (4, 4) float32 relative
    to view 1; cam2world (4, 4) float32 as stored; pts3d (h, w, 3) float32 in view 1's camera
    frame; valid_mask and sky_mask (h, w) bool; instance, label, source, eye str. The caller adds
    idx, dataset, is_metric_scale and rng. Raises RowDecodeError naming a bad column.
    """
    W, H = _size(row, "width"), _size(row, "height")
    scale = _scale(row, "depth_scale")
    assert scale is not None
    bgr = {e: _decode_bgr(row, f"{e}_image", W, H) for e in EYES}
    depth_q = {e: _decode_u16(row, f"{e}_depth", W, H) for e in EYES}
    if depth_q["left"] is None:
        raise RowDecodeError("left_depth", "is null")
    K = {e: _matrix(row, f"{e}_K", 3) for e in EYES}
    c2w = {e: _matrix(row, f"{e}_cam2world", 4) for e in EYES}

    if resolution is None:
        cr = CropResize(0, 0, W, H, W, H)
    else:
        out_w, out_h = resolution
        if H > W and out_w > out_h:
            out_w, out_h = out_h, out_w
        cr = plan_crop(W, H, out_w, out_h, mode=options.crop, rng=rng, zoom=options.draw_zoom(rng))
    swap = options.swap_prob > 0 and depth_q["right"] is not None and bool(rng.random() < options.swap_prob)
    eyes = ("right", "left") if swap else EYES
    mirror = options.hflip_prob > 0 and bool(rng.random() < options.hflip_prob)
    first_inv = np.linalg.inv(c2w[eyes[0]])

    extras: dict[str, dict[str, np.ndarray | None]] = {e: {} for e in EYES}
    if options.with_instances:
        for e in EYES:
            extras[e]["instances"] = _decode_u16(row, f"{e}_instances", W, H)
    if options.with_confidence:
        conf_scale = _scale(row, "confidence_scale", optional=True)
        for e in EYES:
            q = _decode_u16(row, f"{e}_confidence", W, H)
            extras[e]["confidence"] = (
                None if q is None else (q.astype(np.float32) * np.float32(1.0 if conf_scale is None else conf_scale))
            )

    views = []
    for k, e in enumerate(eyes):
        Kc = cr.apply_K(K[e])
        dq = depth_q[e]
        if dq is None:
            depth = np.zeros((cr.out_h, cr.out_w), np.float32)
        else:
            depth = resize_depth(dq, cr, scale)
        pose = np.eye(4) if k == 0 else first_inv @ c2w[e]
        pts = pointmap(depth, Kc, None if k == 0 else pose)
        valid = (depth > 0) & np.isfinite(depth)
        view: dict[str, Any] = {
            "img": _normalised_rgb(resize_image(bgr[e], cr), options.color_jitter, rng),
            "true_shape": np.array([cr.out_h, cr.out_w], dtype=np.int32),
            "depthmap": depth,
            "camera_intrinsics": Kc.astype(np.float32),
            "camera_pose": pose.astype(np.float32),
            "cam2world": c2w[e].astype(np.float32),
            "pts3d": pts,
            "valid_mask": valid,
            "sky_mask": np.zeros_like(valid),
            "instance": f"{row['sample_id']}/{e}",
            "label": str(row["scene_id"]),
            "source": str(row["source"]),
            "eye": e,
        }
        if options.with_instances:
            inst = extras[e]["instances"]
            view["instance_mask"] = (
                np.zeros((cr.out_h, cr.out_w), np.int32) if inst is None else resize_nearest(inst, cr).astype(np.int32)
            )
        if options.with_confidence:
            conf = extras[e]["confidence"]
            view["confidence"] = valid.astype(np.float32) if conf is None else resize_nearest(conf, cr)
        views.append(mirror_view(view) if mirror else view)
    return views[0], views[1]
