"""Compose one randomised sample as a USD stage: template + assets + stereo rig + light.

``draw_sample(recipe, index)`` draws every random value from ``default_rng([seed, index])``
(and only from it); ``build_stage(sample, texture_dir)`` turns the draw into a usd-core stage
that usdview / Omniverse open as is and that :mod:`surgical3d.render` renders.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import stereo_rig
from .assets import DEFAULT_ALBEDO, GENERATORS, Part, load_mesh
from .errors import AssetError, RecipeError
from .recipe import UNITS_M, AssetConfig, Recipe

log = logging.getLogger(__name__)

SCENES_DIR = Path(__file__).resolve().parents[1] / "scenes"
MAX_INSTANCES_PER_CLASS = 64
INSTANCE_ID_KEY = "surgical3d:instanceId"
MAX_POSE_TRIES = 50
TARGET_RADIUS_M = 0.08  # look-at points lie within this of the scene centre (x and y)


def template_path(name: str) -> Path:
    """``scenes/<name>.usda`` (or an explicit path); unknown names list the known templates."""
    p = Path(name)
    if p.suffix in (".usda", ".usd", ".usdc") and p.is_file():
        return p
    cand = SCENES_DIR / f"{name}.usda"
    if cand.is_file():
        return cand
    known = sorted(q.stem for q in SCENES_DIR.glob("*.usda"))
    raise RecipeError("scene.template", name, f"unknown scene template (known: {known})")


def instance_id(class_index: int, k: int) -> int:
    """Stable instance id of the k-th instance of the class at ``class_index`` in the recipe."""
    return class_index * MAX_INSTANCES_PER_CLASS + k + 1


def instance_table(recipe: Recipe) -> dict[str, dict[str, str]]:
    """id → {class, prim} for every instance the recipe can produce (for the manifest)."""
    table = {}
    for c, a in enumerate(recipe.scene.assets):
        n = round(a.count.bounds[1])
        for k in range(n):
            table[str(instance_id(c, k))] = {"class": a.class_name, "prim": f"{_group(a)}/{a.class_name}_{k}"}
    return table


def _group(a: AssetConfig) -> str:
    return "/World/Instruments" if a.kind == "instrument" else "/World/Anatomy"


@dataclass
class Instance:
    """One placed asset: its parts in object frame and ``object2world`` (4, 4)."""

    class_name: str
    prim_path: str
    instance_id: int
    parts: list[Part]
    object2world: np.ndarray


@dataclass
class Sample:
    """Every value drawn for one stereo pair; ``params`` is the JSON-ready record of them."""

    index: int
    sample_id: str
    scene_id: str
    width: int
    height: int
    K_left: np.ndarray
    K_right: np.ndarray
    cam2world_left: np.ndarray
    T_left_right: np.ndarray
    baseline_m: float
    light: dict[str, Any]
    effects: dict[str, float]
    znear_m: float
    zfar_m: float
    template: Path
    instances: list[Instance] = field(default_factory=list)
    params: dict[str, Any] = field(default_factory=dict)


def sample_id(recipe: Recipe, index: int) -> str:
    """Stable id of sample ``index``: ``<template>-<index:08d>``."""
    return f"{template_path(recipe.scene.template).stem}-{index:08d}"


def sample_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of sample ``index``: its content depends on (seed, index) only."""
    return np.random.default_rng([seed, index])


def _albedo(rng: np.random.Generator, a: AssetConfig) -> tuple[float, float, float]:
    ranges = a.albedo or DEFAULT_ALBEDO.get(a.kind, DEFAULT_ALBEDO["mesh"])
    return tuple(float(rng.uniform(lo, hi)) for lo, hi in ranges)  # type: ignore[return-value]


def _yaw(theta: float, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(theta), math.sin(theta)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def _frame_z_to(d: np.ndarray, origin: np.ndarray, spin: float) -> np.ndarray:
    """object2world taking object +z to unit direction ``d`` with origin at ``origin``."""
    z = d / np.linalg.norm(d)
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(spin), math.sin(spin)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, origin
    return T


def _world_vertices(inst: Instance) -> np.ndarray:
    v = np.concatenate([p.vertices for p in inst.parts])
    return stereo_rig.transform(inst.object2world, v)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0, 1))
    return float(np.linalg.norm(p - (a + t * ab)))


def _parts_for(a: AssetConfig, rng: np.random.Generator, scale: float, recipe: Recipe) -> list[Part]:
    albedo = _albedo(rng, a)
    rough = a.roughness.sample(rng)
    if a.kind == "mesh":
        path = Path(a.path)
        if not path.is_absolute():
            path = recipe.asset_dir() / path
        parts = load_mesh(path, UNITS_M[a.units], albedo, rough)
        for p in parts:
            p.vertices = p.vertices * scale
        return parts
    return GENERATORS[a.kind](rng, scale, albedo, rough)


