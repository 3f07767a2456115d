"""Pooled fluid: the concavity it ranks by against closed-form curvature, and where its films lie."""

from __future__ import annotations

import numpy as np
import pytest

from surgical3d.assets.fluids import BLOOD_FILM_OPACITY, BLOOD_FILM_RGB, concavity, film_color, pooled_film
from surgical3d.assets.geometry import cube_sphere, grid_faces, welded_normals


def _dented_plane(n=101, half=0.05, depth=0.003, sigma=0.01):
    """A plane z = 0 (normals +z) with a Gaussian dent z = -depth exp(-r^2 / 2 sigma^2) at the
    origin: at its bottom f_xx = f_yy = depth / sigma^2, so its concavity is depth / sigma^2."""
    g = np.linspace(-half, half, n)
    x, y = np.meshgrid(g, g)
    z = -depth * np.exp(-(x**2 + y**2) / (2 * sigma**2))
    v = np.c_[x.ravel(), y.ravel(), z.ravel()]
    f = grid_faces(n, n)
    return v, f, welded_normals(v, f)


def test_concavity_is_minus_the_mean_curvature_on_a_sphere_a_plane_and_a_dent():
    R = 0.05
    v, f, _ = cube_sphere(30)  # six faces with their own vertices: seams everywhere
    v = v * R
    k = concavity(v, f, welded_normals(v, f))
    assert np.median(k) == pytest.approx(-1 / R, rel=1e-3)
    assert np.all(k < 0) and np.all(k > -1.5 / R)  # cube corners are the worst
    # Seam vertices (coincident copies on two faces) get one value, as if welded.
    key = np.round(v, 9)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    dup = counts[inv] > 1
    assert dup.sum() > 100
    for u in np.unique(inv[dup])[:50]:
        assert np.ptp(k[inv == u]) == 0
    # Outward normals flipped: the same surface seen from inside is concave.
    k_in = concavity(v, f[:, ::-1], -welded_normals(v, f))
    np.testing.assert_allclose(k_in, -k, rtol=1e-9)

    pv, pf, pn = _dented_plane(depth=0.0)
    np.testing.assert_allclose(concavity(pv, pf, pn), 0.0, atol=1e-6)
    dv, df, dn = _dented_plane()
    kd = concavity(dv, df, dn)
    centre = np.argmin(np.hypot(dv[:, 0], dv[:, 1]))
    assert kd[centre] == pytest.approx(0.003 / 0.01**2, rel=0.05)
    assert concavity(*_dented_plane(depth=0.006))[centre] == pytest.approx(0.006 / 0.01**2, rel=0.05)
    assert kd[np.hypot(dv[:, 0], dv[:, 1]) > 0.04].max() < 1.0  # flat far from the dent


def test_pools_form_in_the_dent_over_the_asked_share_and_nowhere_facing_down():
    v, f, n = _dented_plane(depth=0.006)  # a fold of ~1.7 cm radius at its bottom
    r = np.hypot(v[:, 0], v[:, 1])
    for amount in (0.02, 0.1):
        film = pooled_film(v, f, n, amount, np.random.default_rng(0))
        assert film.dtype == np.float32 and film.min() >= 0 and film.max() <= 1
        assert np.mean(film > 0.5) == pytest.approx(amount, abs=0.01)
        assert film[r < 0.004].min() > 0.99  # the bottom of the dent is under the pool
    film = pooled_film(v, f, n, 0.02, np.random.default_rng(0))
    assert np.all(film[r > 0.02] < 0.5)  # a 2 % pool is the dent's, not the random field's
    assert not pooled_film(v, f, n, 0.0, np.random.default_rng(0)).any()
    # The same surface hung upside down (a ceiling) or as a wall holds no fluid.
    assert not pooled_film(v, f, n, 0.1, np.random.default_rng(0), up=-np.ones(len(v))).any()
    assert not pooled_film(v, f, n, 0.1, np.random.default_rng(0), up=np.zeros(len(v))).any()
    # A tight convexity (a 1 cm sphere, a vessel's crown) sheds it; a 5 cm one holds films.
    for R, wet in ((0.01, False), (0.05, True)):
        sv, sf, _ = cube_sphere(20)
        sv = sv * R
        assert pooled_film(sv, sf, welded_normals(sv, sf), 0.1, np.random.default_rng(0)).any() == wet
    # The random field moves the pools between draws; the same draw gives the same film.
    a, b = (pooled_film(v, f, n, 0.1, np.random.default_rng(s)) for s in (1, 2))
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, pooled_film(v, f, n, 0.1, np.random.default_rng(1)))


def test_film_colour_runs_from_clear_irrigation_to_blood():
    assert film_color(0.0)[3] == 0.0  # clear: the tissue's colour is untouched
    np.testing.assert_allclose(film_color(1.0), (*BLOOD_FILM_RGB, BLOOD_FILM_OPACITY))
    half = film_color(0.5)
    assert half[3] == pytest.approx(BLOOD_FILM_OPACITY / 2)
    # The shader's mix(albedo, rgb, opacity): diluted blood over any tissue colour (from dark
    # liver to white fat) darkens every channel and reddens it; it never lightens a channel.
    for albedo in ((0.25, 0.06, 0.04), (0.6, 0.25, 0.3), (0.8, 0.7, 0.5), (0.9, 0.9, 0.9)):
        a = np.asarray(albedo)
        for b in (0.1, 0.3, 0.6, 1.0):
            rgb, o = np.asarray(film_color(b)[:3]), film_color(b)[3]
            mixed = a * (1 - o) + rgb * o
            assert (mixed <= a + 1e-12).all(), (albedo, b)
            assert mixed[0] / mixed[1] > a[0] / a[1], (albedo, b)
