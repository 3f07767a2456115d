"""The sections of a recipe: typed, frozen dataclasses whose field comments are their documentation.

A recipe has a ``[render]`` section (resolution, sample counts, sharding, splits, seed, image
format) and a ``[scene]`` section (template, camera rig, light, assets, effects). Each section's
``validate`` checks the rules that need nothing but the values; the checks that need the asset
generators, the scene templates or user files belong to the synthetic stage
(:func:`surgical3d.synth.check_recipe`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import RecipeError
from .dist import Dist, check_range

IMAGE_FORMATS = ("png", "jpeg")
BACKENDS = ("auto", "egl", "osmesa")
PLACEMENTS = ("surface", "center", "near_target", "in_jaws")
UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UP_AXES = ("auto", "x", "y", "z")  # up axis of a user mesh file ("auto": from the file)
#: An asset's kind and class name become USD prim names (``/World/Anatomy/<name>_<k>``): ASCII
#: identifiers, so no space, ``/`` or non-ASCII text reaches the stage (USD refuses some, nests others).
PRIM_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
PRIM_NAME_RULE = "must be a USD prim name: an ASCII letter or _, then letters, digits or _"
#: The largest seed: rows store it as int64.
MAX_SEED = 2**63 - 1

# --------------------------------------------------------------------------------------------
# Sections. Each field's comment is its documentation; units are in the names.


@dataclass(frozen=True)
class RenderConfig:
    """``[render]``: what to render and how to store it."""

    width: int = 320  # pixels per eye
    height: int = 256
    num_samples: int = 24  # stereo pairs in the dataset
    samples_per_shard: int = 8  # rows per Parquet shard
    seed: int = 0  # every sample draws from default_rng([seed, index])
    image_format: str = "png"  # png | jpeg (RGB only; depth is always 16-bit PNG)
    jpeg_quality: int = 95
    png_compression: int = 1  # 0-9, zlib level for PNG (1: fast, near-best size for renders)
    depth_scale: float = 1e-5  # metres per 16-bit depth step (1e-5: 10 um, 0.655 m range)
    splits: dict[str, float] = field(default_factory=lambda: {"train": 0.8, "val": 0.1, "test": 0.1})
    backend: str = "auto"  # egl | osmesa | auto (egl, then osmesa)
    znear_m: float = 0.01  # near clip plane (depth itself is exact float32 at any znear)
    antialias: bool = True  # 4x multisampled RGB (an extra colour pass; depth and ids are never AA)

    def validate(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not 16 <= v <= 8192:
                raise RecipeError(f"render.{name}", v, "must be in [16, 8192]")
        if self.num_samples < 1:
            raise RecipeError("render.num_samples", self.num_samples, "must be >= 1")
        if self.samples_per_shard < 1:
            raise RecipeError("render.samples_per_shard", self.samples_per_shard, "must be >= 1")
        if self.seed < 0:
            raise RecipeError("render.seed", self.seed, "must be >= 0")
        if self.seed > MAX_SEED:
            raise RecipeError("render.seed", self.seed, "must be < 2**63 (rows store it as int64)")
        if self.image_format not in IMAGE_FORMATS:
            raise RecipeError("render.image_format", self.image_format, f"must be one of {list(IMAGE_FORMATS)}")
        if not 1 <= self.jpeg_quality <= 100:
            raise RecipeError("render.jpeg_quality", self.jpeg_quality, "must be in [1, 100]")
        if not 0 <= self.png_compression <= 9:
            raise RecipeError("render.png_compression", self.png_compression, "must be in [0, 9]")
        if not 0 < self.depth_scale <= 1e-2:
            raise RecipeError("render.depth_scale", self.depth_scale, "must be in (0, 0.01]")
        if not self.splits or any(v < 0 for v in self.splits.values()) or sum(self.splits.values()) <= 0:
            raise RecipeError("render.splits", self.splits, "needs non-negative fractions, not all 0")
        for name in self.splits:
            if not name.isidentifier() or "-" in name:
                raise RecipeError(f"render.splits.{name}", self.splits[name], "split names must be identifiers")
        if self.backend not in BACKENDS:
            raise RecipeError("render.backend", self.backend, f"must be one of {list(BACKENDS)}")
        if not 0 < self.znear_m < self.zfar_m:
            raise RecipeError("render.znear_m", self.znear_m, f"must be in (0, {self.zfar_m})")

    @property
    def zfar_m(self) -> float:
        """Far clip: the largest depth the 16-bit PNG can store."""
        return 65535 * self.depth_scale  # 16-bit steps (surgical3d.dataset.max_depth_m)


@dataclass(frozen=True)
class CameraConfig:
    """``[scene.camera]``: the stereo endoscope's intrinsics, baseline, pose and scope.

    Images are rendered undistorted (pinhole); ``distortion_k1`` / ``distortion_k2`` are drawn
    and stored in ``params`` only, for users who distort the pairs themselves (raw-mode
    augmentation), so the stored depth, K and poses always agree with the pixels."""

    resolution_scale: Dist = Dist.constant(1.0)  # per-sample size: render.width/height times this
    hfov_deg: Dist = Dist("uniform", (55.0, 75.0))  # horizontal field of view of the left eye
    fy_over_fx: Dist = Dist("uniform", (0.998, 1.002))
    cx_offset: Dist = Dist("uniform", (-0.05, 0.05))  # principal point shift, fraction of width
    cy_offset: Dist = Dist("uniform", (-0.02, 0.02))  # fraction of height
    right_fx_ratio: Dist = Dist.constant(1.0)  # right fx / left fx (and fy; a rectified rig: 1)
    right_cx_delta_px: Dist = Dist.constant(0.0)  # right cx - left cx, pixels
    right_cy_delta_px: Dist = Dist.constant(0.0)  # right cy - left cy, pixels (vertical misalignment)
    baseline_m: Dist = Dist("uniform", (0.0035, 0.0065))
    residual_rotation_deg: Dist = Dist.constant(0.0)  # right eye's residual rotation, drawn per axis
    convergence_deg: Dist = Dist.constant(0.0)  # toe-in: angle between the optical axes
    scope_angle_deg: Dist = Dist.constant(0.0)  # 0 or 30: optical axis vs scope shaft
    working_distance_m: Dist = Dist("loguniform", (0.04, 0.12))  # lens to look-at point
    working_distance_tail_fraction: float = 0.0  # share of samples drawn from the tail instead
    working_distance_tail_m: Dist = Dist("uniform", (0.15, 0.25))
    view_angle_deg: Dist = Dist("uniform", (0.0, 40.0))  # optical axis vs tissue normal
    azimuth_deg: Dist = Dist("uniform", (0.0, 360.0))  # direction the scope comes from
    roll_deg: Dist = Dist("uniform", (-30.0, 30.0))
    distortion_k1: Dist = Dist.constant(0.0)  # stored only (see above)
    distortion_k2: Dist = Dist.constant(0.0)
    min_tissue_fraction: float = 0.5  # a view showing less tissue than this is redrawn
    max_instrument_fraction: float = 0.5  # ... or more instrument than this

    def validate(self) -> None:
        check_range("scene.camera.resolution_scale", self.resolution_scale, 0.05, 1.0, "must lie in [0.05, 1]")
        check_range("scene.camera.hfov_deg", self.hfov_deg, 1.0, 170.0, "must lie in [1, 170] degrees")
        check_range("scene.camera.fy_over_fx", self.fy_over_fx, 0.5, 2.0, "must lie in [0.5, 2]")
        check_range("scene.camera.cx_offset", self.cx_offset, -0.4, 0.4, "must lie in [-0.4, 0.4]")
        check_range("scene.camera.cy_offset", self.cy_offset, -0.4, 0.4, "must lie in [-0.4, 0.4]")
        check_range("scene.camera.right_fx_ratio", self.right_fx_ratio, 0.5, 2.0, "must lie in [0.5, 2]")
        check_range(
            "scene.camera.right_cx_delta_px", self.right_cx_delta_px, -500.0, 500.0, "must lie in [-500, 500] px"
        )
        check_range(
            "scene.camera.right_cy_delta_px", self.right_cy_delta_px, -500.0, 500.0, "must lie in [-500, 500] px"
        )
        check_range("scene.camera.baseline_m", self.baseline_m, 0.0, 0.1, "must lie in [0, 0.1] m")
        check_range(
            "scene.camera.residual_rotation_deg", self.residual_rotation_deg, -5.0, 5.0, "must lie in [-5, 5] degrees"
        )
        check_range("scene.camera.convergence_deg", self.convergence_deg, -10.0, 10.0, "must lie in [-10, 10] degrees")
        check_range("scene.camera.scope_angle_deg", self.scope_angle_deg, 0.0, 70.0, "must lie in [0, 70] degrees")
        for name in ("working_distance_m", "working_distance_tail_m"):
            check_range(f"scene.camera.{name}", getattr(self, name), 1e-3, 0.6, "must lie in [0.001, 0.6] m")
        check_range("scene.camera.view_angle_deg", self.view_angle_deg, 0.0, 89.0, "must lie in [0, 89]")
        check_range("scene.camera.distortion_k1", self.distortion_k1, -1.0, 1.0, "must lie in [-1, 1]")
        check_range("scene.camera.distortion_k2", self.distortion_k2, -1.0, 1.0, "must lie in [-1, 1]")
        for name in ("working_distance_tail_fraction", "min_tissue_fraction", "max_instrument_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise RecipeError(f"scene.camera.{name}", getattr(self, name), "must lie in [0, 1]")


@dataclass(frozen=True)
class LightConfig:
    """``[scene.light]``: the endoscope light at the lens (a spot light along the optical axis,
    inverse-square falloff), optional fill lights (other ports' light, scattered light)."""

    intensity: Dist = Dist("loguniform", (0.02, 0.06))  # candela per m² of working distance
    exposure_ev: Dist = Dist("uniform", (-0.5, 0.5))  # stops applied to intensity
    cone_angle_deg: Dist = Dist("uniform", (45.0, 70.0))  # half-angle of the cone
    softness: Dist = Dist("uniform", (0.3, 0.8))  # fraction of the cone that falls off
    falloff_exponent: Dist = Dist("uniform", (1.0, 4.0))  # n of the cos^n off-axis falloff (0: none)
    offset_m: Dist = Dist("uniform", (0.001, 0.004))  # light beside the lens, along camera +y
    color_temperature_k: Dist = Dist("uniform", (4500.0, 6500.0))
    ambient: Dist = Dist.constant(0.0)  # fill light, fraction of white
    fill_count: Dist = Dist.constant(0.0)  # point lights 3-10 cm from the lens (rounded; the renderer: <= 7)
    fill_intensity: Dist = Dist("uniform", (0.05, 0.3))  # each, relative to the endoscope light
    # The camera head's automatic exposure: the mean linear luminance it sets the (centre-
    # weighted) metered frame to, 0 = off (fixed exposure: the light's radiance as drawn). With
    # it on, ``exposure_ev`` is the exposure compensation relative to the metered exposure, and
    # the gain also keeps the frame's 98th percentile below ``auto_exposure_peak`` (bright fat and
    # highlights clip, the tissue does not).
    auto_exposure_target: Dist = Dist.constant(0.0)
    auto_exposure_peak: Dist = Dist.constant(0.95)  # luminance allowed at the 98th percentile
    auto_exposure_range_ev: float = 6.0  # the gain stays within +- this many stops of unity
    # White balance (a camera head balanced on white gauze under its light): channel gains that
    # make the light's colour neutral, times a residual error drawn per sample (fraction, on red
    # and blue against green). Off: the light's colour temperature tints the image.
    white_balance: bool = False
    white_balance_error: Dist = Dist.constant(0.0)

    def validate(self) -> None:
        check_range("scene.light.intensity", self.intensity, 0.0, 1e6, "must be >= 0")
        check_range("scene.light.exposure_ev", self.exposure_ev, -20.0, 20.0, "must lie in [-20, 20] stops")
        check_range("scene.light.offset_m", self.offset_m, -0.05, 0.05, "must lie in [-0.05, 0.05] m")
        check_range("scene.light.cone_angle_deg", self.cone_angle_deg, 1.0, 89.0, "must lie in [1, 89]")
        check_range("scene.light.softness", self.softness, 0.0, 1.0, "must lie in [0, 1]")
        check_range("scene.light.falloff_exponent", self.falloff_exponent, 0.0, 50.0, "must lie in [0, 50]")
        check_range(
            "scene.light.color_temperature_k", self.color_temperature_k, 1000.0, 40000.0, "must lie in [1000, 40000] K"
        )
        check_range("scene.light.ambient", self.ambient, 0.0, 1.0, "must lie in [0, 1]")
        # The upper limit is the renderer's (lights per scene): surgical3d.synth.check_recipe.
        check_range("scene.light.fill_count", self.fill_count, 0.0, math.inf, "must be >= 0")
        check_range("scene.light.fill_intensity", self.fill_intensity, 0.0, 10.0, "must lie in [0, 10]")
        check_range("scene.light.auto_exposure_target", self.auto_exposure_target, 0.0, 1.0, "must lie in [0, 1]")
        check_range("scene.light.auto_exposure_peak", self.auto_exposure_peak, 0.05, 4.0, "must lie in [0.05, 4]")
        if not 0.0 <= self.auto_exposure_range_ev <= 16.0:
            raise RecipeError(
                "scene.light.auto_exposure_range_ev", self.auto_exposure_range_ev, "must lie in [0, 16] stops"
            )
        check_range("scene.light.white_balance_error", self.white_balance_error, -0.5, 0.5, "must lie in [-0.5, 0.5]")


@dataclass(frozen=True)
class AssetConfig:
    """``[[scene.assets]]``: one kind of object placed in the scene.

    ``kind`` names a procedural generator (see :mod:`surgical3d.assets`) or ``mesh`` for a user
    file (OBJ / PLY / STL / OFF / GLB / glTF / USD) given by ``path`` with its ``units``.
    ``placement``: ``surface`` rests it on the tissue bed within ``spread_m`` of the centre (or
    at the centre, ``center``); ``near_target`` puts it in view: instruments enter from the
    image border with the tip near the tissue, other objects lie on the tissue in view.
    Texture pattern strengths left unset use the organ type's profile.
    """

    kind: str = ""
    name: str = ""  # instance class name (default: kind)
    count: Dist = Dist.constant(1.0)  # how many (rounded; at most 64, the instance ids)
    scale: Dist = Dist("uniform", (0.9, 1.1))  # relative size
    path: str = ""  # for kind = "mesh": file, relative to the recipe
    units: str = "m"  # units of the file: m | cm | mm
    up_axis: str = "auto"  # for kind = "mesh": auto | x | y | z
    placement: str = "surface"  # surface | center | near_target | in_jaws (a needle, held by a tool)
    spread_m: float = 0.05  # surface placement: x and y drawn in [-spread, spread]
    albedo: tuple[tuple[float, float], ...] = ()  # linear RGB ranges [[r0,r1],[g0,g1],[b0,b1]]
    roughness: Dist = Dist("uniform", (0.3, 0.7))  # base GGX roughness
    wetness: Dist = Dist.constant(0.0)  # weight of the wet clear-coat lobe over the base lobe
    coat_roughness: Dist = Dist("uniform", (0.02, 0.15))  # GGX roughness of the clear coat
    ior: Dist = Dist("uniform", (1.33, 1.45))  # refractive index: Fresnel F0 0.020-0.034
    deformation: Dist = Dist.constant(1.0)  # multiplies the shape noise
    mottling: Dist | None = None  # texture patterns in [0, 1]
    vessels: Dist | None = None
    fat: Dist | None = None
    texture_size: int = 0  # texels (0: the organ's default)
    jaw_deg: Dist = Dist("uniform", (0.0, 60.0))  # instruments: jaw opening (capped per tool)
    wrist_deg: Dist = Dist("uniform", (-30.0, 30.0))  # instruments: wrist pitch and yaw, each
    # The renderer's procedural detail (surgical3d.assets.textures.SHADING_PROFILES), each a
    # multiplier of the organ type's profile (0 = off; instruments and task objects have none):
    detail: Dist = Dist("uniform", (0.8, 1.2))  # colour detail: mottling, vessel networks, lobules
    bump: Dist = Dist("uniform", (0.7, 1.3))  # surface relief (macro and micro normals)
    subsurface: Dist = Dist("uniform", (0.8, 1.2))  # the scattered (wrap-lit, reddish) term

    def validate(self, key: str) -> None:
        for name in ("kind", "name"):
            value = getattr(self, name)
            if value and not PRIM_NAME.fullmatch(value):
                raise RecipeError(f"{key}.{name}", value, PRIM_NAME_RULE)
        if self.kind == "mesh" and not self.path:
            raise RecipeError(f"{key}.path", self.path, "kind = 'mesh' needs a path")
        if self.units not in UNITS_M:
            raise RecipeError(f"{key}.units", self.units, f"must be one of {list(UNITS_M)}")
        if self.up_axis not in UP_AXES:
            raise RecipeError(f"{key}.up_axis", self.up_axis, f"must be one of {list(UP_AXES)}")
        if self.placement not in PLACEMENTS:
            raise RecipeError(f"{key}.placement", self.placement, f"must be one of {list(PLACEMENTS)}")
        if self.placement == "in_jaws" and self.kind != "suture_needle":
            raise RecipeError(f"{key}.placement", self.placement, "only a suture_needle can be held in the jaws")
        if not 0.0 <= self.spread_m <= 0.5:
            raise RecipeError(f"{key}.spread_m", self.spread_m, "must lie in [0, 0.5] m")
        if not 0 <= self.texture_size <= 4096:
            raise RecipeError(f"{key}.texture_size", self.texture_size, "must lie in [0, 4096]")
        # The upper limit is the instance ids' (per class): surgical3d.synth.check_recipe.
        check_range(f"{key}.count", self.count, 0.0, math.inf, "must be >= 0")
        check_range(f"{key}.scale", self.scale, 1e-3, 1e3, "must lie in [0.001, 1000]")
        for name in ("roughness", "wetness", "coat_roughness", "mottling", "vessels", "fat"):
            d = getattr(self, name)
            if d is not None:
                check_range(f"{key}.{name}", d, 0.0, 1.0, "must lie in [0, 1]")
        check_range(f"{key}.ior", self.ior, 1.0, 3.0, "must lie in [1, 3]")
        check_range(f"{key}.deformation", self.deformation, 0.0, 5.0, "must lie in [0, 5]")
        check_range(f"{key}.jaw_deg", self.jaw_deg, -20.0, 80.0, "must lie in [-20, 80] degrees")
        check_range(f"{key}.wrist_deg", self.wrist_deg, -90.0, 90.0, "must lie in [-90, 90] degrees")
        for name in ("detail", "bump", "subsurface"):
            check_range(f"{key}.{name}", getattr(self, name), 0.0, 4.0, "must lie in [0, 4]")
        if self.albedo:
            if len(self.albedo) != 3 or any(len(r) != 2 for r in self.albedo):
                raise RecipeError(f"{key}.albedo", [list(r) for r in self.albedo], "expected [[r0,r1],[g0,g1],[b0,b1]]")
            for lo, hi in self.albedo:
                if not 0 <= lo <= hi <= 1:
                    raise RecipeError(
                        f"{key}.albedo", [list(r) for r in self.albedo], "each range needs 0 <= low <= high <= 1"
                    )

    @property
    def class_name(self) -> str:
        """The instance class this asset's prims belong to."""
        return self.name or self.kind


@dataclass(frozen=True)
class SceneConfig:
    """``[scene]``: the template and what goes into it."""

    template: str = "abdomen"  # scenes/<template>.usda
    camera: CameraConfig = field(default_factory=CameraConfig)
    light: LightConfig = field(default_factory=LightConfig)
    assets: tuple[AssetConfig, ...] = ()
    effects: EffectsConfig = field(default_factory=lambda: EffectsConfig())

    def validate(self) -> None:
        self.camera.validate()
        self.light.validate()
        for i, a in enumerate(self.assets):
            a.validate(f"scene.assets[{i}]")
        names = [a.class_name for a in self.assets]
        if len(set(names)) != len(names):
            raise RecipeError("scene.assets", names, "asset names must be unique (set name = ...)")
        self.effects.validate()


@dataclass(frozen=True)
class EffectsConfig:
    """``[scene.effects]``: endoscope artefacts applied to RGB only (never to depth). Pixel
    sizes are at the render's resolution. ``*_fraction`` is the share of samples that get the
    artefact (its strength is drawn for every sample and stored; 0 when off). Blood is a stain
    on the tissue textures and fluid a film pooled on the tissue (both the same in both eyes, no
    geometry)."""

    vignetting: Dist = Dist("uniform", (0.2, 0.5))  # edge darkening, 0 = none
    noise_std: Dist = Dist("uniform", (0.0, 0.01))  # Gaussian sensor noise, fraction of 255
    motion_blur_px: Dist = Dist.constant(0.0)  # length of the linear blur
    defocus_px: Dist = Dist.constant(0.0)  # radius of the disk blur
    smoke_fraction: float = 0.0
    smoke_density: Dist = Dist("uniform", (0.05, 0.5))  # opacity of the haze
    blood_fraction: float = 0.0
    blood_coverage: Dist = Dist("uniform", (0.02, 0.15))  # share of each tissue texture stained
    specular_bloom: Dist = Dist.constant(0.0)  # glow around saturated highlights, 0 = none
    # Pooled fluid (surgical3d.assets.fluids): the share of samples with pools on their tissue,
    # the share of each tissue surface under them, and how much of the fluid is blood (0: clear
    # irrigation, 1: blood); smooth wet films in the surface's upward-facing concavities.
    fluid_fraction: float = 0.0
    fluid_amount: Dist = Dist("uniform", (0.03, 0.15))
    fluid_blood: Dist = Dist("uniform", (0.0, 1.0))
    # Contact shading (surgical3d.synth.effects.contact_shadow): where two surfaces meet (an
    # organ resting on the bed, one cutting into another) the crease darkens, by up to
    # ``contact_shadow`` (0 = none) over ``contact_radius_m`` around the seam; every sample.
    contact_shadow: Dist = Dist.constant(0.0)
    contact_radius_m: Dist = Dist("uniform", (0.001, 0.003))
    compression_fraction: float = 0.0
    compression_quality: Dist = Dist("uniform", (40.0, 90.0))  # JPEG quality of the re-encoding
    # A circular field stop (SD laparoscopes: the round image of the scope's relay optics inside
    # the sensor's rectangle): the share of samples with one, and its radius as a fraction of
    # half the image diagonal (1 = through the corners), about the image centre; black outside.
    field_stop_fraction: float = 0.0
    field_stop_radius: Dist = Dist("uniform", (0.6, 0.85))

    def validate(self) -> None:
        check_range("scene.effects.vignetting", self.vignetting, 0.0, 1.0, "must lie in [0, 1]")
        check_range("scene.effects.noise_std", self.noise_std, 0.0, 0.5, "must lie in [0, 0.5]")
        check_range("scene.effects.motion_blur_px", self.motion_blur_px, 0.0, 100.0, "must lie in [0, 100]")
        check_range("scene.effects.defocus_px", self.defocus_px, 0.0, 50.0, "must lie in [0, 50]")
        check_range("scene.effects.smoke_density", self.smoke_density, 0.0, 1.0, "must lie in [0, 1]")
        check_range("scene.effects.blood_coverage", self.blood_coverage, 0.0, 1.0, "must lie in [0, 1]")
        check_range("scene.effects.fluid_amount", self.fluid_amount, 0.0, 1.0, "must lie in [0, 1]")
        check_range("scene.effects.fluid_blood", self.fluid_blood, 0.0, 1.0, "must lie in [0, 1]")
        check_range("scene.effects.contact_shadow", self.contact_shadow, 0.0, 1.0, "must lie in [0, 1]")
        check_range("scene.effects.contact_radius_m", self.contact_radius_m, 0.0, 0.05, "must lie in [0, 0.05]")
        check_range("scene.effects.specular_bloom", self.specular_bloom, 0.0, 5.0, "must lie in [0, 5]")
        check_range("scene.effects.compression_quality", self.compression_quality, 1.0, 100.0, "must lie in [1, 100]")
        check_range("scene.effects.field_stop_radius", self.field_stop_radius, 0.1, 1.5, "must lie in [0.1, 1.5]")
        for name in (
            "smoke_fraction",
            "blood_fraction",
            "fluid_fraction",
            "compression_fraction",
            "field_stop_fraction",
        ):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise RecipeError(f"scene.effects.{name}", getattr(self, name), "must lie in [0, 1]")


@dataclass(frozen=True)
class DemoConfig:
    """``[demo]``: scripted demonstrations (``surgical3d demos``). The scene, rig, light,
    assets and effects of each episode are drawn as for a sample; this section adds the task,
    its timing, where the task object lies, the trocars and the expert's speeds. The task's
    name is checked against the registry by the demonstration stage
    (:func:`surgical3d.demos.check_demo_recipe`)."""

    task: str = "peg_pickup"  # peg_pickup | suture_grasp_loop | retract_and_cut
    look_at: str = ""  # the camera looks at this tissue asset (its name) only; "": any tissue, as render
    episodes: int = 50  # episodes a run writes unless --episodes says otherwise
    fps: int = 10  # control and recording rate (frames per second)
    max_steps: int = 200  # an episode that has not succeeded by then ends as a failure
    # Regions of the task object, in the left image: radius about the principal point as a
    # fraction of half the image height (the paper's Test1 inner region, Test2 outer ring).
    regions: dict[str, float] = field(default_factory=lambda: {"inner": 2.0, "outer": 1.0})  # draw weights
    inner_radius: float = 0.35  # inner region: radius <= this
    outer_radius: float = 0.75  # outer region: inner_radius < radius <= this
    rcm_distance_m: Dist = Dist("uniform", (0.07, 0.11))  # tip to trocar along the shaft at the start
    speed_m_s: Dist = Dist("uniform", (0.008, 0.014))  # expert's tip speed
    angular_speed_deg_s: Dist = Dist("uniform", (30.0, 50.0))  # expert's wrist speed
    jaw_speed_deg_s: Dist = Dist("uniform", (80.0, 120.0))
    approach_height_m: Dist = Dist("uniform", (0.008, 0.014))  # above the grasp point before descending
    grasp_tolerance_m: float = 0.0015  # the grasp point must lie this close to the jaws' grip point
    lift_m: Dist = Dist("uniform", (0.02, 0.03))  # how far the expert lifts (peg_pickup)
    success_lift_m: float = 0.010  # peg_pickup succeeds held this far above its rest height ...
    hold_s: float = 3.0  # ... for this long
    retract_m: float = 0.015  # retract_and_cut: fundus displacement towards image left
    execution_noise_m: float = 0.0  # std of a per-step tip offset added to the expert's command
    kinematic_offset_mm: float = 0.0  # measured tool poses carry a constant error of this size ...
    kinematic_offset_deg: float = 0.0  # ... and angle (the paper's robustness test; 0: none)

    def validate(self) -> None:
        if self.episodes < 1:
            raise RecipeError("demo.episodes", self.episodes, "must be >= 1")
        if not 1 <= self.fps <= 120:
            raise RecipeError("demo.fps", self.fps, "must be in [1, 120]")
        if self.max_steps < 2:
            raise RecipeError("demo.max_steps", self.max_steps, "must be >= 2")
        known = ("inner", "outer")
        for name, w in self.regions.items():
            if name not in known:
                raise RecipeError(f"demo.regions.{name}", w, f"unknown region (known: {list(known)})")
            if not w >= 0:
                raise RecipeError(f"demo.regions.{name}", w, "must be >= 0")
        if not self.regions or sum(self.regions.values()) <= 0:
            raise RecipeError("demo.regions", self.regions, "needs a region with weight > 0")
        if not 0 < self.inner_radius < self.outer_radius <= 1.2:
            raise RecipeError(
                "demo.inner_radius", [self.inner_radius, self.outer_radius], "needs 0 < inner < outer <= 1.2"
            )
        check_range("demo.rcm_distance_m", self.rcm_distance_m, 0.02, 0.25, "must lie in [0.02, 0.25]")
        check_range("demo.speed_m_s", self.speed_m_s, 1e-4, 0.1, "must lie in [0.0001, 0.1]")
        check_range("demo.angular_speed_deg_s", self.angular_speed_deg_s, 1.0, 360.0, "must lie in [1, 360]")
        check_range("demo.jaw_speed_deg_s", self.jaw_speed_deg_s, 1.0, 720.0, "must lie in [1, 720]")
        check_range("demo.approach_height_m", self.approach_height_m, 0.0, 0.05, "must lie in [0, 0.05]")
        check_range("demo.lift_m", self.lift_m, 0.0, 0.1, "must lie in [0, 0.1]")
        for name, lo, hi in (
            ("grasp_tolerance_m", 1e-5, 0.01),
            ("success_lift_m", 0.0, 0.1),
            ("hold_s", 0.0, 60.0),
            ("retract_m", 0.0, 0.1),
            ("execution_noise_m", 0.0, 0.005),
            ("kinematic_offset_mm", 0.0, 50.0),
            ("kinematic_offset_deg", 0.0, 30.0),
        ):
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise RecipeError(f"demo.{name}", v, f"must lie in [{lo:g}, {hi:g}]")


@dataclass(frozen=True)
class Recipe:
    """A whole recipe. ``text`` is the TOML it came from (stored in the manifest)."""

    render: RenderConfig = field(default_factory=RenderConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    demo: DemoConfig | None = None  # [demo]: only recipes for ``surgical3d demos`` have one
    text: str = ""
    overrides: tuple[str, ...] = ()  # --set key=value items applied on top of ``text``
    path: str = ""

    @property
    def sha256(self) -> str:
        """Identity of the dataset this recipe makes: hash of its canonical resolved form."""
        return hashlib.sha256(canonical_repr(self).encode()).hexdigest()

    @property
    def display_text(self) -> str:
        """The TOML with the overrides appended as comments (for manifests and cards)."""
        if not self.overrides:
            return self.text
        return self.text.rstrip("\n") + "\n\n# overrides\n" + "".join(f"# --set {o}\n" for o in self.overrides)

    def asset_dir(self) -> Path:
        """Folder that relative asset paths are resolved against."""
        return Path(self.path).parent if self.path else Path.cwd()


def canonical_repr(recipe: Recipe) -> str:
    """A stable text of every resolved field (not the comments or layout of the TOML)."""

    def conv(obj: Any) -> Any:
        if dataclasses.is_dataclass(obj):
            return {
                f.name: conv(getattr(obj, f.name))
                for f in dataclasses.fields(obj)
                if not isinstance(obj, Recipe)
                or (f.name not in ("text", "path", "overrides") and not (f.name == "demo" and obj.demo is None))
            }
        if isinstance(obj, dict):
            return {k: conv(v) for k, v in sorted(obj.items())}
        if isinstance(obj, tuple | list):
            return [conv(v) for v in obj]
        return obj

    return json.dumps(conv(recipe), sort_keys=True)
