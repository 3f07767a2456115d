"""The bimanual tasks (suture_grasp_loop, retract_and_cut): the winding and deformation
predicates against analytic values, the success monitors failing on unfinished subtasks, the
experts succeeding kinematically, and one rendered episode of each (the deformable meshes)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surgical3d.demos import bimanual as bm
from surgical3d.demos.episode import draw_episode
from surgical3d.demos.rollout import run_episode
from surgical3d.demos.tasks import get_task, task_names
from surgical3d.recipe import load_recipe
from tests.helpers import ROOT

SUTURE = ROOT / "surgical3d" / "recipes" / "demo_suture_grasp_loop.toml"
RETRACT = ROOT / "surgical3d" / "recipes" / "demo_retract_and_cut.toml"


def circle(c, u, r, turns, n=200, phase=0.0):
    u = np.asarray(u, float) / np.linalg.norm(u)
    e1 = np.cross(u, [1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.cross(u, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    t = phase + np.linspace(0.0, 2 * math.pi * turns, n)
    return np.asarray(c) + r * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2) + 0.003 * np.sin(3 * t)[:, None] * u


def test_tasks_registered():
    assert {"peg_pickup", "suture_grasp_loop", "retract_and_cut"} <= set(task_names())
    assert get_task("suture_grasp_loop").n_arms == 2 and get_task("retract_and_cut").n_arms == 2


def test_winding_angle_analytic_circles():
    c, u = np.array([0.01, -0.02, 0.03]), np.array([0.2, 0.3, 1.0])
    assert bm.winding_angle(circle(c, u, 0.006, 1.0), c, u) == pytest.approx(2 * math.pi, abs=1e-9)
    assert bm.winding_angle(circle(c, u, 0.006, 1.5), c, u) == pytest.approx(3 * math.pi, abs=1e-9)
    assert bm.winding_angle(circle(c, -u, 0.006, 1.0), c, u) == pytest.approx(-2 * math.pi, abs=1e-9)
    # a circle not enclosing the axis (its centre 8 mm off, radius 3 mm) winds ~0
    off = c + 0.008 * np.cross(u / np.linalg.norm(u), [1.0, 0.0, 0.0]) / np.linalg.norm(np.cross(u, [1, 0, 0]))
    assert abs(bm.winding_angle(circle(off, u, 0.003, 1.0), c, u)) < 1e-9
    # a turn outside the 10 mm radius does not count, and leaving the radius restarts the count
    assert bm.winding_angle(circle(c, u, 0.012, 1.0), c, u) == 0.0
    path = np.concatenate([circle(c, u, 0.006, 0.75), circle(c, u, 0.02, 0.1), circle(c, u, 0.006, 0.5)])
    assert bm.winding_angle(path, c, u) == pytest.approx(math.pi, abs=1e-9)


def test_gaussian_falloff_exact_at_centre_zero_far():
    g = np.array([0.01, 0.02, 0.0])
    far = g + np.array([[3 * bm.SIGMA_M, 0, 0], [0, 0.1, 0], [0, 0, -0.05]])
    w = bm.gaussian_falloff(np.vstack([g, far, g + np.array([bm.SIGMA_M, 0, 0])]), g)
    assert w[0] == 1.0 and np.all(w[1:4] == 0.0)
    floor = math.exp(-4.5)
    assert w[4] == pytest.approx((math.exp(-0.5) - floor) / (1 - floor), rel=1e-12)


def test_thread_centreline_follows_anchors_tails_still():
    t = np.linspace(0, 0.1, 101)
    rest = np.c_[t, np.zeros_like(t), np.full_like(t, 0.0002)]
    a, b = 30, 70
    moved = [rest[a] + [0.0, 0.0, 0.01], rest[b] + [0.0, 0.005, 0.01]]
    out = bm.thread_centreline(rest, [a, b], moved)
    assert np.array_equal(out[a], moved[0]) and np.array_equal(out[b], moved[1])
    assert np.allclose(out[0], rest[0], atol=1e-12) and np.allclose(out[-1], rest[-1], atol=1e-12)
    assert np.all(out[:, 2] >= rest[:, 2])
    # the span has slack (rest length 40 mm, chord ~40.3 mm: none) -> straight between anchors
    assert np.allclose(out[50], (moved[0] + moved[1]) / 2, atol=1e-12)
    # anchors pulled together: the span sags below the chord
    close = [rest[a] + [0.01, 0, 0.02], rest[b] + [-0.01, 0, 0.02]]
    sag = bm.thread_centreline(rest, [a, b], close)
    assert sag[50, 2] < 0.0202 - 1e-3


@pytest.fixture(scope="module")
def suture_recipe():
    return load_recipe(SUTURE)


@pytest.fixture(scope="module")
def retract_recipe():
    return load_recipe(RETRACT)


def test_thread_deform_rest_is_the_asset_and_grasp_moves_it(suture_recipe):
    ep = draw_episode(suture_recipe, 0, get_task("suture_grasp_loop"))
    thread = ep.world.bodies["thread"]
    part = next(i for i in ep.sample.instances if i.parts[0].name == "thread").parts[0]
    v, _, f = thread.deform(thread)
    assert np.allclose(v, part.vertices, atol=1e-12) and np.array_equal(f, part.faces)
    h = ep.world.bodies["thread_left"]
    h.pose = h.pose.copy()
    h.pose[:3, 3] += [0.0, 0.0, 0.01]
    v2, n2, f2 = thread.deform(thread)
    assert v2.shape == v.shape and np.array_equal(f2, f) and np.allclose(np.linalg.norm(n2, axis=1), 1.0)
    i = ep.params["thread_anchors"][0]
    centre = v2[i * bm.THREAD_SIDES : (i + 1) * bm.THREAD_SIDES].mean(axis=0)
    Ti = np.linalg.inv(thread.pose)
    assert np.allclose(centre, Ti[:3, :3] @ h.pose[:3, 3] + Ti[:3, 3], atol=1e-12)


def test_gallbladder_deform_follows_the_jaw(retract_recipe):
    ep = draw_episode(retract_recipe, 0, get_task("retract_and_cut"))
    gb, fundus = ep.world.bodies["gallbladder"], ep.world.bodies["fundus"]
    part = next(i for i in ep.sample.instances if i.class_name == "gallbladder").parts[0]
    v0, _, f = gb.deform(gb)
    assert np.array_equal(v0, part.vertices) and np.array_equal(f, part.faces)
    d = np.array([-0.012, 0.004, 0.006])
    fundus.pose = fundus.pose.copy()
    fundus.pose[:3, 3] += d
    v, n, _ = gb.deform(gb)
    g = np.array(ep.params["fundus_obj_m"])
    k = int(np.argmin(np.linalg.norm(part.vertices - g, axis=1)))
    d_obj = gb.pose[:3, :3].T @ d
    assert np.allclose(v[k] - part.vertices[k], d_obj, atol=1e-15)  # exactly with the jaw
    far = np.linalg.norm(part.vertices - g, axis=1) >= bm.FALLOFF_SIGMAS * bm.SIGMA_M
    assert far.any() and np.array_equal(v[far], part.vertices[far])  # not at all
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)


def test_suture_monitor_needs_both_subtasks(suture_recipe):
    task = get_task("suture_grasp_loop")
    ep = draw_episode(suture_recipe, 1, task)
    mon = task.monitor(ep, suture_recipe.demo)
    left, right = ep.world.arm("psm1"), ep.world.arm("psm2")
    mon.update(ep.world)
    assert mon.subtasks == {"grasp": False, "loop": False} and not mon.success
    left.holding, right.holding = "thread_left", "thread_right"
    mon.update(ep.world)
    assert mon.subtasks == {"grasp": True, "loop": False} and not mon.success
    # a right tip path circling the left shaft axis twice, but without the thread: no loop
    a, u = bm.shaft_axis(left)
    right.holding = None
    mon2 = task.monitor(ep, suture_recipe.demo)
    for p in circle(a, u, 0.006, 2.0):
        mon2.winding.add(p, a, u, counts=right.holding is not None)
    assert mon2.winding.best == 0.0


def test_retract_monitor_grasp_without_retraction_fails(retract_recipe):
    task = get_task("retract_and_cut")
    ep = draw_episode(retract_recipe, 2, task)
    mon = task.monitor(ep, retract_recipe.demo)
    left = ep.world.arm("psm1")
    fundus = ep.world.bodies["fundus"]
    left.holding, fundus.attached_to = "fundus", "psm1"
    mon.update(ep.world)
    assert mon.subtasks == {"grasp": False, "dissection": False}
    d = np.array(ep.params["retract_dir"])
    fundus.pose = fundus.rest.copy()
    fundus.pose[:3, 3] += 0.99 * retract_recipe.demo.retract_m * d + np.cross(d, [0, 0, 1.0]) * 0.01
    mon.update(ep.world)
    assert not mon.subtasks["grasp"]
    fundus.pose[:3, 3] = fundus.rest[:3, 3] + 1.01 * retract_recipe.demo.retract_m * d
    mon.update(ep.world)
    assert mon.subtasks == {"grasp": True, "dissection": False} and not mon.success


SEEDS = range(5)


@pytest.mark.parametrize("seed", SEEDS)
def test_suture_expert_succeeds(suture_recipe, seed):
    res = run_episode(suture_recipe, seed)
    assert res.success and res.monitor.subtasks == {"grasp": True, "loop": True}, seed
    assert res.steps < suture_recipe.demo.max_steps


@pytest.mark.parametrize("seed", SEEDS)
def test_retract_expert_succeeds(retract_recipe, seed):
    res = run_episode(retract_recipe, seed)
    assert res.success and res.monitor.subtasks == {"grasp": True, "dissection": True}, seed
    assert res.steps < retract_recipe.demo.max_steps
    fundus = res.episode.world.bodies["fundus"]
    moved = np.dot(fundus.pose[:3, 3] - fundus.rest[:3, 3], res.episode.params["retract_dir"])
    assert moved >= retract_recipe.demo.retract_m


@pytest.mark.parametrize("path", [SUTURE, RETRACT])
def test_rendered_episode_draws_deformed_meshes(path):
    from surgical3d.demos.render import EpisodeRenderer
    from surgical3d.synth.render import StageRenderer

    recipe = load_recipe(path, overrides=["render.width=128", "render.height=96"])
    w, h = 128, 96
    res = run_episode(
        recipe, 0, renderer=lambda ep: EpisodeRenderer(StageRenderer(w, h), ep.sample, ep.world), max_steps=4
    )
    assert res.steps == 4 and len(res.trajectory.left) == 4
    assert res.trajectory.left[0].shape == (h, w, 3) and res.trajectory.left[0].std() > 0
    # moving the grasp point changes what is drawn (the deformed mesh, not the stage's)
    ep = draw_episode(recipe, 0, get_task(recipe.demo.task))
    rend = EpisodeRenderer(StageRenderer(w, h), ep.sample, ep.world)
    try:
        before = rend.render()["left"].rgb.copy()
        handle = ep.world.bodies["thread_left" if "thread_left" in ep.world.bodies else "fundus"]
        handle.pose = handle.pose.copy()
        handle.pose[:3, 3] += [0.0, 0.0, 0.012]
        after = rend.render()["left"].rgb
    finally:
        rend.close()
    assert before.shape == after.shape and not np.array_equal(before, after)