def draw_sample(recipe: Recipe, index: int) -> Sample:
    """Draw sample ``index`` of ``recipe``: rig, pose, light, assets, effects.

    A camera never starts inside tissue nor too close to an instrument shaft; a rejected pose
    is redrawn from the same generator (the reason is logged and counted in ``params``).
    """
    r, cam, lc = recipe.render, recipe.scene.camera, recipe.scene.light
    rng = sample_rng(r.seed, index)
    W, H = r.width, r.height
    template = template_path(recipe.scene.template)

    # Stereo rig.
    fx = stereo_rig.fx_from_hfov(cam.hfov_deg.sample(rng), W)
    fy = fx * cam.fy_over_fx.sample(rng)
    cx = (W - 1) / 2 + cam.cx_offset.sample(rng) * W
    cy = (H - 1) / 2 + cam.cy_offset.sample(rng) * H
    K_left = stereo_rig.make_K(fx, fy, cx, cy)
    ratio = cam.right_fx_ratio.sample(rng)
    K_right = stereo_rig.make_K(fx * ratio, fy * ratio, cx, cy)
    baseline = cam.baseline_m.sample(rng)
    T_lr = stereo_rig.right_in_left(baseline)

    # Assets: organs rest on the tissue bed; instruments come later, aimed at the target.
    instances: list[Instance] = []
    inst_params: list[dict[str, Any]] = []
    bed_z = 0.0
    surface_items: list[tuple[AssetConfig, int]] = []
    near_items: list[tuple[AssetConfig, int]] = []
    for c, a in enumerate(recipe.scene.assets):
        (near_items if a.placement == "near_target" else surface_items).append((a, c))
    bed: Instance | None = None
    for a, c in surface_items:
        n = round(a.count.sample(rng))
        for k in range(n):
            scale = a.scale.sample(rng)
            parts = _parts_for(a, rng, scale, recipe)
            if a.kind == "tissue_bed":
                T = np.eye(4)
            else:
                xy = rng.uniform(-0.05, 0.05, 2)
                z = _bed_height(bed, xy) - 0.003 if bed is not None else bed_z
                T = _yaw(rng.uniform(0, 2 * math.pi), np.array([xy[0], xy[1], z]))
            inst = Instance(a.class_name, f"{_group(a)}/{a.class_name}_{k}", instance_id(c, k), parts, T)
            if a.kind == "tissue_bed" and bed is None:
                bed = inst
            instances.append(inst)
            inst_params.append({"class": a.class_name, "id": inst.instance_id, "scale": scale,
                                "albedo": list(parts[0].albedo), "roughness": parts[0].roughness,
                                "position_m": T[:3, 3].tolist()})
    tissue = [i for i in instances]
    if not tissue:
        raise RecipeError("scene.assets", [], "the scene needs at least one tissue asset to look at")

    # Camera pose: look at a point on an upward-facing tissue surface.
    rejected: dict[str, int] = {}
    for _ in range(MAX_POSE_TRIES):
        inst = tissue[int(rng.integers(len(tissue)))]
        wv = _world_vertices(inst)
        nrm = np.concatenate([p.normals for p in inst.parts]) @ inst.object2world[:3, :3].T
        # Look where the organs are, not past the edge of the tissue bed.
        up = np.flatnonzero((nrm[:, 2] > 0.5) & (np.abs(wv[:, :2]) < TARGET_RADIUS_M).all(1))
        pick = up[int(rng.integers(len(up)))] if len(up) else int(np.argmax(wv[:, 2]))
        target, normal = wv[pick], nrm[pick] / np.linalg.norm(nrm[pick])
        wd = cam.working_distance_m.sample(rng)
        va = math.radians(cam.view_angle_deg.sample(rng))
        az = math.radians(cam.azimuth_deg.sample(rng))
        roll = cam.roll_deg.sample(rng)
        t1 = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(normal, t1)
        d = math.cos(va) * normal + math.sin(va) * (math.cos(az) * t1 + math.sin(az) * t2)
        eye = target + wd * d
        reason = _inside_tissue(eye, instances, r.znear_m)
        if reason is None:
            break
        rejected[reason] = rejected.get(reason, 0) + 1
        log.debug("sample %d: camera pose redrawn (%s)", index, reason)
    else:
        raise RecipeError("scene.camera", rejected, f"no valid camera pose in {MAX_POSE_TRIES} draws")
    cam2world = stereo_rig.look_at_cam2world(eye, target, roll)

    # Instruments in view, pointing at the tissue near the target, shaft away from the lens.
    for a, c in near_items:
        n = round(a.count.sample(rng))
        for k in range(n):
            scale = a.scale.sample(rng)
            parts = _parts_for(a, rng, scale, recipe)
            for _ in range(MAX_POSE_TRIES):
                tip = target + np.r_[rng.uniform(-0.4, 0.4, 2) * wd * 0.5, rng.uniform(0.15, 0.5) * wd]
                elev = math.radians(rng.uniform(20, 55))
                iaz = rng.uniform(0, 2 * math.pi)
                dvec = np.array([math.cos(elev) * math.cos(iaz), math.cos(elev) * math.sin(iaz), math.sin(elev)])
                spin = rng.uniform(0, 2 * math.pi)
                far = tip + 0.2 * scale * dvec
                if _segment_distance(eye, tip, far) > 0.006 * scale + 2 * r.znear_m:
                    break
                rejected["instrument_near_lens"] = rejected.get("instrument_near_lens", 0) + 1
            T = _frame_z_to(dvec, tip, spin)
            inst = Instance(a.class_name, f"{_group(a)}/{a.class_name}_{k}", instance_id(c, k), parts, T)
            instances.append(inst)
            inst_params.append({"class": a.class_name, "id": inst.instance_id, "scale": scale,
                                "tip_m": tip.tolist(), "direction": dvec.tolist()})

    # The light at the lens, auto-exposed to the working distance (as endoscopes are).
    light = {
        "intensity": lc.intensity.sample(rng),
        "exposure_ev": lc.exposure_ev.sample(rng),
        "cone_angle_deg": lc.cone_angle_deg.sample(rng),
        "softness": lc.softness.sample(rng),
        "offset_m": lc.offset_m.sample(rng),
        "color_temperature_k": lc.color_temperature_k.sample(rng),
        "ambient": lc.ambient.sample(rng),
    }
    light["candela"] = light["intensity"] * wd**2
    eff = recipe.scene.effects
    effects = {"vignetting": eff.vignetting.sample(rng), "noise_std": eff.noise_std.sample(rng),
               "noise_seed": int(rng.integers(2**31))}

    sid = sample_id(recipe, index)
    params = {
        "index": index,
        "camera": {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "right_fx_ratio": ratio, "baseline_m": baseline,
                   "working_distance_m": wd, "view_angle_deg": math.degrees(va), "azimuth_deg": math.degrees(az),
                   "roll_deg": roll, "target_m": target.tolist(), "rejected_poses": rejected},
        "light": light,
        "effects": effects,
        "instances": inst_params,
    }
    return Sample(index, sid, sid, W, H, K_left, K_right, cam2world, T_lr, baseline, light,
                  effects, r.znear_m, r.zfar_m, template, instances, params)


