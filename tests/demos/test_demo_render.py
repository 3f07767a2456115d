"""Per-step demonstration rendering: the moving meshes drawn over the static base layers give
exactly the pixels, depth and ids of a full render of the scene at the same exposure; the
ring and the instrument show where the world says they are."""

from __future__ import annotations

import numpy as np
import pytest

from surgical3d import stereo_rig
from surgical3d.demos.episode import draw_episode
from surgical3d.demos.render import EpisodeRenderer
from surgical3d.demos.tasks import get_task
from surgical3d.recipe import load_recipe


@pytest.fixture(scope="module")
def episode_renderer(renderer_factory):
    # Auto exposure off: the layered mode holds the first step's gain, the full mode meters
    # every step; with a fixed gain the two must agree exactly.
    recipe = load_recipe(
        "demo_peg_pickup", ["render.width=96", "render.height=72", "scene.light.auto_exposure_target=0.0"]
    )
    ep = draw_episode(recipe, 2, get_task("peg_pickup"))
    er = EpisodeRenderer(renderer_factory(96, 72), ep.sample, ep.world)
    yield ep, er
    er.close()


def test_layered_render_equals_a_full_render(episode_renderer):
    ep, er = episode_renderer
    arm = ep.world.arms[0]
    q0 = arm.q.copy()
    for k in range(3):  # the first call builds the layers; later ones reuse them
        arm.q = q0 + np.array([0.02, -0.01, 0.004, 0.1, 0.2, -0.15, 0.3]) * k
        layered, full = er.render("layered"), er.render("full")
        for eye in ("left", "right"):
            assert np.array_equal(layered[eye].depth_m, full[eye].depth_m)
            assert np.array_equal(layered[eye].instances, full[eye].instances)
            assert np.array_equal(layered[eye].rgb, full[eye].rgb)
    arm.q = q0


def test_the_ring_and_the_tool_are_rendered_where_the_world_puts_them(episode_renderer):
    ep, er = episode_renderer
    eyes = er.render()
    left = eyes["left"]
    ring = ep.world.bodies["ring"]
    # The ring's instance id covers the projection of the ring's centre region in the image.
    uv = stereo_rig.project(stereo_rig.transform(np.linalg.inv(left.cam2world), ring.pose[:3, 3][None]), left.K)[0]
    ids = left.instances
    v0, u0 = round(float(uv[1])), round(float(uv[0]))
    window = ids[max(0, v0 - 6) : v0 + 7, max(0, u0 - 6) : u0 + 7]
    assert np.any(window == ring.instance_id)
    # The instrument covers pixels of its own instance id.
    tool = left.instances == ep.world.arms[0].instance_id
    assert tool.sum() > 20
