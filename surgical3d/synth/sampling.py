"""``draw_sample``: every random value of one sample, drawn from ``default_rng([seed, index])``
only: the stereo rig, the artefacts, the assets and their materials, a camera pose that
passes the view checks, instruments entering the view, and the light."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import stereo_rig
from ..assets import (
    DEFAULT_ALBEDO,
    GENERATORS,
    OBJECT_KINDS,
    TOOL_KINDS,
    TOOLS,
    GenOptions,
    Part,
    blood_stains,
    hold_in_jaws,
    load_mesh,
)
from ..assets.fluids import film_color, pooled_film
from ..assets.geometry import welded_normals
from ..assets.textures import SHADING_INDEX, TISSUE_ALBEDO
from ..errors import RecipeError
from ..recipe import UNITS_M, AssetConfig, CameraConfig, EffectsConfig, LightConfig, Recipe
from . import coverage
from .records import Instance, Sample, group, instance_id, sample_id, sample_rng
from .templates import template_path

log = logging.getLogger(__name__)

MAX_POSE_TRIES = 50
MAX_TOOL_TRIES = 20
TARGET_RADIUS_M = 0.08  # look-at points lie within this of the scene centre (x and y)
SCOPE_LENGTH_M = 0.12  # scope shaft checked for tissue behind the lens


NEEDLE_DRIVER_INDEX = float(list(TOOLS).index("large_needle_driver"))


def sample_resolution(recipe: Recipe, index: int) -> tuple[int, int, float]:
    """(width, height, scale) of sample ``index``: ``render.width`` / ``render.height`` times
    ``scene.camera.resolution_scale``, rounded to even sizes (at least 16). Drawn from its own
    stream, ``default_rng([seed, index, 1])``, so a constant scale leaves every other draw as it
    was; intrinsics are drawn relative to the size (field of view, principal point fractions)."""
    r = recipe.render
    scale = recipe.scene.camera.resolution_scale.sample(np.random.default_rng([r.seed, index, 1]))
    W = max(16, 2 * round(r.width * scale / 2))
    H = max(16, 2 * round(r.height * scale / 2))
    return W, H, float(scale)


def draw_rig(cam: CameraConfig, W: int, H: int, rng: np.random.Generator) -> dict[str, Any]:
    """Intrinsics of both eyes and the right eye's pose in the left frame (``T_left_right``,
    with residual rotation and toe-in), the scope angle and the stored distortion."""
    fx = stereo_rig.fx_from_hfov(cam.hfov_deg.sample(rng), W)
    fy = fx * cam.fy_over_fx.sample(rng)
    cx = (W - 1) / 2 + cam.cx_offset.sample(rng) * W
    cy = (H - 1) / 2 + cam.cy_offset.sample(rng) * H
    ratio = cam.right_fx_ratio.sample(rng)
    dcx, dcy = cam.right_cx_delta_px.sample(rng), cam.right_cy_delta_px.sample(rng)
    baseline = cam.baseline_m.sample(rng)
    rot = [cam.residual_rotation_deg.sample(rng) for _ in range(3)]
    conv = cam.convergence_deg.sample(rng)
    # Toe-in turns the right eye about its y axis towards the left eye's optical axis.
    R = stereo_rig.rotation_xyz_deg(rot[0], rot[1] - conv, rot[2])
    return {
        "fx": fx,
        "fy": fy,
        "cx": cx,
        "cy": cy,
        "right_fx_ratio": ratio,
        "right_cx_delta_px": dcx,
        "right_cy_delta_px": dcy,
        "baseline_m": baseline,
        "residual_rotation_deg": rot,
        "convergence_deg": conv,
        "scope_angle_deg": cam.scope_angle_deg.sample(rng),
        "distortion_k1": cam.distortion_k1.sample(rng),
        "distortion_k2": cam.distortion_k2.sample(rng),
        "K_left": stereo_rig.make_K(fx, fy, cx, cy),
        "K_right": stereo_rig.make_K(fx * ratio, fy * ratio, cx + dcx, cy + dcy),
        "T_left_right": stereo_rig.right_in_left(baseline, R),
    }


def draw_light(lc: LightConfig, rng: np.random.Generator) -> dict[str, Any]:
    """The endoscope light's values (the composer adds ``candela`` and the fill lights)."""
    return {
        "intensity": lc.intensity.sample(rng),
        "exposure_ev": lc.exposure_ev.sample(rng),
        "cone_angle_deg": lc.cone_angle_deg.sample(rng),
        "softness": lc.softness.sample(rng),
        "offset_m": lc.offset_m.sample(rng),
        "color_temperature_k": lc.color_temperature_k.sample(rng),
        "ambient": lc.ambient.sample(rng),
        "fill_count": float(round(lc.fill_count.sample(rng))),
        "falloff_exponent": lc.falloff_exponent.sample(rng),
        # The camera head (surgical3d.synth.render): auto exposure (target 0 = off) and white balance.
        "auto_exposure_target": lc.auto_exposure_target.sample(rng),
        "auto_exposure_peak": lc.auto_exposure_peak.sample(rng),
        "auto_exposure_range_ev": float(lc.auto_exposure_range_ev),
        "white_balance": float(lc.white_balance),
        "white_balance_error_r": lc.white_balance_error.sample(rng),
        "white_balance_error_b": lc.white_balance_error.sample(rng),
    }


