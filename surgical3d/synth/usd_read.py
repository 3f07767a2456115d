"""USD → draw scene: what the rasteriser draws, read from a stage alone.

Everything comes from the stage (meshes, UsdPreviewSurface materials and textures, UsdLux
lights, the two cameras and /Render products), so what usdview shows is what we render; the
stage's ``metersPerUnit`` is honoured.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from .. import stereo_rig
from ..assets import triangulate
from ..errors import AssetError
from .raster import DrawLight, DrawMaterial, DrawMesh, DrawScene
from .usd_common import FILM_PRIMVAR, INSTANCE_ID_KEY, blackbody_rgb


def _np(value: Any, dtype=np.float64) -> np.ndarray:
    return np.asarray(value, dtype=dtype)


def _primvar_corners(
    values: np.ndarray, interp: str, indices: np.ndarray, counts: np.ndarray, n_points: int, name: str, prim: str
) -> np.ndarray:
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


def _authored_primvar(prim, name: str, indices: np.ndarray, counts: np.ndarray, n_points: int) -> np.ndarray | None:
    """Primvar ``name`` of a mesh prim, one float32 value per face corner; None when it has none."""
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    if not (pv and pv.HasValue()):
        return None
    vals = _np(pv.ComputeFlattened(), np.float32)
    return _primvar_corners(vals, pv.GetInterpolation(), indices, counts, n_points, name, str(prim.GetPath()))


def _read_material(prim, texture_cache: dict[str, np.ndarray]) -> DrawMaterial:
    """The UsdPreviewSurface bound to ``prim`` (diffuseColor constant or from a UsdUVTexture,
    roughness, metallic, ior, clearcoat, clearcoatRoughness); no material gives grey."""
    from pxr import UsdShade

    mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if not mat:
        return DrawMaterial()
    shader = mat.ComputeSurfaceSource()[0]
    if not shader or shader.GetIdAttr().Get() != "UsdPreviewSurface":
        return DrawMaterial()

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
                texture_cache[path] = np.ascontiguousarray(img[..., ::-1])
            tex = texture_cache[path]
            color = (1.0, 1.0, 1.0)
    return DrawMaterial(
        **_custom(mat.GetPrim(), _SHADING_ATTRS),
        base_color=cast(tuple[float, float, float], tuple(float(c) for c in color)),
        texture=tex,
        roughness=float(value("roughness", 0.5)[0]),
        metallic=float(value("metallic", 0.0)[0]),
        ior=float(value("ior", 1.5)[0]),
        clearcoat=float(value("clearcoat", 0.0)[0]),
        clearcoat_roughness=float(value("clearcoatRoughness", 0.01)[0]),
    )


#: The renderer's custom attributes (written by :mod:`.usd_write`) → DrawMaterial fields.
_SHADING_ATTRS = {
    "surgical3d:detail": "detail",
    "surgical3d:relief": "relief_m",
    "surgical3d:scatter": "scatter",
    "surgical3d:vesselColor": "vessel_rgb",
    "surgical3d:scatterColor": "scatter_rgb",
    "surgical3d:detailOffset": "detail_offset",
    "surgical3d:filmColor": "film_color",
}
#: ... and the camera head's, on each UsdGeom.Camera → keys of a stage_cameras entry.
_CAMERA_HEAD_ATTRS = {
    "surgical3d:autoExposureTarget": "auto_exposure_target",
    "surgical3d:autoExposurePeak": "auto_exposure_peak",
    "surgical3d:autoExposureRangeEv": "auto_exposure_range_ev",
    "surgical3d:exposureCompensationEv": "exposure_compensation_ev",
    "surgical3d:whiteBalance": "white_balance",
}


def _custom(prim, names: dict[str, str]) -> dict[str, Any]:
    """The authored ones of ``names`` (attribute → key) on ``prim``: floats, or tuples of them."""
    out: dict[str, Any] = {}
    for attr_name, key in names.items():
        attr = prim.GetAttribute(attr_name)
        v = attr.Get() if attr else None
        if v is not None:
            out[key] = float(v) if isinstance(v, int | float) else tuple(float(x) for x in v)
    return out


def _instance_id(prim) -> int:
    p = prim
    while p and p.GetPath().pathString != "/":
        v = p.GetCustomDataByKey(INSTANCE_ID_KEY)
        if v is not None:
            return int(v)
        p = p.GetParent()
    return 0


def _color_temperature_rgb(light) -> np.ndarray:
    color = _np(light.GetColorAttr().Get() or (1.0, 1.0, 1.0))
    if light.GetEnableColorTemperatureAttr().Get():
        color = color * _np(blackbody_rgb(float(light.GetColorTemperatureAttr().Get() or 6500.0)))
    return color


def _radiance(light) -> np.ndarray:
    """RGB ``intensity * 2^exposure * colour`` (colour times its colour temperature's tint)."""
    intensity = float(light.GetIntensityAttr().Get() or 0.0) * 2.0 ** float(light.GetExposureAttr().Get() or 0.0)
    return intensity * _color_temperature_rgb(light)


def _read_light(prim, light, M: np.ndarray) -> DrawLight:
    from pxr import UsdLux

    radiance = _radiance(light)
    direction = -M[:3, 2] / max(np.linalg.norm(M[:3, 2]), 1e-30)  # UsdLux lights emit along -z
    if prim.IsA(UsdLux.DistantLight):
        return DrawLight("distant", radiance, direction=direction)
    out = DrawLight("local", radiance, position=M[:3, 3].copy(), direction=direction)
    if prim.HasAPI(UsdLux.ShapingAPI):
        shaping = UsdLux.ShapingAPI(prim)
        cone = np.radians(float(shaping.GetShapingConeAngleAttr().Get() or 180.0))
        soft = float(shaping.GetShapingConeSoftnessAttr().Get() or 0.0)
        if cone < np.pi:
            outer = min(cone, np.pi - 1e-3)
            out.cos_outer = float(np.cos(outer))
            out.cos_inner = float(max(np.cos(outer * (1.0 - soft)), out.cos_outer + 1e-6))
        out.focus = max(float(shaping.GetShapingFocusAttr().Get() or 0.0), 0.0)
    return out


def stage_to_scene(stage, textures: dict[str, np.ndarray] | None = None) -> DrawScene:
    """The stage's visible meshes (in metres, per-corner attributes, triangulated) and lights.
    ``textures`` maps texture paths to sRGB arrays already in memory (else files are read)."""
    from pxr import Usd, UsdGeom, UsdLux

    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    scale = np.diag([mpu, mpu, mpu, 1.0])
    scene = DrawScene(meshes=[], lights=[])
    texture_cache: dict[str, np.ndarray] = dict(textures or {})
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
            tris, _face = triangulate(counts, idx)
            pos = pts[idx]  # per corner
            normals = mesh.GetNormalsAttr().Get()
            nrm = None
            if normals is not None and len(normals):
                nrm = _primvar_corners(
                    _np(normals, np.float32),
                    mesh.GetNormalsInterpolation(),
                    idx,
                    counts,
                    len(pts),
                    "normals",
                    str(prim.GetPath()),
                )
            uv = _authored_primvar(prim, "st", idx, counts, len(pts))
            if uv is not None:
                uv = np.c_[uv[:, 0], 1.0 - uv[:, 1]]  # USD st has v up; texture row 0 is the top
            film = _authored_primvar(prim, FILM_PRIMVAR, idx, counts, len(pts))
            # Culled only where doubleSided is authored false (our writer does so for closed,
            # outward-wound solids); unauthored (USD's default false) stays two-sided, as meshes
            # from elsewhere need not be wound consistently.
            ds = mesh.GetDoubleSidedAttr()
            double_sided = not ds.HasAuthoredValue() or bool(ds.Get())
            if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
                tris = tris[:, ::-1]
            if nrm is None:
                # Flat shading: face normals per corner.
                tri_pos = pos[tris]
                fn = np.cross(tri_pos[:, 1] - tri_pos[:, 0], tri_pos[:, 2] - tri_pos[:, 0])
                fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
                nrm = np.zeros_like(pos)
                nrm[tris.ravel()] = np.repeat(fn, 3, axis=0)
            M = scale @ _np(xcache.GetLocalToWorldTransform(prim)).T
            scene.meshes.append(
                DrawMesh(
                    pos,
                    nrm,
                    uv,
                    tris.astype(np.uint32),
                    _read_material(prim, texture_cache),
                    _instance_id(prim),
                    M,
                    film,
                    double_sided,
                )
            )
        elif (
            prim.HasAPI(UsdLux.LightAPI)
            or prim.IsA(UsdLux.BoundableLightBase)
            or prim.IsA(UsdLux.NonboundableLightBase)
        ):
            light = UsdLux.LightAPI(prim)
            M = scale @ _np(xcache.GetLocalToWorldTransform(prim)).T
            if prim.IsA(UsdLux.DomeLight):
                scene.ambient = scene.ambient + _radiance(light)
            else:
                scene.lights.append(_read_light(prim, light, M))
    scene.ambient = np.clip(scene.ambient, 0, None)
    return scene


def stage_cameras(stage) -> dict[str, dict[str, Any]]:
    """Read the stereo rig back from a stage: per eye, ``K`` (3, 3), ``cam2world`` (4, 4,
    OpenCV), width, height, znear, zfar. This is what the renderer and the writer use."""
    from pxr import Usd, UsdGeom, UsdRender

    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    out: dict[str, dict[str, Any]] = {}
    for eye in ("left", "right"):
        product = UsdRender.Product.Get(stage, f"/Render/{eye}")
        if not product:
            raise AssetError(stage.GetRootLayer().identifier, f"stage has no /Render/{eye} render product")
        W, H = product.GetResolutionAttr().Get()
        cam_path = product.GetCameraRel().GetTargets()[0]
        camera = UsdGeom.Camera(stage.GetPrimAtPath(cam_path))
        attrs = {
            n: float(camera.GetPrim().GetAttribute(n).Get())
            for n in (
                "focalLength",
                "horizontalAperture",
                "verticalAperture",
                "horizontalApertureOffset",
                "verticalApertureOffset",
            )
        }
        M = np.array(camera.ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64).T
        M[:3, 3] *= mpu
        zn, zf = camera.GetClippingRangeAttr().Get()
        out[eye] = {
            "K": stereo_rig.K_from_usd_camera(attrs, W, H),
            "cam2world": M @ stereo_rig.CV_TO_GL,
            "width": int(W),
            "height": int(H),
            "znear": float(zn) * mpu,
            "zfar": float(zf) * mpu,
            **_custom(camera.GetPrim(), _CAMERA_HEAD_ATTRS),
        }
    return out
