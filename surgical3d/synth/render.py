"""Render a USD stage offscreen: left/right RGB, z-depth in metres, instance ids.

Everything is read from the stage (meshes, UsdPreviewSurface materials and textures, UsdLux
lights, the two cameras and /Render products), so what usdview shows is what we render. The
drawing is :mod:`surgical3d.synth.raster` (our shaders in an EGL or OSMesa context): one
single-sampled pass per eye writes colour, depth and ids together, every pixel sampled at its
centre, so depth is exact to float32 (~1e-7 relative on planes).
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import subprocess
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import Surgical3DError
from .raster import DrawScene, Rasterizer, rasterizer
from .usd_read import stage_cameras, stage_to_scene

log = logging.getLogger(__name__)

_BACKEND: str | None = None


class RendererError(Surgical3DError):
    """No usable offscreen OpenGL backend."""


def _probe(platform: str) -> bool:
    """Whether our rasteriser can open an offscreen context with ``platform`` (in a child
    process, since PyOpenGL fixes its platform at first import)."""
    code = f"from surgical3d.synth.raster import rasterizer\nrasterizer({platform!r})\n"
    env = dict(os.environ, PYOPENGL_PLATFORM=platform)
    try:
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60)
    except subprocess.TimeoutExpired:
        return False
    return res.returncode == 0


def select_backend(name: str = "auto") -> str:
    """Choose the OpenGL platform before PyOpenGL is imported: ``egl``, ``osmesa``, or ``auto``
    (the environment's ``PYOPENGL_PLATFORM`` if set, else EGL, falling back to OSMesa)."""
    global _BACKEND
    if _BACKEND is not None:
        if name not in ("auto", _BACKEND):
            raise RendererError(
                f"OpenGL backend already set to {_BACKEND!r} in this process; cannot switch to {name!r}"
            )
        return _BACKEND
    if name == "auto":
        env = os.environ.get("PYOPENGL_PLATFORM")
        if env in ("egl", "osmesa"):
            name = env
        else:
            for cand, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
                if ctypes.util.find_library(lib) and _probe(cand):
                    name = cand
                    break
            else:
                raise RendererError(
                    "no offscreen OpenGL: install Mesa's EGL (libegl1 libegl-mesa0 libgl1-mesa-dri) or "
                    "OSMesa (libosmesa6); `make install` does"
                )
    if name not in ("egl", "osmesa"):
        raise RendererError(f"unknown OpenGL backend {name!r} (known: ['auto', 'egl', 'osmesa'])")
    os.environ["PYOPENGL_PLATFORM"] = name
    if "OpenGL" in sys.modules and sys.modules.get("OpenGL.platform") is not None:
        log.debug("PyOpenGL already imported; PYOPENGL_PLATFORM=%s may not take effect", name)
    _BACKEND = name
    log.info("offscreen OpenGL backend: %s", name)
    return name


@dataclass
class EyeRender:
    """One eye. rgb: (H, W, 3) uint8; depth_m: (H, W) float32, 0 = no surface;
    instances: (H, W) uint16, 0 = background; K: (3, 3); cam2world: (4, 4) OpenCV;
    ``gain``: the camera head's exposure gain (1 without auto exposure; sensor noise scales
    with it, :func:`surgical3d.synth.effects.apply_effects`)."""

    rgb: np.ndarray
    depth_m: np.ndarray
    instances: np.ndarray
    K: np.ndarray
    cam2world: np.ndarray
    gain: float = 1.0


#: The auto-exposure meter's resolution: the view scaled down by this (at least 16 px a side).
METER_DOWNSCALE = 8
#: The share of the frame's pixels kept below the peak level (the rest: highlights may clip).
METER_PEAK_QUANTILE = 0.98


def scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the same camera with the image resized by ``sx`` x ``sy`` (pixel centres at integers)."""
    Ks = np.array(K, np.float64)
    Ks[0, 0] *= sx
    Ks[1, 1] *= sy
    Ks[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return Ks


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of linear RGB (..., 3)."""
    return rgb @ np.array([0.2126, 0.7152, 0.0722], rgb.dtype)


def auto_exposure_gain(
    linear_rgb: np.ndarray,
    target: float,
    peak: float = 0.95,
    range_ev: float = 6.0,
    compensation_ev: float = 0.0,
) -> float:
    """The gain a camera head sets from a metered frame (linear RGB (h, w, 3) at unit gain):
    the centre-weighted mean luminance (a Gaussian of sigma 0.4 of the half-diagonal, pixels
    capped at 4x the median so a highlight does not darken the frame) brought to ``target`` times
    ``2^compensation_ev``, but no higher than puts the frame's 98th-percentile luminance at
    ``peak`` (highlight protection: tissue does not clip, speculars may), within
    ``2^+-range_ev``."""
    lum = luminance(np.asarray(linear_rgb, np.float64))
    h, w = lum.shape
    y, x = np.mgrid[0:h, 0:w]
    r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w / 2) ** 2 + (h / 2) ** 2) * 0.4**2)
    weight = np.exp(-0.5 * r2)
    cap = 4.0 * float(np.median(lum))  # the meter is linear, unclipped: only highlights are capped
    mean = float((np.minimum(lum, cap) * weight).sum() / weight.sum())
    hi = float(np.quantile(lum, METER_PEAK_QUANTILE))
    limit = 2.0**range_ev
    if mean <= 0:
        return limit
    gain = target * 2.0**compensation_ev / mean
    if hi > 0:
        gain = min(gain, peak / hi)
    return float(np.clip(gain, 1.0 / limit, limit))


