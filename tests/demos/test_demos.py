"""Demonstrations end to end: the peg expert solves its episodes, recorded actions replay to the
recorded poses, a kinematic offset rotates only the translations, and `surgical3d demos` writes a
LeRobot v3.0 dataset that validates, is byte-identical with 1 or 2 workers, and resumes after a
crash mid-run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from helpers import cli

from surgical3d.demos import actions as act
from surgical3d.demos import generate_demos, run_episode, validate_demos
from surgical3d.demos.control import command
from surgical3d.demos.episode import draw_episode
from surgical3d.demos.tasks import get_task
from surgical3d.errors import OptionError, RecipeError
from surgical3d.recipe import load_recipe
from surgical3d.recipe.loading import loads_recipe

SMALL = ["render.width=64", "render.height=48"]


@pytest.fixture(scope="module")
def peg():
    return load_recipe("demo_peg_pickup", SMALL)


def test_peg_expert_succeeds_on_every_seed_of_a_sample(peg):
    results = [run_episode(peg, i) for i in range(12)]
    assert [r.success for r in results] == [True] * 12
    regions = {r.episode.region for r in results}
    assert regions == {"inner", "outer"}  # both regions are drawn
    for r in results:
        ring_z = np.stack(r.trajectory.body)[:, 2, 3]
        rest = ring_z[0]
        # The monitor's rule, recomputed: the last hold_s * fps states are >= 10 mm above rest.
        need = round(peg.demo.hold_s * peg.demo.fps)
        assert np.all(ring_z[-need:] - rest >= peg.demo.success_lift_m)
        assert r.steps < peg.demo.max_steps


def test_recorded_actions_replay_to_the_recorded_poses(peg):
    """Open loop: decoding each recorded action from the recorded (measured) pose and driving a
    fresh world with it reproduces every recorded pose to 1e-9 m / rad (every action is
    realisable because only achieved poses are recorded)."""
    rec = run_episode(peg, 3).trajectory
    actions = rec.actions()
    task = get_task(peg.demo.task)
    world = draw_episode(peg, 3, task).world
    C = world_C = draw_episode(peg, 3, task).sample.cam2world_left
    assert np.allclose(world_C, C)
    arm = world.arms[0]
    for t, a in enumerate(actions):
        E_next, jaw = act.decode_action(rec.ee_cam[t], a)
        T_w = C @ E_next[0]
        world.step({arm.name: command(arm.geom, arm.q, T_w, float(jaw[0]))})
        got = arm.ee()
        want = rec.tool_world[t + 1][0]
        assert np.abs(got[:3, 3] - want[:3, 3]).max() < 1e-9
        assert np.abs(got[:3, :3] - want[:3, :3]).max() < 1e-9


def test_kinematic_offset_rotates_translations_and_keeps_rotations(peg):
    plain = run_episode(peg, 5).trajectory
    shifted_recipe = dataclasses.replace(
        peg, demo=dataclasses.replace(peg.demo, kinematic_offset_mm=5.0, kinematic_offset_deg=5.0)
    )
    from surgical3d.demos import kinematic_offset

    B = kinematic_offset(shifted_recipe, 5)
    assert abs(np.linalg.norm(B[:3, 3]) - 0.005) < 1e-12
    shifted = run_episode(shifted_recipe, 5).trajectory
    a0, a1 = plain.actions(), shifted.actions()
    assert a0.shape == a1.shape
    assert np.abs(a0[:, 3:6] - a1[:, 3:6]).max() < 1e-9  # rotation deltas: unchanged
    assert np.abs(a1[:, :3] - a0[:, :3] @ B[:3, :3].T).max() < 1e-12  # translations: R_B · Δ
    assert np.array_equal(a0[:, 6], a1[:, 6])
    # ... while the absolute measured poses moved: Ê = B · E, millimetres away.
    assert np.abs(shifted.ee_cam[0][0] - B @ plain.ee_cam[0][0]).max() < 1e-12
    assert np.linalg.norm(shifted.ee_cam[0][0][:3, 3] - plain.ee_cam[0][0][:3, 3]) > 0.001


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def short_recipe():
    # 15 steps per episode: the format, determinism and resume tests need frames, not successes.
    return load_recipe("demo_peg_pickup", [*SMALL, "demo.max_steps=15"])


def test_demos_are_byte_identical_with_one_or_two_workers_and_validate(short_recipe, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    m1 = generate_demos(short_recipe, one, episodes=2, workers=1)
    generate_demos(short_recipe, two, episodes=2, workers=2)
    assert _files(one) == _files(two)
    assert validate_demos(one) == []
    assert m1["total_episodes"] == 2 and m1["total_frames"] == 30
    info = json.loads((one / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["robot_type"] == "surgical3d_psm"
    assert info["features"]["action"]["names"][:3] == ["psm1.dx", "psm1.dy", "psm1.dz"]
    # A rerun of the finished dataset changes nothing.
    before = _files(one)
    generate_demos(short_recipe, one, episodes=2, workers=1)
    assert _files(one) == before


def test_demos_resume_after_a_crash_mid_run(short_recipe, tmp_path):
    whole, crashed = tmp_path / "whole", tmp_path / "crashed"
    generate_demos(short_recipe, whole, episodes=2)

    class Crash(Exception):
        pass

    def crash(rec):
        raise Crash

    with pytest.raises(Crash):
        generate_demos(short_recipe, crashed, episodes=2, on_episode=crash)
    staged = sorted(p.name for p in (crashed / ".episodes").iterdir())
    assert staged == ["episode-000000.parquet", "episode-000000.parquet.json"]
    seen = []
    generate_demos(short_recipe, crashed, episodes=2, on_episode=lambda rec: seen.append(rec["index"]))
    assert seen == [1]  # episode 0 was not rendered again
    assert _files(crashed) == _files(whole)


def test_validate_demos_finds_a_changed_file(short_recipe, tmp_path):
    out = tmp_path / "d"
    generate_demos(short_recipe, out, episodes=1)
    stats = out / "meta" / "stats.json"
    stats.write_text(stats.read_text().replace('"count"', '"count" ', 1))
    problems = validate_demos(out)
    assert f"{stats}: sha256 differs from the manifest" in problems


def test_bad_demo_inputs(short_recipe, tmp_path):
    render_only = load_recipe("quickstart")
    with pytest.raises(
        RecipeError,
        match=r"quickstart.toml: demo = None: the recipe has no \[demo\] section \(see recipes/demo_\*.toml\)$",
    ):
        generate_demos(render_only, tmp_path / "x")
    with pytest.raises(OptionError, match="--episodes = 0: must be >= 1"):
        generate_demos(short_recipe, tmp_path / "x", episodes=0)
    text = short_recipe.text.replace('task = "peg_pickup"', 'task = "juggling"')
    bad = loads_recipe(text, "bad.toml")
    with pytest.raises(RecipeError, match=r"demo.task = 'juggling': unknown task \(known: \["):
        generate_demos(bad, tmp_path / "y")
    with pytest.raises(RecipeError, match=r"demo.fps = 0: must be in \[1, 120\]"):
        loads_recipe(short_recipe.text.replace("fps = 10", "fps = 0"), "bad.toml")
    with pytest.raises(RecipeError, match=r"demo.regions.middle = 1.0: unknown region"):
        loads_recipe(short_recipe.text.replace("inner = 2.0", "middle = 1.0"), "bad.toml")


def test_demos_cli_validate_info_preview(tmp_path):
    out = tmp_path / "peg"
    args = ["--set", "render.width=64", "--set", "render.height=48", "--set", "demo.max_steps=12"]
    res = cli("demos", "--recipe", "demo_peg_pickup", "--episodes", "2", "--out", str(out), *args, "--quiet")
    assert res.returncode == 0, res.stderr
    assert "2 episodes, 24 frames; expert success 0/2" in res.stderr
    res = cli("validate", str(out))
    assert res.returncode == 0 and res.stdout.strip() == f"{out}: ok", res.stdout + res.stderr
    from surgical3d.demos import demos_info, write_demo_preview

    assert demos_info(out).splitlines()[0] == f"{out}: LeRobot v3.0 demonstrations of peg_pickup"
    strip = write_demo_preview(out, tmp_path / "strip.png")
    import cv2

    assert cv2.imread(str(strip)).shape[0] == 2 * round(48 * 192 / 64)  # one 192-wide row per episode
    res = cli("demos", "--recipe", "quickstart", "--out", str(tmp_path / "q"))
    assert res.returncode == 2
    assert res.stderr.strip().endswith(
        "quickstart.toml: demo = None: the recipe has no [demo] section (see recipes/demo_*.toml)"
    )
    assert len(res.stderr.strip().splitlines()) == 1


def test_also_shards_writes_every_frame_as_a_valid_shard_dataset(short_recipe, tmp_path):
    from surgical3d.data import StereoPairs
    from surgical3d.dataset import validate_dataset

    out = tmp_path / "d"
    m = generate_demos(short_recipe, out, episodes=1, also_shards=True)
    assert validate_dataset(out / "shards") == []  # schema, checksums and the stereo geometry of the rows
    pairs = StereoPairs(out / "shards")
    assert len(pairs) == m["total_frames"] == 15
    assert validate_demos(out) == []


def test_look_at_puts_the_cameras_target_on_the_named_organ():
    from surgical3d.synth import coverage
    from surgical3d.synth.sampling import draw_sample

    recipe = load_recipe("demo_retract_and_cut", SMALL)
    assert recipe.demo.look_at == "gallbladder"
    for index in (0, 1):
        sample = draw_sample(recipe, index, look_at="gallbladder")
        target = np.array(sample.params["camera"]["target_m"])
        gb = next(i for i in sample.instances if i.class_name == "gallbladder")
        assert np.linalg.norm(coverage.world_vertices(gb) - target, axis=1).min() < 1e-9
    with pytest.raises(RecipeError, match=r"demo.look_at = 'spleen': no tissue asset of that name in the scene"):
        draw_sample(recipe, 0, look_at="spleen")
