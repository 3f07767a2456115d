"""Recipes: typed, frozen, strict TOML configs for a synthetic dataset.

``load_recipe(path_or_name)`` → :class:`Recipe` (frozen dataclasses of :mod:`.sections`, every
randomised value a :class:`Dist`). This package knows no generator, template or file beyond the
recipe itself: the synthetic stage checks those (:func:`surgical3d.synth.check_recipe`).
The same strict loader builds other option dataclasses from TOML (:func:`load_config`).
"""

from .dist import DIST_KINDS, MIN_NORMAL_MASS, Dist, check_range, normal_mass, parse_dist
from .loading import (
    SHIPPED_RECIPES_DIR,
    apply_overrides,
    build_config,
    field_docs,
    load_config,
    load_recipe,
    loads_recipe,
    parse_override,
    resolve_recipe,
    shipped_recipes,
)
from .sections import (
    BACKENDS,
    IMAGE_FORMATS,
    MAX_SEED,
    PLACEMENTS,
    PRIM_NAME,
    UNITS_M,
    UP_AXES,
    AssetConfig,
    CameraConfig,
    DemoConfig,
    EffectsConfig,
    LightConfig,
    Recipe,
    RenderConfig,
    SceneConfig,
    canonical_repr,
)

__all__ = [
    "BACKENDS",
    "DIST_KINDS",
    "IMAGE_FORMATS",
    "MAX_SEED",
    "MIN_NORMAL_MASS",
    "PLACEMENTS",
    "PRIM_NAME",
    "SHIPPED_RECIPES_DIR",
    "UNITS_M",
    "UP_AXES",
    "AssetConfig",
    "CameraConfig",
    "DemoConfig",
    "Dist",
    "EffectsConfig",
    "LightConfig",
    "Recipe",
    "RenderConfig",
    "SceneConfig",
    "apply_overrides",
    "build_config",
    "canonical_repr",
    "check_range",
    "field_docs",
    "load_config",
    "load_recipe",
    "loads_recipe",
    "normal_mass",
    "parse_dist",
    "parse_override",
    "resolve_recipe",
    "shipped_recipes",
]
