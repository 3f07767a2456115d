"""The README's recipe for scanned meshes works as written: a generated mesh stands in for the
scan, at the path, units and up axis the recipe gives."""

from __future__ import annotations

import re

import numpy as np
from helpers import ROOT

from surgical3d.recipe import load_recipe
from surgical3d.synth import StageRenderer, build_stage, draw_sample


def _readme_block(heading: str) -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index(heading) :]
    m = re.search(r"```toml\n(.*?)```", section, re.S)
    assert m is not None, heading
    return m.group(1)


def test_the_scanned_mesh_recipe_of_the_readme_renders_its_mesh(tmp_path):
    import trimesh

    toml = _readme_block("### Scanned and anatomical organ meshes")
    path = re.search(r'path = "([^"]+)"', toml).group(1)  # type: ignore[union-attr]
    # A 12 x 8 x 6 cm ellipsoid in millimetres with +y up, as the recipe says the file is.
    mesh = trimesh.creation.icosphere(subdivisions=4)
    mesh.apply_scale([60.0, 30.0, 40.0])  # x, y (up), z half-axes in mm
    (tmp_path / path).parent.mkdir(parents=True)
    mesh.export(tmp_path / path)
    (tmp_path / "recipe.toml").write_text(toml)
    recipe = load_recipe(tmp_path / "recipe.toml")
    sample = draw_sample(recipe, 0)
    (inst,) = [i for i in sample.instances if i.class_name == "scanned_liver"]
    v = np.concatenate([p.vertices for p in inst.parts])
    # Metres, +z up: the file's y (30 mm half-axis) became z; the draw's scale multiplies all.
    ext = np.ptp(v, axis=0) / np.ptp(v, axis=0).max()
    np.testing.assert_allclose(ext, [1.0, 40 / 60, 30 / 60], atol=0.02)
    assert 0.05 < np.ptp(v, axis=0).max() < 0.2
    eyes = StageRenderer(sample.width, sample.height).render_stage(build_stage(sample, tmp_path / "tex"))
    assert (eyes["left"].instances == inst.instance_id).mean() > 0.05