def draw_effects(eff: EffectsConfig, rng: np.random.Generator) -> dict[str, float]:
    """Artefact values; each optional artefact draws its on/off and strength every time (the
    strength is stored as 0 when off) so the draws per sample stay fixed."""

    def gated(fraction: float, d) -> tuple[float, float]:
        on = float(rng.uniform() < fraction)
        value = d.sample(rng)
        return on, value * on

    smoke, smoke_density = gated(eff.smoke_fraction, eff.smoke_density)
    blood, blood_coverage = gated(eff.blood_fraction, eff.blood_coverage)
    comp, quality = gated(eff.compression_fraction, eff.compression_quality)
    stop, stop_radius = gated(eff.field_stop_fraction, eff.field_stop_radius)
    return {
        "vignetting": eff.vignetting.sample(rng),
        "noise_std": eff.noise_std.sample(rng),
        "noise_seed": int(rng.integers(2**31)),
        "motion_blur_px": eff.motion_blur_px.sample(rng),
        "motion_blur_angle_deg": float(rng.uniform(0.0, 180.0)),
        "defocus_px": eff.defocus_px.sample(rng),
        "smoke": smoke,
        "smoke_density": smoke_density,
        "smoke_seed": int(rng.integers(2**31)),
        "blood": blood,
        "blood_coverage": blood_coverage,
        "specular_bloom": eff.specular_bloom.sample(rng),
        "compression": comp,
        "compression_quality": quality,
        "field_stop": stop,
        "field_stop_radius": stop_radius,
    }


def draw_fluid(eff: EffectsConfig, rng: np.random.Generator) -> dict[str, float]:
    """Pooled-fluid values (gated like the other artefacts: the same draws whether on or off)."""
    on = float(rng.uniform() < eff.fluid_fraction)
    amount, blood = eff.fluid_amount.sample(rng), eff.fluid_blood.sample(rng)
    return {"fluid": on, "fluid_amount": amount * on, "fluid_blood": blood * on}


def draw_contact(eff: EffectsConfig, rng: np.random.Generator) -> dict[str, float]:
    """Contact-shading values (every sample: the creases are physical, not an artefact)."""
    return {"contact_shadow": eff.contact_shadow.sample(rng), "contact_radius_m": eff.contact_radius_m.sample(rng)}