def _bed_height(bed: Instance | None, xy: np.ndarray) -> float:
    if bed is None:
        return 0.0
    v = _world_vertices(bed)
    return float(v[np.argmin(np.sum((v[:, :2] - xy) ** 2, axis=1)), 2])


def _inside_tissue(eye: np.ndarray, instances: list[Instance], margin: float) -> str | None:
    """Why ``eye`` is not a valid camera centre (inside / too near tissue), or None."""
    for inst in instances:
        v = _world_vertices(inst)
        lo, hi = v.min(0) - margin, v.max(0) + margin
        if inst.class_name == "tissue_bed" or "bed" in inst.class_name:
            near = np.sum((v[:, :2] - eye[:2]) ** 2, axis=1) < (0.01) ** 2
            if near.any() and eye[2] < v[near, 2].max() + margin:
                return f"below_{inst.class_name}"
            continue
        if np.all(eye > lo) and np.all(eye < hi):
            return f"inside_{inst.class_name}"
    return None


# --------------------------------------------------------------------------------------------
# USD


def _gf_matrix(T: np.ndarray):
    from pxr import Gf

    # Gf matrices act on row vectors: store the transpose of our column-vector transform.
    return Gf.Matrix4d(*[float(x) for x in np.asarray(T, float).T.ravel()])


