"""Realism (issue 13): the realism benchmark's statistics on images whose answer is known, the
camera head on the paper's recipe, and the new recipe fields' one-line errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from helpers import ROOT

from surgical3d.errors import RecipeError
from surgical3d.recipe import loads_recipe

sys.path.insert(0, str(ROOT / "benchmarks"))
import realism


def test_band_pass_detail_of_known_images():
    flat = np.full((360, 640, 3), 128, np.uint8)
    assert realism.band_pass_detail(flat) == 0.0
    # Vertical stripes of 100 / 140 one pixel wide: |Laplacian| = 2 * 40 everywhere, grey 120.
    stripes = np.where(np.arange(640) % 2 == 0, 100, 140).astype(np.uint8)
    img = np.broadcast_to(stripes[None, :, None], (360, 640, 3)).copy()
    assert realism.band_pass_detail(img) == pytest.approx(80 / 120, rel=1e-3)


def test_highlight_count_and_frame_statistics():
    img = np.full((100, 100, 3), 100, np.uint8)
    img[10:12, 10:12] = 255  # three spots of 4 px, one single pixel (too small to count)
    img[50:52, 50:52] = 250
    img[80:82, 20:22] = 252
    img[90, 90] = 255
    assert realism.highlight_count(img) == 3
    img[..., 0] = np.where(img[..., 0] == 100, 140, img[..., 0])
    stats = realism.frame_stats(img, np.ones((100, 100), bool))
    assert stats["tissue R/G"] == pytest.approx(1.4) and stats["tissue B/G"] == pytest.approx(1.0)
    assert stats["clipped"] == pytest.approx(13 / 10000)


def test_the_camera_head_keeps_the_paper_recipe_out_of_clipping():
    """surgical3d.toml at 192x108 (6 pairs): auto exposure leaves at most a few percent clipped
    and no frame near black or white; white balance leaves tissue pink (B/G about 1)."""
    rows = [
        realism.frame_stats(rgb, tissue)
        for _, rgb, tissue, _ in realism.render_frames("recipes/surgical3d.toml", 6, "192x108")
    ]
    clipped = np.array([r["clipped"] for r in rows])
    lum = np.array([r["luminance"] for r in rows])
    assert np.median(clipped) <= 0.03 and clipped.max() <= 0.1, clipped
    assert lum.min() > 0.05 and lum.max() < 0.85, lum
    rg = np.nanmedian([r["tissue R/G"] for r in rows])
    bg = np.nanmedian([r["tissue B/G"] for r in rows])
    assert 1.2 <= rg <= 1.7 and 0.85 <= bg <= 1.15, (rg, bg)


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        (
            '[[scene.assets]]\nkind = "liver"\ndetail = { uniform = [0.0, 5.0] }\n',
            "r.toml: scene.assets[0].detail = [0.0, 5.0]: must lie in [0, 4]",
        ),
        ('[[scene.assets]]\nkind = "liver"\nbump = -1.0\n', "r.toml: scene.assets[0].bump = -1.0: must lie in [0, 4]"),
        (
            '[[scene.assets]]\nkind = "liver"\nsubsurface = 9.0\n',
            "r.toml: scene.assets[0].subsurface = 9.0: must lie in [0, 4]",
        ),
        (
            "[scene.light]\nauto_exposure_target = 1.5\n",
            "r.toml: scene.light.auto_exposure_target = 1.5: must lie in [0, 1]",
        ),
        (
            "[scene.light]\nauto_exposure_peak = 0.0\n",
            "r.toml: scene.light.auto_exposure_peak = 0.0: must lie in [0.05, 4]",
        ),
        (
            "[scene.light]\nauto_exposure_range_ev = 20.0\n",
            "r.toml: scene.light.auto_exposure_range_ev = 20.0: must lie in [0, 16] stops",
        ),
        (
            "[scene.light]\nwhite_balance_error = { uniform = [-0.6, 0.1] }\n",
            "r.toml: scene.light.white_balance_error = [-0.6, 0.1]: must lie in [-0.5, 0.5]",
        ),
        (
            "[scene.effects]\nfield_stop_fraction = 1.5\n",
            "r.toml: scene.effects.field_stop_fraction = 1.5: must lie in [0, 1]",
        ),
        (
            "[scene.effects]\nfield_stop_radius = 0.05\n",
            "r.toml: scene.effects.field_stop_radius = 0.05: must lie in [0.1, 1.5]",
        ),
    ],
)
def test_new_fields_reject_bad_values_in_one_line(toml, message):
    with pytest.raises(RecipeError) as e:
        loads_recipe(toml, path="r.toml")
    assert str(e.value) == message


def test_the_sheet_holds_the_frames_asked_for(tmp_path, monkeypatch):
    """``--sheet-indices`` picks the frames, ``--sheet-whole N`` puts them whole, N times smaller,
    two a row; an index beyond the samples rendered is refused."""
    import cv2

    sheet = tmp_path / "s.png"
    args = ["realism.py", "--samples", "3", "--size", "192x108", "--sheet", str(sheet)]
    monkeypatch.setattr(sys, "argv", [*args, "--sheet-indices", "2,0", "--sheet-whole", "2"])
    realism.main()
    frames = dict((i, rgb) for i, rgb, _, _ in realism.render_frames("recipes/surgical3d.toml", 3, "192x108"))
    img = cv2.imread(str(sheet))[..., ::-1]
    assert img.shape == (54, 192, 3)
    for k, i in enumerate((2, 0)):
        small = cv2.resize(frames[i], (96, 54), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(img[:, 96 * k : 96 * (k + 1)], small)
    monkeypatch.setattr(sys, "argv", [*args, "--sheet-indices", "1,3"])
    with pytest.raises(SystemExit, match=r"--sheet-indices \[3\]: beyond the 3 samples rendered"):
        realism.main()
