"""What the benchmarks need to run on this tree and on older checkouts (``--compare TREE``)."""

from __future__ import annotations

import inspect
from typing import Any


def effects_like_the_worker(apply_effects: Any, eye: Any, params: dict, index: int) -> Any:
    """``apply_effects`` on an ``EyeRender`` as the worker calls it: with the camera head's gain
    (sensor noise scales with it), the eye's depth (volumetric smoke) and its instance ids
    (contact shading) where the tree's ``apply_effects`` takes them; older trees take fewer."""
    takes = inspect.signature(apply_effects).parameters
    kw: dict[str, Any] = {}
    if "gain" in takes and getattr(eye, "gain", None) is not None:
        kw["gain"] = eye.gain
    if "depth" in takes:
        kw["depth"] = eye.depth_m
    if "ids" in takes:
        kw["ids"] = eye.instances
    return apply_effects(eye.rgb, eye.K, params, index, **kw)
