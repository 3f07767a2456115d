"""Render a USD stage offscreen with pyrender: left/right RGB, z-depth in metres, instance ids.

Everything is read from the stage (meshes, UsdPreviewSurface materials and textures, UsdLux
lights, the two cameras and /Render products), so what usdview shows is what we render.

Exactness (measured on Mesa llvmpipe, pyrender 0.1.45):
- pyrender samples pixel (u, v) at window position (u + 0.5, v + 0.5), so an OpenCV K maps to
  ``IntrinsicsCamera(fx, fy, cx + 0.5, cy + 0.5)``.
- Its default pass renders into a 4x multisampled buffer and its depth blit keeps one sample
  off the pixel centre (errors ~1e-4 relative, worse at outlines). We take depth and instance
  ids from the ``SEG`` pass instead, which disables multisampling, so every pixel is sampled
  at its centre (~1e-7 relative on planes); RGB keeps the antialiased pass.
"""

from __future__ import annotations

import atexit
import ctypes.util
import logging
import os
import subprocess
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import AssetError, Surgical3DError

log = logging.getLogger(__name__)

_BACKEND: str | None = None


class RendererError(Surgical3DError):
    """No usable offscreen OpenGL backend."""


def _probe(platform: str) -> bool:
    """Whether pyrender can open an offscreen context with ``platform`` (in a child process,
    since PyOpenGL fixes its platform at first import)."""
    code = (
        "import numpy as np\n"
        "np.infty = getattr(np, 'infty', np.inf)\n"
        "import pyrender\nr = pyrender.OffscreenRenderer(8, 8)\nr.delete()\n"
    )
    env = dict(os.environ, PYOPENGL_PLATFORM=platform)
    try:
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60)
    except subprocess.TimeoutExpired:
        return False
    return res.returncode == 0


def select_backend(name: str = "auto") -> str:
    """Choose the OpenGL platform before pyrender is imported: ``egl``, ``osmesa``, or ``auto``
    (the environment's ``PYOPENGL_PLATFORM`` if set, else EGL, falling back to OSMesa)."""
    global _BACKEND
    if _BACKEND is not None:
        if name not in ("auto", _BACKEND):
            raise RendererError(f"OpenGL backend already set to {_BACKEND!r} in this process; cannot switch to {name!r}")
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


def _pyrender():
    if not hasattr(np, "infty"):
        np.inf = np.inf  # pyrender 0.1.45 still uses the alias that numpy 2 removed
    if _BACKEND is None:
        select_backend("auto")
    import pyrender

    return pyrender


@dataclass
class EyeRender:
    """One eye. rgb: (H, W, 3) uint8; depth_m: (H, W) float32, 0 = no surface;
    instances: (H, W) uint16, 0 = background; K: (3, 3); cam2world: (4, 4) OpenCV."""

    rgb: np.ndarray
    depth_m: np.ndarray
    instances: np.ndarray
    K: np.ndarray
    cam2world: np.ndarray


# --------------------------------------------------------------------------------------------
# Stage → pyrender scene


def _np(value: Any, dtype=np.float64) -> np.ndarray:
    return np.asarray(value, dtype=dtype)