def pool_fluid(instances: list[Instance], inst_params: list[dict], fluid: dict[str, float], rng) -> None:
    """Films of pooled fluid on the tissue instances' parts (not on ceilings, instruments or task
    objects), in place; each instance's record gets the share of its vertices under a pool."""
    if fluid["fluid_amount"] <= 0:
        return
    rgba = film_color(fluid["fluid_blood"])
    for inst, rec in zip(instances, inst_params, strict=True):
        if not inst.is_tissue:
            continue
        under, total = 0.0, 0
        for p in inst.parts:
            if p.role == "ceiling" or p.metallic >= 0.5:
                continue
            up = (p.normals @ inst.object2world[:3, :3].T)[:, 2]
            p.film = pooled_film(p.vertices, p.faces, p.normals, fluid["fluid_amount"], rng, up=up)
            p.film_color = rgba
            under, total = under + float(np.sum(p.film > 0.5)), total + len(p.film)
        rec["fluid_pooled"] = under / max(total, 1)


def _albedo(rng: np.random.Generator, a: AssetConfig) -> tuple[float, float, float]:
    ranges = a.albedo or TISSUE_ALBEDO.get(a.kind) or DEFAULT_ALBEDO.get(a.kind, DEFAULT_ALBEDO["mesh"])
    return tuple(float(rng.uniform(lo, hi)) for lo, hi in ranges)  # type: ignore[return-value]


def draw_asset(a: AssetConfig, rng: np.random.Generator, recipe: Recipe, blood: float) -> tuple[list[Part], dict]:
    """One instance's parts and the record of what was drawn for it (material, shape, texture)."""
    rec: dict[str, Any] = {"scale": a.scale.sample(rng)}
    albedo = _albedo(rng, a)
    rough, wet, coat = a.roughness.sample(rng), a.wetness.sample(rng), a.coat_roughness.sample(rng)
    rec.update(
        {
            "albedo": list(albedo),
            "roughness": rough,
            "wetness": wet,
            "coat_roughness": coat,
            "deformation": a.deformation.sample(rng),
        }
    )
    tex = {k: getattr(a, k).sample(rng) for k in ("mottling", "vessels", "fat") if getattr(a, k) is not None}
    rec.update(tex)
    jaw, pitch, yaw = a.jaw_deg.sample(rng), a.wrist_deg.sample(rng), a.wrist_deg.sample(rng)
    tissue = a.kind not in OBJECT_KINDS
    if a.kind in TOOL_KINDS:
        rec.update({"wrist_pitch_deg": pitch, "wrist_yaw_deg": yaw})
    if a.kind == "mesh":
        path = Path(a.path)
        parts = load_mesh(
            path if path.is_absolute() else recipe.asset_dir() / path, UNITS_M[a.units], albedo, rough, a.up_axis
        )
        for p in parts:
            p.vertices = p.vertices * rec["scale"]
    else:
        opts = GenOptions(
            deformation=rec["deformation"],
            blood=blood if tissue else 0.0,
            texture_size=a.texture_size,
            jaw_deg=jaw,
            wrist_pitch_deg=pitch,
            wrist_yaw_deg=yaw,
            **tex,
        )
        parts = GENERATORS[a.kind](rng, rec["scale"], albedo, rough, opts)
    # Blood on user meshes (scanned organs) and instrument shafts, as the tissue textures have it.
    # Bare-metal parts (jaws, wrist) stay clean: staining them needs a metallic map.
    stain_rng = np.random.default_rng(int(rng.integers(2**31)))
    if blood > 0 and (a.kind == "mesh" or a.kind in TOOL_KINDS):
        stained = [p for p in parts if p.metallic < 0.5]
        for p in stained:
            p.texture = blood_stains(stain_rng, p.texture, p.albedo, blood * (1.0 if a.kind == "mesh" else 0.5))
        rec["blood_stained_parts"] = float(len(stained))
    # The wet film: a clear-coat lobe over the base GGX lobe, with the tissue's refractive index.
    rec["ior"] = a.ior.sample(rng)
    for p in parts:
        p.clearcoat, p.clearcoat_roughness, p.ior = wet, coat, rec["ior"]
    rec["shape"] = {k: float(v) for p in parts for k, v in p.meta.items()}
    # The renderer's procedural detail (tissue and user meshes), from a stream of its own.
    shade_rng = np.random.default_rng(int(rng.integers(2**31)))
    profile = SHADING_INDEX.get(a.kind, 0)  # 0: none (instruments, task objects, spheres)
    rec["shading"] = {
        "profile": float(profile),
        "detail": a.detail.sample(shade_rng),
        "bump": a.bump.sample(shade_rng),
        "subsurface": a.subsurface.sample(shade_rng),
        "detail_offset": shade_rng.uniform(0.0, 64.0, 3).tolist(),
    }
    return parts, rec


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


