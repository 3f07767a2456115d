"""What the USD writer and reader share: the instance-id key and the light colour conventions."""

from __future__ import annotations

import math

import numpy as np

#: customData key holding a prim's instance id (the value in the ``*_instances`` images).
INSTANCE_ID_KEY = "surgical3d:instanceId"
#: Per-vertex film weight of pooled fluid on a mesh (surgical3d.assets.fluids), in [0, 1].
FILM_PRIMVAR = "surgical3d:film"


def gf_matrix(T: np.ndarray):
    """A (4, 4) column-vector transform as a Gf.Matrix4d."""
    from pxr import Gf

    # Gf matrices act on row vectors: store the transpose of our column-vector transform.
    return Gf.Matrix4d(*[float(x) for x in np.asarray(T, float).T.ravel()])


def blackbody_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate linear RGB of a black body, normalised to max 1 (Tanner Helland's fit)."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, b]) / 255.0, 0, 1) ** 2.2
    return tuple(float(x) for x in rgb / rgb.max())  # type: ignore[return-value]