class StageRenderer:
    """Renders stages in the process's shared GL context (see :mod:`surgical3d.synth.raster`), at
    each stage's render-product resolution. ``antialias`` adds a 4x multisampled colour pass
    (depth and ids always come from the single-sampled pass). ``close`` frees nothing: the
    context lives until the process exits."""

    def __init__(self, width: int, height: int, backend: str = "auto", antialias: bool = False):
        self.width, self.height = width, height
        self.antialias = antialias
        self._r: Rasterizer | None = rasterizer(select_backend(backend))

    def close(self) -> None:
        """Release this handle (the shared context lives until the process exits)."""
        self._r = None

    def __enter__(self) -> StageRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render_stage(self, stage, textures: dict[str, np.ndarray] | None = None) -> dict[str, EyeRender]:
        """Render both eyes of a composed stage (see :func:`surgical3d.synth.usd_read.stage_cameras`);
        ``textures`` as from :func:`surgical3d.synth.usd_write.build_stage`."""
        cams = stage_cameras(stage)
        return self.render_scene(stage_to_scene(stage, textures), cams)

    def upload(self, scene: DrawScene) -> list[dict[str, Any]]:
        """Upload ``scene``'s meshes once, for many :meth:`render_scene` calls (``static=``) in
        which only other meshes move; free them with :meth:`release`."""
        if self._r is None:
            raise RendererError("this StageRenderer was closed")
        return self._r.upload(scene)

    def release(self, items: list[dict[str, Any]]) -> None:
        """Free what :meth:`upload` returned."""
        if self._r is not None:
            self._r.release(items)

    def render_scene(
        self, scene: DrawScene, cams: dict[str, dict[str, Any]], static: list[dict[str, Any]] | None = None
    ) -> dict[str, EyeRender]:
        """Render ``scene`` from each camera: ``cams[eye]`` holds K, cam2world (OpenCV), width,
        height, znear, zfar. ``static``: meshes uploaded before (:meth:`upload`) drawn with
        ``scene.meshes``, which alone are uploaded (and freed) by this call."""
        if self._r is None:
            raise RendererError("this StageRenderer was closed")
        moving = self._r.upload(scene)
        items = [*(static or []), *moving]
        try:
            return self._draw_eyes(scene, items, cams, self._exposure_gain(scene, items, cams), self.antialias)
        finally:
            self._r.release(moving)

    def _draw_eyes(
        self,
        scene: DrawScene,
        items: list[dict[str, Any]],
        cams: dict[str, dict[str, Any]],
        gain: float,
        antialias: bool,
        layers: dict[str, int] | None = None,
    ) -> dict[str, EyeRender]:
        """Draw ``items`` from each camera at exposure ``gain`` (times the camera's white
        balance), over each eye's base layer when ``layers`` is given."""
        assert self._r is not None
        out = {}
        for eye, cam in cams.items():
            c2w = np.asarray(cam["cam2world"], np.float64)
            wb = cam.get("white_balance", (1.0, 1.0, 1.0))
            rgb, depth, ids = self._r.draw(
                scene,
                items,
                cam["K"],
                np.linalg.inv(c2w),
                cam["width"],
                cam["height"],
                cam["znear"],
                cam["zfar"],
                antialias,
                exposure=(gain * wb[0], gain * wb[1], gain * wb[2]),
                base=None if layers is None else layers[eye],
            )
            out[eye] = EyeRender(rgb, depth, ids, cam["K"], c2w, gain)
        return out

    def exposure_gain(self, scene: DrawScene, cams: dict[str, dict[str, Any]], static: list | None = None) -> float:
        """The camera head's gain for ``scene`` (plus pre-uploaded ``static`` meshes), as
        :meth:`render_scene` meters it."""
        if self._r is None:
            raise RendererError("this StageRenderer was closed")
        moving = self._r.upload(scene)
        try:
            return self._exposure_gain(scene, [*(static or []), *moving], cams)
        finally:
            self._r.release(moving)

    def base_layers(
        self, scene: DrawScene, static: list[dict[str, Any]], cams: dict[str, dict[str, Any]], gain: float
    ) -> dict[str, int]:
        """Per eye, the pre-uploaded ``static`` meshes shaded once at exposure ``gain`` (a
        static camera: see :meth:`render_over`); free them with :meth:`release_layers`."""
        if self._r is None:
            raise RendererError("this StageRenderer was closed")
        out = {}
        for eye, cam in cams.items():
            wb = cam.get("white_balance", (1.0, 1.0, 1.0))
            out[eye] = self._r.base_layer(
                scene,
                static,
                cam["K"],
                np.linalg.inv(np.asarray(cam["cam2world"], np.float64)),
                cam["width"],
                cam["height"],
                cam["znear"],
                cam["zfar"],
                exposure=(gain * wb[0], gain * wb[1], gain * wb[2]),
            )
        return out

    def render_over(
        self, layers: dict[str, int], scene: DrawScene, cams: dict[str, dict[str, Any]], gain: float
    ) -> dict[str, EyeRender]:
        """Draw ``scene``'s meshes over each eye's base layer (:meth:`base_layers`, the same
        cameras and gain): the pixels equal a full render of both, for a fraction of its cost
        when the static part dominates. No antialiasing."""
        if self._r is None:
            raise RendererError("this StageRenderer was closed")
        items = self._r.upload(scene)
        try:
            return self._draw_eyes(scene, items, cams, gain, False, layers)
        finally:
            self._r.release(items)

    def release_layers(self, layers: dict[str, int]) -> None:
        """Free what :meth:`base_layers` made."""
        if self._r is not None:
            for fbo in layers.values():
                self._r.delete_layer(fbo)

    def _exposure_gain(self, scene: DrawScene, items: list, cams: dict[str, dict[str, Any]]) -> float:
        """The camera head's gain, the same for both eyes (one head drives both sensors): 1
        without auto exposure, else metered on the first (left) eye at 1/8 resolution."""
        assert self._r is not None
        cam = next(iter(cams.values()))
        target = float(cam.get("auto_exposure_target", 0.0))
        if target <= 0:
            return 1.0
        W, H = cam["width"], cam["height"]
        w, h = max(16, round(W / METER_DOWNSCALE)), max(16, round(H / METER_DOWNSCALE))
        wb = cam.get("white_balance", (1.0, 1.0, 1.0))
        lin = self._r.meter(
            scene,
            items,
            scaled_K(cam["K"], w / W, h / H),
            np.linalg.inv(np.asarray(cam["cam2world"], np.float64)),
            w,
            h,
            cam["znear"],
            cam["zfar"],
            exposure=(float(wb[0]), float(wb[1]), float(wb[2])),
        )
        return auto_exposure_gain(
            lin,
            target,
            float(cam.get("auto_exposure_peak", 0.95)),
            float(cam.get("auto_exposure_range_ev", 6.0)),
            float(cam.get("exposure_compensation_ev", 0.0)),
        )