def _yaw(theta: float, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(theta), math.sin(theta)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = t
    return T


def _floor_height(floor: Instance | None, xy: np.ndarray, floor_v: np.ndarray | None = None) -> float:
    """Height of the floor vertex nearest to ``xy`` (``floor_v``: its world vertices, if known)."""
    if floor is None:
        return 0.0
    v = coverage.world_vertices(floor) if floor_v is None else floor_v
    return float(v[np.argmin(np.sum((v[:, :2] - xy) ** 2, axis=1)), 2])


def _footprint(inst: Instance, hull: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Centre (x, y) and radius of the circle around an instance's vertices seen from above.
    ``hull``: object-frame vertices (K, 3) whose (x, y) convex hull is that of all of them
    (:func:`_hull_vertices`), for an ``object2world`` that turns about z only: the extremes and
    the farthest point lie on the hull, so the circle is the same from far fewer points."""
    v = coverage.world_vertices(inst) if hull is None else stereo_rig.transform(inst.object2world, hull)
    c = (v[:, :2].min(0) + v[:, :2].max(0)) / 2
    return c, float(np.linalg.norm(v[:, :2] - c, axis=1).max())


def _hull_vertices(inst: Instance) -> np.ndarray:
    """The object-frame vertices of ``inst`` on the convex hull of their (x, y) (found in float32,
    then taken in float64)."""
    v = np.concatenate([p.vertices for p in inst.parts])
    idx = cv2.convexHull(v[:, :2].astype(np.float32), returnPoints=False)
    return v[np.asarray(idx, np.int64).ravel()]


def _rest_on_floor(
    inst: Instance,
    a: AssetConfig,
    rng: np.random.Generator,
    floor: Instance | None,
    others: list[tuple[np.ndarray, float]],
    floor_v: np.ndarray | None = None,
) -> np.ndarray:
    """object2world of an organ resting on the floor at a random spot and heading, preferring
    spots where its footprint overlaps the organs already placed (``others``: their footprints)
    by at most 35 % of the smaller radius (organs lie side by side; interpenetrating ones make
    slivers no real view shows). ``floor_v``: the floor's world vertices, if known."""
    if floor is not None and floor_v is None:
        floor_v = coverage.world_vertices(floor)
    best, best_overlap = np.eye(4), np.inf
    hull = _hull_vertices(inst)  # the trial poses only turn it about z
    for _ in range(12):
        xy = rng.uniform(-a.spread_m, a.spread_m, 2) if a.placement == "surface" else np.zeros(2)
        heading = rng.uniform(0, 2 * math.pi)
        z = _floor_height(floor, xy, floor_v) - 0.003 if floor is not None else 0.0
        T = _yaw(heading, np.array([xy[0], xy[1], z]))
        inst.object2world = T
        c, rad = _footprint(inst, hull)
        overlap = float(max([(rad + r2 - np.linalg.norm(c - c2)) / min(rad, r2) for c2, r2 in others], default=0.0))
        if overlap < best_overlap:
            best, best_overlap = T, overlap
        if overlap <= 0.35 or a.placement == "center":
            break
    return best


#: Organs settle onto the floor (:func:`_settle`): heights above it within a few of this are
#: eased by the smooth maximum (d + sqrt(d^2 + 4 c^2)) / 2, so nothing stays below the bed and
#: the surface meets it tangentially, as soft tissue resting on tissue does.
SETTLE_SOFTNESS_M = 0.001


def _settle(inst: Instance, surface: coverage.FloorSurface) -> None:
    """Ease the vertices of a tissue instance placed on the floor (``object2world`` a turn about
    z and a shift) onto the floor's surface, in place: each vertex's height d above the bed
    becomes the smooth maximum of d and 0 (``SETTLE_SOFTNESS_M``), moved along z only; vertices
    higher than 8 softnesses (where the change is below 10 nm) keep their place. Normals are
    recomputed."""
    c = SETTLE_SOFTNESS_M
    T = inst.object2world
    for p in inst.parts:
        w = stereo_rig.transform(T, p.vertices)
        d = w[:, 2] - surface.height(w[:, :2])
        low = d < 8 * c
        if not low.any():
            continue
        lift = np.zeros(len(d))
        lift[low] = (np.sqrt(d[low] ** 2 + 4 * c * c) - d[low]) / 2  # smooth max(d, 0) - d
        v = p.vertices.copy()
        v[:, 2] += lift  # object z is world z: the turn is about z
        p.vertices = v
        p.normals = welded_normals(v, p.faces)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0, 1))
    return float(np.linalg.norm(p - (a + t * ab)))


