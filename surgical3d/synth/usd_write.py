"""Sample → USD: ``build_stage`` writes a drawn sample as a usd-core stage (UsdGeom meshes,
UsdPreviewSurface materials and textures, UsdLux lights, the stereo rig as two UsdGeom cameras
with /Render products); :mod:`.usd_read` reads such a stage back for the rasteriser."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import stereo_rig
from ..assets.geometry import outward_closed
from ..assets.textures import SHADING_KINDS, SHADING_PROFILES
from ..errors import AssetError
from ..recipe import Recipe
from .records import Sample
from .sampling import draw_sample
from .usd_common import FILM_PRIMVAR, INSTANCE_ID_KEY, blackbody_rgb, gf_matrix

#: Namespace of the renderer's custom attributes (procedural shading, camera head).
NS = "surgical3d:"


def build_stage(
    sample: Sample,
    texture_dir: str | Path,
    stage_path: str | Path | None = None,
    textures: dict[str, np.ndarray] | None = None,
):
    """The USD stage of ``sample`` (in memory, or at ``stage_path``); textures go to
    ``texture_dir`` and are referenced by path relative to the stage file when possible.
    With ``textures`` (a dict, for an in-memory stage rendered at once) nothing is written:
    each texture's sRGB array goes into it under the path the stage references, for
    :meth:`surgical3d.synth.render.StageRenderer.render_stage` to take instead of the file."""
    import cv2
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdSemantics, UsdShade, Vt

    texture_dir = Path(texture_dir)
    texture_dir.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(stage_path)) if stage_path else Usd.Stage.CreateInMemory()
    template = Sdf.Layer.FindOrOpen(str(sample.template))
    if template is None:
        raise AssetError(sample.template, "cannot open scene template")
    stage.GetRootLayer().TransferContent(template)
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    stage.GetRootLayer().customLayerData = {"surgical3d:sampleId": sample.sample_id}

    def tex_ref(path: Path) -> str:
        if stage_path:
            try:
                return "./" + str(path.resolve().relative_to(Path(stage_path).resolve().parent))
            except ValueError:
                pass
        return str(path.resolve())

    written: dict[int, str] = {}  # id(texture array) -> file, so shared textures are written once
    shading = {rec.get("id"): rec.get("shading") for rec in sample.params.get("instances", [])}
    for inst in sample.instances:
        xf = UsdGeom.Xform.Define(stage, inst.prim_path)
        xf.AddTransformOp().Set(gf_matrix(inst.object2world))
        prim = xf.GetPrim()
        prim.SetCustomDataByKey(INSTANCE_ID_KEY, inst.instance_id)
        labels = UsdSemantics.LabelsAPI.Apply(prim, "class")
        labels.CreateLabelsAttr().Set([inst.class_name])
        for part in inst.parts:
            mesh = UsdGeom.Mesh.Define(stage, f"{inst.prim_path}/{part.name}")
            mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(part.vertices.astype(np.float32)))
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(part.faces), 3, np.int32)))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(part.faces.ravel().astype(np.int32)))
            mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(part.normals.astype(np.float32)))
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            # Single-sided where that is exact: closed, outward-wound solids (a camera outside
            # sees only their fronts, so renderers may cull the backs); sheets stay two-sided.
            mesh.CreateDoubleSidedAttr(not outward_closed(part.vertices, part.faces))
            mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
            lo, hi = part.vertices.min(0), part.vertices.max(0)
            mesh.CreateExtentAttr([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])
            st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
                "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex
            )
            st.Set(Vt.Vec2fArray.FromNumpy(part.uv.astype(np.float32)))
            pooled = part.film is not None and float(np.max(part.film, initial=0.0)) > 0
            if pooled:  # pooled fluid: a per-vertex film weight, shaded by our renderer only
                film = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
                    FILM_PRIMVAR, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex
                )
                film.Set(Vt.FloatArray.FromNumpy(np.asarray(part.film, np.float32)))

            mat_name = f"{inst.prim_path.rsplit('/', 1)[1]}_{part.name}"
            mat = UsdShade.Material.Define(stage, f"/World/Looks/{mat_name}")
            shader = UsdShade.Shader.Define(stage, f"/World/Looks/{mat_name}/PreviewSurface")
            shader.CreateIdAttr("UsdPreviewSurface")
            shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(part.roughness))
            shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(float(part.metallic))
            shader.CreateInput("ior", Sdf.ValueTypeNames.Float).Set(float(part.ior))
            if part.clearcoat > 0:
                shader.CreateInput("clearcoat", Sdf.ValueTypeNames.Float).Set(float(part.clearcoat))
                shader.CreateInput("clearcoatRoughness", Sdf.ValueTypeNames.Float).Set(float(part.clearcoat_roughness))
            if part.texture is not None:
                key = id(part.texture)
                if key not in written:
                    tex_path = texture_dir / f"{sample.sample_id}_{mat_name}.png"
                    if textures is None:
                        cv2.imwrite(str(tex_path), part.texture[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
                    written[key] = tex_ref(tex_path)
                    if textures is not None:
                        textures[written[key]] = part.texture
                reader = UsdShade.Shader.Define(stage, f"/World/Looks/{mat_name}/stReader")
                reader.CreateIdAttr("UsdPrimvarReader_float2")
                reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
                tex = UsdShade.Shader.Define(stage, f"/World/Looks/{mat_name}/diffuseTexture")
                tex.CreateIdAttr("UsdUVTexture")
                tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(written[key])
                tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
                tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
                tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
                shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
                    tex.ConnectableAPI(), "rgb"
                )
            else:
                shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*part.albedo))
            if part.metallic < 0.5:
                write_shading(mat.GetPrim(), shading.get(inst.instance_id))
            if pooled:
                mat.GetPrim().CreateAttribute(f"{NS}filmColor", Sdf.ValueTypeNames.Float4, custom=True).Set(
                    Gf.Vec4f(*map(float, part.film_color))
                )
            mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
            UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)

    # The stereo rig: /World/Rig carries the left eye's pose, the right eye is a child.
    rig = UsdGeom.Xform.Get(stage, "/World/Rig")
    rig.AddTransformOp().Set(gf_matrix(sample.cam2world_left @ stereo_rig.CV_TO_GL))
    for eye, K, T_local in (
        ("left", sample.K_left, np.eye(4)),
        ("right", sample.K_right, stereo_rig.CV_TO_GL @ sample.T_left_right @ stereo_rig.CV_TO_GL),
    ):
        camera = UsdGeom.Camera.Define(stage, f"/World/Rig/{eye}")
        if eye == "right":
            camera.AddTransformOp().Set(gf_matrix(T_local))
        for name, value in stereo_rig.usd_camera_attributes(K, sample.width, sample.height).items():
            camera.GetPrim().GetAttribute(name).Set(float(value))
        camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
        camera.CreateClippingRangeAttr(Gf.Vec2f(sample.znear_m, sample.zfar_m))
        write_camera_head(camera.GetPrim(), sample.light)
        product = UsdRender.Product.Define(stage, f"/Render/{eye}")
        product.CreateResolutionAttr(Gf.Vec2i(sample.width, sample.height))
        product.CreatePixelAspectRatioAttr(1.0)
        product.CreateCameraRel().SetTargets([camera.GetPath()])
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(sample.width, sample.height))
    settings.CreateCameraRel().SetTargets([Sdf.Path("/World/Rig/left")])
    settings.CreateProductsRel().SetTargets([Sdf.Path("/Render/left"), Sdf.Path("/Render/right")])

    # The endoscope light: a point-like sphere light beside the lens, shaped into a cone.
    lt = sample.light
    light = UsdLux.SphereLight.Define(stage, "/World/Rig/light")
    T_light = np.eye(4)
    # Tilted about the camera x axis towards image up (a 30° scope's off-centre spot; OpenGL +y
    # is image up, so a positive angle turns -z towards +y).
    a = math.radians(-float(lt.get("tilt_deg", 0.0)))
    T_light[1:3, 1:3] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T_light[1, 3] = lt["offset_m"]  # beside the lens (OpenGL +y = image up)
    light.AddTransformOp().Set(gf_matrix(T_light))
    light.CreateTreatAsPointAttr(True)
    light.CreateRadiusAttr(0.0005)
    light.CreateIntensityAttr(float(lt["candela"]))
    # With auto exposure the drawn exposure is the camera's compensation (write_camera_head).
    light.CreateExposureAttr(0.0 if lt.get("auto_exposure_target", 0.0) > 0 else float(lt["exposure_ev"]))
    light.CreateEnableColorTemperatureAttr(True)
    light.CreateColorTemperatureAttr(float(lt["color_temperature_k"]))
    shaping = UsdLux.ShapingAPI.Apply(light.GetPrim())
    shaping.CreateShapingConeAngleAttr(float(lt["cone_angle_deg"]))
    shaping.CreateShapingConeSoftnessAttr(float(lt["softness"]))
    shaping.CreateShapingFocusAttr(float(lt.get("falloff_exponent", 0.0)))  # cos^focus off axis
    if lt["ambient"] > 0:
        dome = UsdLux.DomeLight.Define(stage, "/World/Fill")
        dome.CreateIntensityAttr(float(lt["ambient"]))
    for k, fill in enumerate(lt.get("fills", [])):
        fl = UsdLux.SphereLight.Define(stage, f"/World/FillLight_{k}")
        T = np.eye(4)
        T[:3, 3] = fill["position_m"]
        fl.AddTransformOp().Set(gf_matrix(T))
        fl.CreateTreatAsPointAttr(True)
        fl.CreateRadiusAttr(0.002)
        fl.CreateIntensityAttr(float(fill["candela"]))
        fl.CreateEnableColorTemperatureAttr(True)
        fl.CreateColorTemperatureAttr(float(lt["color_temperature_k"]))
    return stage


def shading_values(rec: dict | None) -> dict[str, tuple[float, ...]] | None:
    """The procedural-shading inputs of an instance's ``shading`` record (its organ type's
    :data:`~surgical3d.assets.textures.SHADING_PROFILES` entry times the drawn strengths), keyed
    by their USD attribute names; None when it has none (profile 0, or every strength 0)."""
    if not rec or int(rec.get("profile", 0)) <= 0:
        return None
    prof = SHADING_PROFILES[SHADING_KINDS[int(rec["profile"]) - 1]]
    d, b, sss = float(rec["detail"]), float(rec["bump"]), float(rec["subsurface"])
    if d <= 0 and b <= 0 and sss <= 0:
        return None
    return {
        f"{NS}detail": (prof.mottle * d, prof.vessels * d, prof.lobules * d),
        f"{NS}relief": (prof.bump_m * b, prof.micro_m * b),
        f"{NS}scatter": (prof.scatter * sss, prof.wrap),
        f"{NS}vesselColor": prof.vessel_rgb,
        f"{NS}scatterColor": prof.scatter_rgb,
        f"{NS}detailOffset": tuple(float(x) for x in rec["detail_offset"]),
    }


def write_shading(prim, rec: dict | None) -> None:
    """Custom attributes on a Material prim carrying the renderer's procedural shading (read
    back by :func:`surgical3d.synth.usd_read.stage_to_scene`; other renderers ignore them)."""
    from pxr import Sdf

    values = shading_values(rec)
    for name, v in (values or {}).items():
        tp = {2: Sdf.ValueTypeNames.Float2, 3: Sdf.ValueTypeNames.Float3}[len(v)]
        prim.CreateAttribute(name, tp, custom=True).Set(tuple(float(x) for x in v))


def camera_head_values(light: dict) -> dict[str, float | tuple[float, ...]]:
    """The camera head's settings from a sample's light record, keyed by USD attribute name:
    auto exposure (target, peak, range, compensation) when its target is > 0, and the white-
    balance channel gains (the light's colour made neutral, times the residual error)."""
    out: dict[str, float | tuple[float, ...]] = {}
    if light.get("auto_exposure_target", 0.0) > 0:
        out[f"{NS}autoExposureTarget"] = float(light["auto_exposure_target"])
        out[f"{NS}autoExposurePeak"] = float(light.get("auto_exposure_peak", 0.95))
        out[f"{NS}autoExposureRangeEv"] = float(light.get("auto_exposure_range_ev", 6.0))
        out[f"{NS}exposureCompensationEv"] = float(light.get("exposure_ev", 0.0))
    if light.get("white_balance", 0.0) > 0:
        rgb = blackbody_rgb(float(light["color_temperature_k"]))
        out[f"{NS}whiteBalance"] = (
            rgb[1] / rgb[0] * (1.0 + float(light.get("white_balance_error_r", 0.0))),
            1.0,
            rgb[1] / rgb[2] * (1.0 + float(light.get("white_balance_error_b", 0.0))),
        )
    return out


def write_camera_head(prim, light: dict) -> None:
    """Custom attributes on a UsdGeom.Camera carrying auto exposure and white balance."""
    from pxr import Sdf

    for name, v in camera_head_values(light).items():
        if isinstance(v, tuple):
            prim.CreateAttribute(name, Sdf.ValueTypeNames.Float3, custom=True).Set(v)
        else:
            prim.CreateAttribute(name, Sdf.ValueTypeNames.Float, custom=True).Set(v)


def compose_to_file(recipe: Recipe, index: int, out: str | Path) -> Path:
    """Write sample ``index`` of ``recipe`` as a flattened, self-contained .usda file (textures in
    a folder beside it): ``surgical3d compose``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sample = draw_sample(recipe, index)
    stage = build_stage(sample, out.parent / f"{out.stem}_textures", stage_path=out)
    stage.GetRootLayer().Save()
    return out


def validate_stage(stage) -> list[str]:
    """Run every validator usd-core registers on ``stage``; the errors' messages (empty: clean)."""
    from pxr import UsdValidation

    reg = UsdValidation.ValidationRegistry()
    names = [m.name for m in reg.GetAllValidatorMetadata()]
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadValidatorsByName(names))
    errors = ctx.Validate(stage)
    return [
        f"{e.GetName()}: {e.GetMessage()}" for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error
    ]
