"""Closed-loop policy evaluation (issue 17, ``eval-policy``): the expert row, Wilson intervals,
the replay of a recorded dataset, an untrained SST run closed loop, the ensembling options, the
kinematic offset and the one-line errors of bad inputs."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from surgical3d.errors import OptionError
from surgical3d.policy.evaluate import eval_policy, summary_text, wilson_interval
from surgical3d.recipe import load_recipe

RECIPE = "surgical3d/recipes/demo_peg_pickup.toml"
SMALL = ["render.width=64", "render.height=48"]
# A quicker expert (about 5x fewer steps): the replay's dataset renders in a few seconds. At
# 0.05 m/s and 10 fps the ring rose exactly 5 mm a step and met the 10 mm success height to
# 1e-18 m, where the replay's float32 actions (1e-10 m short) succeed a step later; at 0.045 the
# nearest lift is 1 mm from the threshold.
FAST = [
    *SMALL,
    "demo.speed_m_s=0.045",
    "demo.angular_speed_deg_s=200.0",
    "demo.jaw_speed_deg_s=400.0",
    "demo.hold_s=0.3",
]


@pytest.fixture(scope="module")
def small():
    from helpers import ROOT

    return load_recipe(ROOT / RECIPE, SMALL)


@pytest.fixture(scope="module")
def fast():
    from helpers import ROOT

    return load_recipe(ROOT / RECIPE, FAST)


@pytest.fixture(scope="module")
def expert_row(small, tmp_path_factory):
    """The expert on episodes 0..2 of the shipped recipe at 64x48, kinematics only, with its JSON."""
    out = tmp_path_factory.mktemp("expert") / "eval" / "expert.json"
    return eval_policy("expert", small, 0, 3, render=False, out=out), out


@pytest.fixture(scope="module")
def sst_run(tmp_path_factory):
    """A tiny untrained SST policy saved as a run folder (48x64 per eye, chunks of 5)."""
    import torch

    from surgical3d.policy.checkpoint import save_policy
    from surgical3d.policy.config import PolicyConfig
    from surgical3d.policy.sst import SSTPolicy

    torch.manual_seed(0)
    cfg = PolicyConfig(image_size=(48, 64), chunk_size=5, ensemble_coeff=0.1)
    stats = {
        "action": {"mean": np.array([0, 0, 0, 0, 0, 0, 0.4]), "std": np.array([1e-3] * 3 + [0.02] * 3 + [0.2])},
        "observation.state": {"mean": np.zeros(10), "std": np.full(10, 0.1)},
    }
    policy = SSTPolicy(cfg, 7, 10, stats)
    # save_policy hands safetensors the DPT heads' two names of one tensor (scratch.layerX_rn and
    # scratch.layer_rn.i), which it refuses; until checkpoint.py clones or drops the aliases, give
    # the list its own copies (same values, so the saved run and its forward are unchanged).
    for head in (policy.geometry.downstream_head1, policy.geometry.downstream_head2):
        scratch = head.dpt.scratch
        scratch.layer_rn = torch.nn.ModuleList(copy.deepcopy(list(scratch.layer_rn)))
    run = tmp_path_factory.mktemp("sst") / "run"
    save_policy(run, policy, "sst", cfg, 7, 10, stats)
    return run


def test_expert_row_succeeds_and_the_summary_starts_with_success_k_of_n(expert_row):
    res, out = expert_row
    text = summary_text(res)
    assert text.splitlines()[0] == "success 3/3"
    assert (res["success"], res["episodes"]) == (3, 3)
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert [r["index"] for r in res["results"]] == [0, 1, 2]
    assert all(r["success"] and r["steps"] > 10 for r in res["results"])
    assert sum(v["episodes"] for v in res["by_region"].values()) == 3
    assert set(res["by_subtask"]) == {"grasp", "lift"}
    assert all(v["success"] == 3 for v in res["by_subtask"].values())
    assert res["latency_ms"] is None and res["policy"]["kind"] == "expert"
    assert res["jerk_rms_mm"] > 0
    for name, v in res["by_region"].items():
        assert f"  region {name}: {v['success']}/{v['episodes']} (Wilson 95 %:" in text
    assert "  subtask grasp: 3/3 (Wilson 95 %: 43.9–100.0 %)" in text
    assert not list(out.parent.glob("*.png"))  # no failure, no strip


def test_wilson_intervals_match_a_hand_computation(expert_row):
    # k = n: p = 1, so centre ± half-width = (1 + z²/2n ± z²/2n) / (1 + z²/n): the bounds are
    # n / (n + z²) and 1. With z = 1.959964, z² = 3.841459: 3 / 6.841459 = 0.438503.
    lo, hi = wilson_interval(3, 3)
    assert lo == pytest.approx(0.438503, abs=1e-6) and hi == 1.0
    lo, hi = wilson_interval(0, 3)  # the mirror image: z² / (n + z²) = 0.561497
    assert lo == 0.0 and hi == pytest.approx(0.561497, abs=1e-6)
    # k = 8, n = 10 (the textbook example): [0.4902, 0.9433].
    lo, hi = wilson_interval(8, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.4902, 0.9433)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    res, _ = expert_row
    assert res["wilson95"] == pytest.approx([0.438503, 1.0], abs=1e-6)


def test_replay_of_a_recorded_dataset_matches_the_expert(fast, tmp_path):
    from surgical3d.demos.pipeline import generate_demos

    data = tmp_path / "demos"
    manifest = generate_demos(fast, data, episodes=1)
    assert manifest["episodes"][0]["success"]
    expert = eval_policy("expert", fast, 0, 1, render=False)
    replay = eval_policy(f"replay:{data}", fast, 0, 1, render=False)
    assert replay["policy"]["recipe_sha256_match"] is True
    e, r = expert["results"][0], replay["results"][0]
    assert r["success"] and r["steps"] == e["steps"] == manifest["episodes"][0]["length"]
    assert r["subtasks"] == e["subtasks"]
    assert np.allclose(r["final_tool_cam_mm"], e["final_tool_cam_mm"], atol=1e-3)
    assert summary_text(replay).splitlines()[0] == "success 1/1"
    with pytest.raises(OptionError) as err:
        eval_policy(f"replay:{data}", fast, 1, 1, render=False)
    assert str(err.value) == (
        f"--episodes = 1: the replayed dataset {data} has no episode of recipe index 1 (it holds 1 episode(s))"
    )


def test_untrained_sst_runs_closed_loop(sst_run, fast, renderer_factory, tmp_path):
    import cv2

    out = tmp_path / "sst.json"
    seen = []
    res = eval_policy(
        sst_run, fast, 2, 1, max_steps=3, out=out, renderer=renderer_factory(64, 48), progress=seen.append
    )
    assert summary_text(res).splitlines()[0] == "success 0/1"
    assert res["policy"] == {
        "name": str(sst_run),
        "kind": "sst",
        "path": str(sst_run),
        "image_size": [48, 64],
        "chunk_size": 5,
    }
    assert res["execution"] == {"mode": "ensemble", "coeff": 0.1, "order": "oldest_first"}
    [rec] = res["results"]
    assert seen == [rec]
    assert rec["index"] == 2 and rec["steps"] == 3 and not rec["success"]
    assert rec["subtasks"] == {"grasp": False, "lift": False}
    assert res["latency_ms"] > 0 and res["predict_ms"] > 0 and res["predictions"] == 3  # one per step
    assert res["max_steps"] == 3
    assert json.loads(out.read_text())["results"] == json.loads(json.dumps(res["results"]))
    # The failed episode's strip: 3 left frames at 192 px, padded to 6 tiles.
    assert rec["strip"] == "sst-fail-2.png"
    strip = cv2.imread(str(tmp_path / rec["strip"]))
    assert strip.shape == (144, 6 * 192, 3)
    assert strip[:, 3 * 192 :].max() == 0 and strip[:, : 3 * 192].max() > 0


def test_untrained_act_reads_the_rendered_size_and_queues_its_chunks(fast, renderer_factory, tmp_path):
    import torch

    from surgical3d.policy.act import ACTPolicy, act_preset
    from surgical3d.policy.checkpoint import save_policy

    torch.manual_seed(0)
    cfg = act_preset("tiny", chunk_size=4, n_action_steps=3)
    stats = {
        "action": {"mean": np.zeros(7), "std": np.full(7, 1e-3)},
        "observation.state": {"mean": np.zeros(10), "std": np.full(10, 0.1)},
    }
    save_policy(tmp_path / "act", ACTPolicy(cfg, 7, 10, stats), "act", cfg, 7, 10, stats)
    res = eval_policy(tmp_path / "act", fast, 2, 1, max_steps=4, renderer=renderer_factory(64, 48))
    assert res["policy"]["kind"] == "act" and res["policy"]["image_size"] == [0, 0]  # as rendered
    assert res["execution"] == {"mode": "queue", "n_action_steps": 3}  # ACT's own, no ensembling
    assert res["results"][0]["steps"] == 4
    assert res["latency_ms"] > 0 and res["predictions"] == 2  # a chunk at steps 0 and 3


def test_ensembling_options_reach_the_actor(sst_run, fast, renderer_factory):
    rend = renderer_factory(64, 48)

    def final(**kw):
        res = eval_policy(sst_run, fast, 2, 1, max_steps=4, renderer=rend, **kw)
        return res["execution"], np.array(res["results"][0]["final_tool_cam_mm"])

    ex_default, p_default = final()
    ex_01, p_01 = final(ensemble_coeff=0.1)
    ex_001, p_001 = final(ensemble_coeff=0.01, ensemble_order="newest")
    ex_q, p_q = final(n_action_steps=2)
    assert ex_default == ex_01 == {"mode": "ensemble", "coeff": 0.1, "order": "oldest_first"}
    assert ex_001 == {"mode": "ensemble", "coeff": 0.01, "order": "newest_first"}
    assert ex_q == {"mode": "queue", "n_action_steps": 2}
    assert np.array_equal(p_default, p_01)  # the config's m is the default; reruns are exact
    assert np.abs(p_001 - p_01).max() > 1e-4
    assert np.abs(p_q - p_01).max() > 1e-4


def test_kinematic_offset_changes_the_measured_poses_but_not_the_expert(small, expert_row):
    plain, _ = expert_row
    off = eval_policy("expert", small, 0, 3, render=False, kinematic_offset_mm=5.0, kinematic_offset_deg=5.0)
    assert off["kinematic_offset"] == {"mm": 5.0, "deg": 5.0}
    assert summary_text(off).splitlines()[0] == "success 3/3"
    for a, b in zip(plain["results"], off["results"], strict=True):
        # Ê · E⁻¹ is the offset B: |t_B| = 5 mm and its rotation 5°, none without the offset.
        assert a["measured_error"] == pytest.approx({"mm": 0.0, "deg": 0.0}, abs=1e-9)
        assert b["measured_error"] == pytest.approx({"mm": 5.0, "deg": 5.0}, abs=1e-6)
        assert b["steps"] == a["steps"] and b["success"]


def test_bad_inputs_give_one_line_errors(small, sst_run, tmp_path):
    (tmp_path / "empty").mkdir()
    cases = [
        (
            ("Expert", small, 0, 3),
            {},
            "policy = 'Expert': unknown policy: give a run folder, 'expert' or 'replay:DATASET'",
        ),
        ((str(tmp_path / "nope"), small, 0, 3), {}, f"policy = '{tmp_path / 'nope'}': no such run folder"),
        (
            (str(tmp_path / "empty"), small, 0, 3),
            {},
            f"policy = '{tmp_path / 'empty'}': not a policy run folder (no config.json)",
        ),
        (("replay:", small, 0, 3), {}, "policy = 'replay:': replay needs a dataset folder: replay:DATASET"),
        (
            (f"replay:{tmp_path}/none", small, 0, 3),
            {},
            f"policy = 'replay:{tmp_path}/none': no such demonstration dataset folder '{tmp_path}/none'",
        ),
        (("expert", small, 0, 0), {}, "--episodes = 0: must be >= 1"),
        (("expert", small, -1, 3), {}, "--episodes = -1: the first episode index must be an integer >= 0"),
        (
            ("expert", small, 0, 3),
            {"region": "middle"},
            "--region = 'middle': unknown region (the recipe's: ['inner', 'outer'])",
        ),
        (
            ("expert", small, 1, 1),
            {"region": "outer"},
            "--region = 'outer': none of episodes 1..1 lies in it",
        ),
        (
            ("expert", small, 0, 3),
            {"ensemble_coeff": 0.1},
            "policy = 'expert': --ensemble-* and --n-action-steps apply to a trained policy only",
        ),
        ((sst_run, small, 0, 1), {"render": False}, "--no-render = True: a trained policy needs the rendered images"),
        ((sst_run, small, 0, 1), {"n_action_steps": 6}, "--n-action-steps = 6: must be in [1, 5] (the chunk size)"),
        (
            (sst_run, small, 0, 1),
            {"n_action_steps": 2, "ensemble_coeff": 0.1},
            "--n-action-steps = 2: turns ensembling off: do not combine it with --ensemble-*",
        ),
        (
            (sst_run, small, 0, 1),
            {"ensemble_order": "middle"},
            "--ensemble-order = 'middle': must be oldest or newest (oldest_first, newest_first)",
        ),
        ((sst_run, small, 0, 1), {"ensemble_coeff": math.nan}, "--ensemble-coeff = nan: must be a finite number"),
        (
            ("expert", small, 0, 3),
            {"kinematic_offset_mm": -1.0},
            "--kinematic-offset = -1.0: the mm part must be a finite number >= 0",
        ),
        (("expert", small, 0, 3), {"max_steps": 0}, "--max-steps = 0: must be >= 1"),
    ]
    for args, kw, message in cases:
        with pytest.raises(OptionError) as err:
            eval_policy(*args, **{"render": args[0] == sst_run, **kw})
        assert str(err.value) == message
        assert "\n" not in str(err.value)