def _blackbody_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate linear RGB of a black body, normalised to max 1 (Tanner Helland's fit)."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, b]) / 255.0, 0, 1) ** 2.2
    return tuple(float(x) for x in rgb / rgb.max())  # type: ignore[return-value]


def build_stage(sample: Sample, texture_dir: str | Path, stage_path: str | Path | None = None):
    """The USD stage of ``sample`` (in memory, or at ``stage_path``); textures go to
    ``texture_dir`` and are referenced by path relative to the stage file when possible."""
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

    for inst in sample.instances:
        xf = UsdGeom.Xform.Define(stage, inst.prim_path)
        xf.AddTransformOp().Set(_gf_matrix(inst.object2world))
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
            mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
            lo, hi = part.vertices.min(0), part.vertices.max(0)
            mesh.CreateExtentAttr([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])
            st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                         UsdGeom.Tokens.vertex)
            st.Set(Vt.Vec2fArray.FromNumpy(part.uv.astype(np.float32)))

            mat_name = f"{inst.prim_path.rsplit('/', 1)[1]}_{part.name}"
            mat = UsdShade.Material.Define(stage, f"/World/Looks/{mat_name}")
            shader = UsdShade.Shader.Define(stage, f"/World/Looks/{mat_name}/PreviewSurface")
            shader.CreateIdAttr("UsdPreviewSurface")
            shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(part.roughness))
            shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(float(part.metallic))
            if part.texture is not None:
                tex_path = texture_dir / f"{sample.sample_id}_{mat_name}.png"
                cv2.imwrite(str(tex_path), part.texture[..., ::-1])
                reader = UsdShade.Shader.Define(stage, f"/World/Looks/{mat_name}/stReader")
                reader.CreateIdAttr("UsdPrimvarReader_float2")
                reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
                tex = UsdShade.Shader.Define(stage, f"/World/Looks/{mat_name}/diffuseTexture")
                tex.CreateIdAttr("UsdUVTexture")
                tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(tex_ref(tex_path))
                tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
                tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
                    reader.ConnectableAPI(), "result")
                tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
                shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
                    tex.ConnectableAPI(), "rgb")
            else:
                shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*part.albedo))
            mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
            UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)

    # The stereo rig: /World/Rig carries the left eye's pose, the right eye is a child.
    rig = UsdGeom.Xform.Get(stage, "/World/Rig")
    rig.AddTransformOp().Set(_gf_matrix(sample.cam2world_left @ stereo_rig.CV_TO_GL))
    for eye, K, T_local in (
        ("left", sample.K_left, np.eye(4)),
        ("right", sample.K_right, stereo_rig.CV_TO_GL @ sample.T_left_right @ stereo_rig.CV_TO_GL),
    ):
        camera = UsdGeom.Camera.Define(stage, f"/World/Rig/{eye}")
        if eye == "right":
            camera.AddTransformOp().Set(_gf_matrix(T_local))
        for name, value in stereo_rig.usd_camera_attributes(K, sample.width, sample.height).items():
            camera.GetPrim().GetAttribute(name).Set(float(value))
        camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
        camera.CreateClippingRangeAttr(Gf.Vec2f(sample.znear_m, sample.zfar_m))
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
    T_light[1, 3] = lt["offset_m"]  # beside the lens (OpenGL +y = image up)
    light.AddTransformOp().Set(_gf_matrix(T_light))
    light.CreateTreatAsPointAttr(True)
    light.CreateRadiusAttr(0.0005)
    light.CreateIntensityAttr(float(lt["candela"]))
    light.CreateExposureAttr(float(lt["exposure_ev"]))
    light.CreateEnableColorTemperatureAttr(True)
    light.CreateColorTemperatureAttr(float(lt["color_temperature_k"]))
    shaping = UsdLux.ShapingAPI.Apply(light.GetPrim())
    shaping.CreateShapingConeAngleAttr(float(lt["cone_angle_deg"]))
    shaping.CreateShapingConeSoftnessAttr(float(lt["softness"]))
    if lt["ambient"] > 0:
        dome = UsdLux.DomeLight.Define(stage, "/World/Fill")
        dome.CreateIntensityAttr(float(lt["ambient"]))
    return stage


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
        attrs = {n: float(camera.GetPrim().GetAttribute(n).Get()) for n in (
            "focalLength", "horizontalAperture", "verticalAperture", "horizontalApertureOffset",
            "verticalApertureOffset")}
        M = np.array(camera.ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64).T
        M[:3, 3] *= mpu
        zn, zf = camera.GetClippingRangeAttr().Get()
        out[eye] = {"K": stereo_rig.K_from_usd_camera(attrs, W, H), "cam2world": M @ stereo_rig.CV_TO_GL,
                    "width": int(W), "height": int(H), "znear": float(zn) * mpu, "zfar": float(zf) * mpu}
    return out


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
    return [f"{e.GetName()}: {e.GetMessage()}" for e in errors
            if e.GetType() == UsdValidation.ValidationErrorType.Error]