def _place_tool(
    inst: Instance,
    scale: float,
    rng: np.random.Generator,
    cam2world: np.ndarray,
    Kg: np.ndarray,
    depth: np.ndarray,
    znear: float,
) -> dict[str, Any] | None:
    """Pose an instrument: its tip just above the tissue seen at a random pixel of the central
    image, its shaft leaving through the image border towards the camera side (as from a
    trocar). Returns the record, or None when no pose avoided the lens and the tissue."""
    gh, gw = depth.shape
    for _ in range(MAX_TOOL_TRIES):
        pu, pv = rng.uniform(0.2, 0.8) * (gw - 1), rng.uniform(0.2, 0.8) * (gh - 1)
        gap = rng.uniform(0.75, 0.97)
        theta = rng.uniform(0, 2 * math.pi)
        lift = rng.uniform(0.25, 0.9)
        spin = rng.uniform(0, 2 * math.pi)
        d_t = depth[round(pv), round(pu)]
        if d_t <= 0:
            continue
        ray = np.linalg.inv(Kg) @ np.array([pu, pv, 1.0])
        tip_c = ray * d_t * gap
        dir_c = np.array([math.cos(theta), math.sin(theta), -lift])
        dir_c /= np.linalg.norm(dir_c)
        length = 0.2 * scale
        if _segment_distance(np.zeros(3), tip_c, tip_c + length * dir_c) < 0.006 * scale + 2 * znear:
            continue
        # The shaft stays in front of the tissue it passes over.
        s = np.linspace(0.01, 0.1, 10) * scale
        pts = tip_c + s[:, None] * dir_c
        uv = stereo_rig.project(pts, Kg)
        iu, iv = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        seen = (iu >= 0) & (iu < gw) & (iv >= 0) & (iv < gh) & (pts[:, 2] > 0)
        dz = depth[iv[seen], iu[seen]]
        if np.any((dz > 0) & (pts[seen, 2] > dz)):
            continue
        tip = stereo_rig.transform(cam2world, tip_c)
        d_w = cam2world[:3, :3] @ dir_c
        inst.object2world = _frame_z_to(d_w, tip, spin)
        return {
            "tip_m": tip.tolist(),
            "direction": d_w.tolist(),
            "tip_gap": gap,
            "entry_angle_deg": math.degrees(theta),
            "lift": lift,
            "spin_deg": math.degrees(spin),
        }
    return None