def _triangulate(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons: (T, 3) corner positions into ``indices`` and the face of each."""
    if np.all(counts == 3):
        n = len(counts)
        return np.arange(3 * n).reshape(n, 3), np.arange(n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tris, face = [], []
    for f, (s, c) in enumerate(zip(starts, counts, strict=True)):
        for k in range(1, c - 1):
            tris.append((s, s + k, s + k + 1))
            face.append(f)
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3), np.asarray(face, dtype=np.int64)


def _primvar_corners(values: np.ndarray, interp: str, indices: np.ndarray, counts: np.ndarray,
                     n_points: int, name: str, prim: str) -> np.ndarray:
    """Expand a primvar to one value per face corner."""
    if interp in ("vertex", "varying"):
        if len(values) != n_points:
            raise AssetError(prim, f"{name} has {len(values)} values for {n_points} points")
        return values[indices]
    if interp == "faceVarying":
        if len(values) != len(indices):
            raise AssetError(prim, f"{name} has {len(values)} faceVarying values for {len(indices)} corners")
        return values
    if interp == "uniform":
        return np.repeat(values, counts, axis=0)
    if interp == "constant":
        return np.repeat(values[:1], len(indices), axis=0)
    raise AssetError(prim, f"unsupported {name} interpolation {interp!r}")


def _read_material(prim, pyrender, texture_cache: dict[str, Any]):
    from pxr import UsdShade

    mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    base = [0.5, 0.5, 0.5, 1.0]
    kw: dict[str, Any] = {"metallicFactor": 0.0, "roughnessFactor": 0.5}
    if not mat:
        return pyrender.MetallicRoughnessMaterial(baseColorFactor=base, **kw)
    shader = mat.ComputeSurfaceSource()[0]
    if not shader or shader.GetIdAttr().Get() != "UsdPreviewSurface":
        return pyrender.MetallicRoughnessMaterial(baseColorFactor=base, **kw)

    def value(name, default):
        inp = shader.GetInput(name)
        if not inp:
            return default, None
        src = inp.GetConnectedSources()[0]
        if src:
            return default, src[0].source
        v = inp.Get()
        return (default if v is None else v), None

    color, color_src = value("diffuseColor", (0.18, 0.18, 0.18))
    rough, _ = value("roughness", 0.5)
    metal, _ = value("metallic", 0.0)
    opacity, _ = value("opacity", 1.0)
    kw = {"metallicFactor": float(metal), "roughnessFactor": float(rough)}
    tex = None
    if color_src is not None:
        tex_shader = UsdShade.Shader(color_src.GetPrim())
        file_input = tex_shader.GetInput("file")
        asset = file_input.Get() if file_input else None
        path = asset.resolvedPath or asset.path if asset is not None else ""
        if path:
            if path not in texture_cache:
                import cv2

                img = cv2.imread(path, cv2.IMREAD_COLOR)
                if img is None:
                    raise AssetError(path, f"cannot read texture of {prim.GetPath()}")
                texture_cache[path] = pyrender.Texture(source=np.ascontiguousarray(img[..., ::-1]),
                                                       source_channels="RGB")
            tex = texture_cache[path]
        color = (1.0, 1.0, 1.0)
    base = [float(color[0]), float(color[1]), float(color[2]), float(opacity)]
    return pyrender.MetallicRoughnessMaterial(baseColorFactor=base, baseColorTexture=tex, **kw)


def _instance_id(prim) -> int:
    from .compose import INSTANCE_ID_KEY

    p = prim
    while p and p.GetPath().pathString != "/":
        v = p.GetCustomDataByKey(INSTANCE_ID_KEY)
        if v is not None:
            return int(v)
        p = p.GetParent()
    return 0


def _color_temperature_rgb(light) -> np.ndarray:
    from .compose import _blackbody_rgb

    color = _np(light.GetColorAttr().Get() or (1.0, 1.0, 1.0))
    if light.GetEnableColorTemperatureAttr().Get():
        color = color * _np(_blackbody_rgb(float(light.GetColorTemperatureAttr().Get() or 6500.0)))
    return color


def stage_to_scene(stage):
    """A pyrender scene of the stage's meshes and lights, and the SEG colour of each mesh node."""
    from pxr import Usd, UsdGeom, UsdLux

    pyrender = _pyrender()
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    scale = np.diag([mpu, mpu, mpu, 1.0])
    ambient = np.zeros(3)
    nodes_seg: dict[Any, np.ndarray] = {}
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=[0.0, 0.0, 0.0])
    texture_cache: dict[str, Any] = {}
    xcache = UsdGeom.XformCache(Usd.TimeCode.Default())
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            img = UsdGeom.Imageable(prim)
            if img.ComputeVisibility() == UsdGeom.Tokens.invisible:
                continue
            mesh = UsdGeom.Mesh(prim)
            pts = _np(mesh.GetPointsAttr().Get(), np.float32)
            counts = _np(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
            idx = _np(mesh.GetFaceVertexIndicesAttr().Get(), np.int64)
            if len(pts) == 0 or len(counts) == 0:
                continue
            tris, _face = _triangulate(counts, idx)
            pos = pts[idx]  # per corner
            normals = mesh.GetNormalsAttr().Get()
            nrm = None
            if normals is not None and len(normals):
                nrm = _primvar_corners(_np(normals, np.float32), mesh.GetNormalsInterpolation(), idx, counts,
                                       len(pts), "normals", str(prim.GetPath()))
            uv = None
            st = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
            if st and st.HasValue():
                vals = _np(st.ComputeFlattened(), np.float32)
                uv = _primvar_corners(vals, st.GetInterpolation(), idx, counts, len(pts), "st", str(prim.GetPath()))
                uv = np.c_[uv[:, 0], 1.0 - uv[:, 1]]  # USD st has v up; pyrender images have row 0 on top
            if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
                tris = tris[:, ::-1]
            material = _read_material(prim, pyrender, texture_cache)
            if nrm is None:
                # Flat shading: pyrender computes nothing itself, so give face normals per corner.
                tri_pos = pos[tris]
                fn = np.cross(tri_pos[:, 1] - tri_pos[:, 0], tri_pos[:, 2] - tri_pos[:, 0])
                fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
                nrm = np.zeros_like(pos)
                nrm[tris.ravel()] = np.repeat(fn, 3, axis=0)
            primitive = pyrender.Primitive(
                positions=pos, normals=nrm, texcoord_0=uv, indices=tris.astype(np.uint32),
                material=material, mode=pyrender.constants.GLTF.TRIANGLES)
            M = _np(xcache.GetLocalToWorldTransform(prim)).T
            node = scene.add(pyrender.Mesh([primitive]), pose=scale @ M)
            iid = _instance_id(prim)
            nodes_seg[node] = np.array([iid & 255, (iid >> 8) & 255, 0], dtype=np.uint8)
        elif prim.HasAPI(UsdLux.LightAPI) or prim.IsA(UsdLux.BoundableLightBase) or prim.IsA(
                UsdLux.NonboundableLightBase):
            light = UsdLux.LightAPI(prim)
            intensity = float(light.GetIntensityAttr().Get() or 0.0) * 2.0 ** float(
                light.GetExposureAttr().Get() or 0.0)
            color = _color_temperature_rgb(light)
            M = scale @ _np(xcache.GetLocalToWorldTransform(prim)).T
            M[:3, :3] /= np.linalg.norm(M[:3, :3], axis=0, keepdims=True)
            if prim.IsA(UsdLux.DomeLight):
                ambient += intensity * color
            elif prim.IsA(UsdLux.DistantLight):
                scene.add(pyrender.DirectionalLight(color=color, intensity=intensity), pose=M)
            elif prim.HasAPI(UsdLux.ShapingAPI):
                shaping = UsdLux.ShapingAPI(prim)
                cone = np.radians(float(shaping.GetShapingConeAngleAttr().Get() or 90.0))
                soft = float(shaping.GetShapingConeSoftnessAttr().Get() or 0.0)
                outer = min(cone, np.pi / 2 - 1e-3)
                scene.add(pyrender.SpotLight(color=color, intensity=intensity, innerConeAngle=outer * (1 - soft),
                                             outerConeAngle=outer), pose=M)
            else:
                scene.add(pyrender.PointLight(color=color, intensity=intensity), pose=M)
    scene.ambient_light = np.clip(ambient, 0, None)
    return scene, nodes_seg


_SHARED: dict[str, Any] = {}


def _shared_offscreen(width: int, height: int):
    """The process's one pyrender OffscreenRenderer, resized as needed. pyrender's EGL teardown
    terminates the display every context shares, so a second renderer deleted would break the
    first; one per process, freed at exit, avoids that."""
    pyrender = _pyrender()
    r = _SHARED.get("renderer")
    if r is None:
        r = pyrender.OffscreenRenderer(width, height)
        _SHARED["renderer"] = r
        atexit.register(_free_shared)
    elif (r.viewport_width, r.viewport_height) != (width, height):
        r.viewport_width, r.viewport_height = width, height
    return r


def _free_shared() -> None:
    r = _SHARED.pop("renderer", None)
    if r is not None:
        try:
            r.delete()
        except Exception:  # the GL library may already be unloading at interpreter exit
            log.debug("offscreen renderer teardown failed", exc_info=True)


class StageRenderer:
    """Renders stages into the process's shared offscreen GL context (resized to each stage's
    render products). Cheap to create; ``close`` is kept for symmetry and frees nothing."""

    def __init__(self, width: int, height: int, backend: str = "auto"):
        select_backend(backend)
        self._pyrender = _pyrender()
        self.width, self.height = width, height
        self._r = _shared_offscreen(width, height)

    def close(self) -> None:
        """Release this handle (the shared context lives until the process exits)."""
        self._r = None

    def __enter__(self) -> StageRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render_stage(self, stage) -> dict[str, EyeRender]:
        """Render both eyes of a composed stage (see :func:`surgical3d.compose.stage_cameras`)."""
        from .compose import stage_cameras

        cams = stage_cameras(stage)
        scene, seg = stage_to_scene(stage)
        return {eye: self.render_eye(scene, seg, cam) for eye, cam in cams.items()}

    def render_eye(self, scene, seg: dict, cam: dict[str, Any]) -> EyeRender:
        """One eye: ``cam`` holds K, cam2world (OpenCV), width, height, znear, zfar."""
        from .stereo_rig import CV_TO_GL

        pyrender = self._pyrender
        W, H = cam["width"], cam["height"]
        if self._r is None:
            raise RendererError("this StageRenderer was closed")
        if (W, H) != (self.width, self.height):
            self._r = _shared_offscreen(W, H)
            self.width, self.height = W, H
        K = cam["K"]
        camera = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5,
                                           znear=cam["znear"], zfar=cam["zfar"])
        node = scene.add(camera, pose=cam["cam2world"] @ CV_TO_GL)
        try:
            rgb, _ = self._r.render(scene, pyrender.RenderFlags.NONE)
            seg_rgb, depth = self._r.render(scene, pyrender.RenderFlags.SEG, seg)
        finally:
            scene.remove_node(node)
        inst = seg_rgb[..., 0].astype(np.uint16) | (seg_rgb[..., 1].astype(np.uint16) << 8)
        depth = np.asarray(depth, dtype=np.float32)
        return EyeRender(np.ascontiguousarray(rgb[..., :3]), depth, inst, K, cam["cam2world"])