def draw_sample(recipe: Recipe, index: int, look_at: str = "") -> Sample:
    """Draw sample ``index`` of ``recipe``: rig, artefacts, assets, pose, instruments, light.

    The lens and the scope shaft never start inside tissue; a pose whose instruments cannot be
    placed, or whose view (a 64-column z-buffer, no rendering) shows less tissue than
    ``min_tissue_fraction`` or more instrument than ``max_instrument_fraction``, is redrawn
    from the same generator; each reason is logged and counted in ``params``. ``look_at``
    (a demonstration recipe's ``demo.look_at``) restricts the camera's look-at point to the
    tissue asset of that name; "" (``surgical3d render``) draws it on any tissue.
    """
    r, cam = recipe.render, recipe.scene.camera
    rng = sample_rng(r.seed, index)
    W, H, scale = sample_resolution(recipe, index)
    template = template_path(recipe.scene.template)
    rig = draw_rig(cam, W, H, rng)
    effects = draw_effects(recipe.scene.effects, rng)

    instances: list[Instance] = []
    inst_params: list[dict[str, Any]] = []
    floor: Instance | None = None
    tools: list[tuple[Instance, dict]] = []
    in_view: list[tuple[Instance, dict]] = []
    held: list[tuple[Instance, dict]] = []
    footprints: list[tuple[np.ndarray, float]] = []  # of the organs placed so far
    floor_v: np.ndarray | None = None
    surface: coverage.FloorSurface | None = None  # the floor's exact heights, when it is a grid
    for c, a in enumerate(recipe.scene.assets):
        for k in range(round(a.count.sample(rng))):
            parts, rec = draw_asset(a, rng, recipe, effects["blood_coverage"])
            inst = Instance(
                a.class_name,
                f"{group(a)}/{a.class_name}_{k}",
                instance_id(c, k),
                parts,
                np.eye(4),
                is_tissue=a.kind not in OBJECT_KINDS,
            )
            rec = {"class": a.class_name, "id": inst.instance_id, **rec}
            if a.placement == "near_target":
                (tools if a.kind in TOOL_KINDS else in_view).append((inst, rec))
                continue
            if a.placement == "in_jaws":
                held.append((inst, rec))
                continue
            if parts[0].role in ("floor", "ceiling"):
                if parts[0].role == "floor" and floor is None:
                    floor, floor_v = inst, coverage.world_vertices(inst)
                    surface = coverage.FloorSurface.of(inst)
            else:
                inst.object2world = _rest_on_floor(inst, a, rng, floor, footprints, floor_v)
                if surface is not None and inst.is_tissue and a.kind != "mesh":  # user meshes keep their shape
                    _settle(inst, surface)
                footprints.append(_footprint(inst))
            rec["position_m"] = inst.object2world[:3, 3].tolist()
            instances.append(inst)
            inst_params.append(rec)
    tissue = [i for i in instances if i.is_tissue] or instances
    if not tissue:
        raise RecipeError("scene.assets", [], "the scene needs at least one tissue asset to look at")
    tissue_tris = coverage.world_triangles(tissue)
    targets = [i for i in tissue if i.parts[0].role != "ceiling"] or tissue
    if look_at:  # the camera looks at this asset only (a task's organ); "": any tissue
        targets = [i for i in targets if i.class_name == look_at]
        if not targets:
            names = sorted({i.class_name for i in tissue})
            raise RecipeError("demo.look_at", look_at, f"no tissue asset of that name in the scene (it has {names})")
    scope = math.radians(rig["scope_angle_deg"])

    # Camera pose: look at a point on an upward-facing tissue surface, then check the view.
    rejected: dict[str, int] = {}
    solid = coverage.TissueIndex(instances)  # the instances do not move while the camera is drawn
    for _ in range(MAX_POSE_TRIES):
        inst = targets[int(rng.integers(len(targets)))]
        wv = coverage.world_vertices(inst)
        nrm = np.concatenate([p.normals for p in inst.parts]) @ inst.object2world[:3, :3].T
        up = np.flatnonzero((nrm[:, 2] > 0.5) & (np.abs(wv[:, :2]) < TARGET_RADIUS_M).all(1))
        pick = up[int(rng.integers(len(up)))] if len(up) else int(np.argmax(wv[:, 2]))
        target, normal = wv[pick], nrm[pick] / np.linalg.norm(nrm[pick])
        wd_main, wd_tail = cam.working_distance_m.sample(rng), cam.working_distance_tail_m.sample(rng)
        tail = float(rng.uniform() < cam.working_distance_tail_fraction)
        wd = wd_tail if tail else wd_main
        va = math.radians(cam.view_angle_deg.sample(rng))
        az = math.radians(cam.azimuth_deg.sample(rng))
        roll = cam.roll_deg.sample(rng)
        t1 = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(normal, t1)
        d = math.cos(va) * normal + math.sin(va) * (math.cos(az) * t1 + math.sin(az) * t2)
        eye = target + wd * d
        cam2world = stereo_rig.look_at_cam2world(eye, target, roll)
        # The scope shaft: the optical axis turned by the scope angle towards image up.
        shaft = cam2world[:3, :3] @ np.array([0.0, -math.sin(scope), math.cos(scope)])
        reason = solid.inside(eye, r.znear_m)
        if reason is None:
            for s in np.linspace(0.02, SCOPE_LENGTH_M, 6):
                if solid.inside(eye - s * shaft, 0.0, ceilings=False) is not None:
                    reason = "scope_shaft_in_tissue"
                    break
        tool_recs: list[dict] = []
        fractions = (0.0, 0.0)
        if reason is None:
            Kg, gw, gh = coverage.grid_K(rig["K_left"], W, H)
            depth = coverage.zbuffer(tissue_tris, cam2world, Kg, gw, gh)
            if depth[depth > 0].min(initial=np.inf) < 2 * r.znear_m:
                reason = "tissue_at_lens"
            for inst_t, rec_t in tools if reason is None else []:
                tool_pose = _place_tool(inst_t, rec_t["scale"], rng, cam2world, Kg, depth, r.znear_m)
                if tool_pose is None:
                    reason = "instrument_placement"
                    break
                tool_recs.append(tool_pose)
            if reason is None:
                tool_depth = coverage.zbuffer(coverage.world_triangles([t for t, _ in tools]), cam2world, Kg, gw, gh)
                fractions = coverage.view_fractions(depth, tool_depth)
                if fractions[0] < cam.min_tissue_fraction:
                    reason = "too_little_tissue"
                elif fractions[1] > cam.max_instrument_fraction:
                    reason = "too_much_instrument"
        if reason is None:
            break
        rejected[reason] = rejected.get(reason, 0) + 1
        log.debug("sample %d: camera pose redrawn (%s)", index, reason)
    else:
        raise RecipeError("scene.camera", rejected, f"no valid camera pose in {MAX_POSE_TRIES} draws")
    for (inst_t, rec_t), tool_rec in zip(tools, tool_recs, strict=True):
        rec_t.update(tool_rec)
        instances.append(inst_t)
        inst_params.append(rec_t)

    # Needles held by an instrument: in the jaws of a needle driver (else of any instrument);
    # with no instrument in the scene they lie on the tissue like other near-target objects.
    drivers = sorted((t for t, _ in tools), key=lambda t: t.parts[0].meta["tool_index"] != NEEDLE_DRIVER_INDEX)
    for k, (inst_h, rec_h) in enumerate(held):
        if not drivers:
            in_view.append((inst_h, rec_h))
            continue
        tool = drivers[k % len(drivers)]
        tool_scale = next(r["scale"] for t, r in tools if t is tool)
        inst_h.parts = [hold_in_jaws(p, tool.parts[0].meta, tool_scale) for p in inst_h.parts]
        inst_h.object2world = tool.object2world.copy()
        rec_h["held_by"] = tool.instance_id
        rec_h["position_m"] = inst_h.object2world[:3, 3].tolist()
        instances.append(inst_h)
        inst_params.append(rec_h)
    # Other near-target objects (needles, thread, pegs) lie on the tissue seen in the image.
    for inst_o, rec_o in in_view:
        gh_, gw_ = depth.shape
        for _ in range(MAX_TOOL_TRIES):
            pu, pv = rng.uniform(0.25, 0.75) * (gw_ - 1), rng.uniform(0.25, 0.75) * (gh_ - 1)
            yaw = rng.uniform(0, 2 * math.pi)
            d_t = depth[round(pv), round(pu)]
            if d_t > 0:
                break
        p = stereo_rig.transform(cam2world, np.linalg.inv(Kg) @ np.array([pu, pv, 1.0]) * d_t) if d_t > 0 else target
        inst_o.object2world = _yaw(yaw, p - np.array([0.0, 0.0, 0.0005]))
        rec_o["position_m"] = p.tolist()
        instances.append(inst_o)
        inst_params.append(rec_o)

    light = draw_light(recipe.scene.light, rng)
    light["candela"] = light["intensity"] * wd**2  # auto-exposed to the working distance
    # A 30° scope's light spot sits about 20 % of the half-height off centre, on the shaft side.
    tilt_px = -0.2 * (H / 2) * rig["scope_angle_deg"] / 30.0
    light["tilt_deg"] = math.degrees(math.atan2(tilt_px, rig["fy"]))
    effects["vignette_offset_y"] = tilt_px / H
    fills = []
    for _ in range(int(light["fill_count"])):
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2])
        dist = rng.uniform(0.03, 0.1)
        pos = eye + dist * direction / np.linalg.norm(direction)
        rel = recipe.scene.light.fill_intensity.sample(rng)
        fills.append(
            {
                "class": "fill",
                "position_m": pos.tolist(),
                "relative_intensity": rel,
                "candela": rel * light["intensity"] * (dist + wd) ** 2,
            }
        )
    light["fills"] = fills
    # Pooled fluid, from a stream of its own drawn last, so the draws before it stay as they were.
    fluid_rng = np.random.default_rng(int(rng.integers(2**31)))
    fluid = draw_fluid(recipe.scene.effects, fluid_rng)
    effects.update(fluid)
    pool_fluid(instances, inst_params, fluid, fluid_rng)
    # Contact shading, from a stream of its own drawn after that.
    effects.update(draw_contact(recipe.scene.effects, np.random.default_rng(int(rng.integers(2**31)))))

    sid = sample_id(recipe, index)
    cam_rec = {k: v for k, v in rig.items() if k not in ("K_left", "K_right", "T_left_right")}
    cam_rec.update({"resolution_scale": scale, "width": W, "height": H})
    cam_rec.update(
        {
            "working_distance_m": wd,
            "working_distance_tail": tail,
            "view_angle_deg": math.degrees(va),
            "azimuth_deg": math.degrees(az),
            "roll_deg": roll,
            "target_m": target.tolist(),
            "scope_shaft_direction": shaft.tolist(),
            "tissue_fraction": fractions[0],
            "instrument_fraction": fractions[1],
            "rejected_poses": rejected,
            "rejected_total": sum(rejected.values()),
        }
    )
    params = {"index": index, "camera": cam_rec, "light": light, "effects": effects, "instances": inst_params}
    return Sample(
        index,
        sid,
        sid,
        W,
        H,
        rig["K_left"],
        rig["K_right"],
        cam2world,
        rig["T_left_right"],
        rig["baseline_m"],
        light,
        effects,
        r.znear_m,
        r.zfar_m,
        template,
        instances,
        params,
    )
