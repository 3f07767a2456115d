"""Policy training (issue 17, ``train-policy``): the demo-frame adapter against the LeRobot
reader, the token cache, the tiny SST and ACT training runs, the exact resume (with two kill
points), the run lock, the saved run and the one-line errors of bad options."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from surgical3d.errors import CheckpointError, DatasetError, OptionError
from surgical3d.recipe import load_recipe

RECIPE = "surgical3d/recipes/demo_peg_pickup.toml"
# 128x96 per eye (the tiny SST's input) and a quicker expert: episodes of 33-38 frames.
FAST = [
    "render.width=128",
    "render.height=96",
    "demo.hold_s=0.5",
    "demo.speed_m_s={uniform=[0.02,0.028]}",
    "demo.angular_speed_deg_s={uniform=[60.0,100.0]}",
    "demo.jaw_speed_deg_s={uniform=[160.0,240.0]}",
]


def _demos(tmp_path_factory, episodes: int):
    from helpers import ROOT

    from surgical3d.demos.pipeline import generate_demos

    out = tmp_path_factory.mktemp(f"demos{episodes}") / "peg"
    generate_demos(load_recipe(ROOT / RECIPE, FAST), out, episodes=episodes)
    return out


@pytest.fixture(scope="session")
def demos(tmp_path_factory):
    """Two peg pick-up episodes at 128x96 (the one dataset of this file's fast tests)."""
    return _demos(tmp_path_factory, 2)


def _cfg(demos, out, **kw):
    from surgical3d.policy.train import PolicyTrainConfig

    base = {"steps": 20, "batch_size": 8, "lr": 3e-3, "num_threads": 1, "log_every": 1, "save_every": 5}
    return PolicyTrainConfig(data=str(demos), out=str(out), **{**base, **kw})


def _weights(run):
    from safetensors.torch import load_file

    return load_file(str(run / "model.safetensors"))


def _same_weights(a, b) -> bool:
    import torch

    wa, wb = _weights(a), _weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def _rows(run):
    lines = (run / "metrics.csv").read_text().splitlines()
    return lines[0].split(","), [line.split(",") for line in lines[1:]]


# --------------------------------------------------------------------------------------------
# DemoFrames


def test_demo_frames_match_the_readers_columns_chunks_and_padding(demos):
    import cv2

    from surgical3d.dataset.lerobot import LeRobotReader
    from surgical3d.policy.data import DemoFrames

    reader = LeRobotReader(demos)
    k = 20
    frames = DemoFrames(demos, k)
    assert len(frames) == reader.num_frames and (frames.action_dim, frames.state_dim) == (7, 10)
    assert frames.image_size == (96, 128)
    for ep in reader.episodes:
        first, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        for g in range(first, stop):
            item = frames[g]
            raw = reader.frame(g)
            action, is_pad = reader.chunk(g, "action", k=k)
            assert np.array_equal(item["action"].numpy(), action)
            assert np.array_equal(item["action_is_pad"].numpy(), is_pad)
            # LeRobot's rule: padded exactly past the episode end, repeating the last action.
            assert int(item["action_is_pad"].sum()) == max(0, g + k - stop)
            assert np.array_equal(item["observation.state"].numpy(), raw["observation.state"])
            assert int(item["index"]) == g == int(raw["index"][0])
        last = frames[stop - 1]
        assert last["action_is_pad"].tolist() == [False] + [True] * (k - 1)
        assert np.array_equal(
            last["action"].numpy(), np.repeat(reader.episode(ep["episode_index"])["action"][-1:], k, 0)
        )
    g = 5
    raw = reader.frame(g)
    item = frames[g]
    for key in ("observation.images.left", "observation.images.right"):
        assert item[key].shape == (3, 96, 128) and item[key].dtype.is_floating_point
        assert np.array_equal(item[key].numpy(), raw[key].transpose(2, 0, 1).astype(np.float32) / 255)
    small = DemoFrames(demos, 3, image_size=(48, 64))[g]
    want = cv2.resize(raw["observation.images.left"], (64, 48), interpolation=cv2.INTER_AREA)
    assert np.array_equal(small["observation.images.left"].numpy(), want.transpose(2, 0, 1).astype(np.float32) / 255)
    doc = json.loads((demos / "meta" / "stats.json").read_text())
    stats = frames.stats()
    assert np.array_equal(stats["action"]["std"], np.asarray(doc["action"]["std"]))
    assert stats["observation.state"]["mean"].shape == (10,)
    batch = frames.batch([0, g], images=False)
    assert set(batch) == {"observation.state", "action", "action_is_pad", "index"}
    assert batch["action"].shape == (2, k, 7)


# --------------------------------------------------------------------------------------------
# Token cache


def test_token_cache_gives_the_loss_of_recomputing_and_reloads_by_fingerprint(demos, tmp_path):
    import torch

    from surgical3d.policy.checkpoint import build_policy
    from surgical3d.policy.config import policy_preset
    from surgical3d.policy.data import DemoFrames, TokenCache

    torch.manual_seed(0)
    cfg = policy_preset("tiny")
    frames = DemoFrames(demos, cfg.chunk_size, cfg.image_size)
    stats = frames.stats()
    policy = build_policy("sst", cfg, frames.action_dim, frames.state_dim, stats)
    cache = TokenCache.compute(policy, frames, batch_size=16)
    assert len(cache) == len(frames)
    idx = np.array([len(frames) - 1, 0, 17, 3])
    batch = frames.batch(idx)
    with torch.no_grad():
        recomputed, _ = policy(batch)
        cached, _ = policy(frames.batch(idx, images=False), tokens=cache.get(idx))
    assert abs(float(recomputed) - float(cached)) <= 1e-6
    path = cache.save(tmp_path / "tokens.pt")
    again = TokenCache.load(path, cache.fingerprint)
    assert again is not None and all(torch.equal(a, b) for a, b in zip(again.left, cache.left, strict=True))
    assert TokenCache.load(path, "another fingerprint") is None
    assert TokenCache.load(tmp_path / "missing.pt", cache.fingerprint) is None


# --------------------------------------------------------------------------------------------
# Training runs


def test_save_policy_keeps_the_geometry_aliases_and_round_trips(demos, tmp_path):
    import torch

    from surgical3d.policy.checkpoint import build_policy, load_policy, save_policy
    from surgical3d.policy.config import policy_preset
    from surgical3d.policy.data import DemoFrames

    cfg = policy_preset("tiny")
    frames = DemoFrames(demos, cfg.chunk_size, cfg.image_size)
    policy = build_policy("sst", cfg, 7, 10, frames.stats())
    save_policy(tmp_path / "run", policy, "sst", cfg, 7, 10, frames.stats(), image_size=[96, 128])
    loaded = load_policy(tmp_path / "run").policy.state_dict()
    assert all(torch.equal(v, loaded[k]) for k, v in policy.state_dict().items())


def test_tiny_sst_trains_the_loss_falls_and_the_run_loads(demos, tmp_path):
    import torch

    from surgical3d.policy.checkpoint import load_policy
    from surgical3d.policy.data import DemoFrames
    from surgical3d.policy.train import train_policy

    out = tmp_path / "sst"
    calls = []
    res = train_policy(_cfg(demos, out, steps=40, batch_size=16, save_every=100), lambda n, t: calls.append((n, t)))
    losses = res["losses"]
    assert len(losses) == 40 and res["step"] == 40 and res["resumed_from"] == 0
    assert np.mean(losses[-5:]) < 0.5 * losses[0]
    assert calls == [(1, 40)] * 40
    header, rows = _rows(out)
    assert header == ["step", "loss", "lr", "seconds", "mse", "l1"]
    assert [int(r[0]) for r in rows] == list(range(1, 41))
    assert float(rows[0][1]) == pytest.approx(losses[0]) and float(rows[0][4]) == pytest.approx(losses[0])
    assert float(rows[0][2]) == pytest.approx(3e-3 / 10)  # the first warm-up step
    doc = json.loads((out / "config.json").read_text())
    assert (doc["type"], doc["trained_steps"], doc["image_size"], doc["chunk_size"]) == ("sst", 40, [96, 128], 20)
    assert doc["data"] == str(demos)
    assert {p.name for p in out.iterdir()} >= {"model.safetensors", "train_state.pt", "tokens.pt", "train_options.json"}
    loaded = load_policy(out)
    frames = DemoFrames(demos, loaded.chunk_size, loaded.image_size)
    with torch.no_grad():
        chunk = loaded.policy.predict_chunk(frames.batch([0, 1]))
    assert chunk.shape == (2, 20, 7) and torch.isfinite(chunk).all()


def test_a_resumed_run_ends_with_the_weights_of_an_uninterrupted_one(demos, tmp_path, monkeypatch):
    """12 steps, checkpoints every 4: 6 + 6 with a restart; a kill after the step-10 metrics row
    (checkpoint at 8); a kill between model.safetensors and train_state.pt of step 8."""
    from surgical3d.policy import train
    from surgical3d.policy.train import train_policy

    def cfg(out):
        return _cfg(demos, out, steps=12, save_every=4)

    whole = tmp_path / "whole"
    train_policy(cfg(whole))

    split = tmp_path / "split"
    first = train_policy(cfg(split), stop_at=6)
    assert first["step"] == 6 and json.loads((split / "config.json").read_text())["trained_steps"] == 6
    second = train_policy(cfg(split))
    assert (second["resumed_from"], second["step"], len(second["losses"])) == (6, 12, 6)
    assert _same_weights(whole, split)
    # Every column but lr's float formatting and the wall-clock seconds is identical.
    assert [r[:2] + r[4:] for r in _rows(whole)[1]] == [r[:2] + r[4:] for r in _rows(split)[1]]

    killed = tmp_path / "killed"
    done = []

    def kill_at_10(n, total):
        done.append(n)
        if sum(done) == 10:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_policy(cfg(killed), kill_at_10)
    assert [int(r[0]) for r in _rows(killed)[1]][-1] == 10  # rows past the step-8 checkpoint
    assert train_policy(cfg(killed))["resumed_from"] == 8
    assert _same_weights(whole, killed)
    assert [r[:2] for r in _rows(whole)[1]] == [r[:2] for r in _rows(killed)[1]]

    torn = tmp_path / "torn"
    write_state = train._write_state

    def die_at_8(path, state):
        if state["step"] == 8:
            raise KeyboardInterrupt
        write_state(path, state)

    monkeypatch.setattr(train, "_write_state", die_at_8)
    with pytest.raises(KeyboardInterrupt):
        train_policy(cfg(torn))
    monkeypatch.setattr(train, "_write_state", write_state)
    assert json.loads((torn / "config.json").read_text())["trained_steps"] == 8  # ahead of train_state.pt
    assert train_policy(cfg(torn))["resumed_from"] == 4
    assert _same_weights(whole, torn)


def test_tiny_act_trains_a_few_epochs_at_the_datasets_size(demos, tmp_path):
    from surgical3d.policy.checkpoint import load_policy
    from surgical3d.policy.train import train_policy

    out = tmp_path / "act"
    res = train_policy(_cfg(demos, out, policy="act", preset="tiny", chunk_size=10, epochs=1, batch_size=16))
    from surgical3d.dataset.lerobot import LeRobotReader

    assert res["steps"] == LeRobotReader(demos).num_frames // 16  # epochs=1: frames // batch_size
    assert res["step"] == res["steps"] and all(np.isfinite(res["losses"]))
    assert _rows(out)[0] == ["step", "loss", "lr", "seconds", "l1", "kld"]
    loaded = load_policy(out)
    assert (loaded.kind, loaded.image_size, loaded.chunk_size) == ("act", (96, 128), 10)
    assert loaded.config.n_action_steps == 10 and not (out / "tokens.pt").exists()


def test_geometry_init_puts_the_checkpoints_frozen_geometry_in_the_run(demos, tmp_path):
    import torch

    from surgical3d.model import build, save_checkpoint
    from surgical3d.policy.train import train_policy

    torch.manual_seed(123)
    geo = build("tiny")
    save_checkpoint(geo, tmp_path / "geo.pth")
    out = tmp_path / "tos"
    train_policy(_cfg(demos, out, steps=2, geometry_init=str(tmp_path / "geo.pth")))
    saved = _weights(out)
    assert all(torch.equal(saved[f"geometry.{k}"], v) for k, v in geo.state_dict().items())


def test_a_locked_run_and_a_run_of_other_options_are_refused(demos, tmp_path):
    from surgical3d.dataset.layout import LOCK_FILE, DirLock
    from surgical3d.policy.train import train_policy

    out = tmp_path / "run"
    train_policy(_cfg(demos, out, steps=2))
    with pytest.raises(DatasetError) as err:
        train_policy(_cfg(demos, out, steps=3, lr=1e-3))
    assert str(err.value) == (
        f"{out / 'train_options.json'}: holds a run with other options (steps 2 -> 3, lr 0.003 -> 0.001);"
        " use --reset to start again or another --out"
    )
    assert train_policy(_cfg(demos, out, steps=3, reset=True))["resumed_from"] == 0
    with DirLock(out / LOCK_FILE), pytest.raises(DatasetError) as err:
        train_policy(_cfg(demos, out, steps=3))
    assert str(err.value).endswith("still locked after 0 s (timeout)")
    (out / "train_state.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError) as err:
        train_policy(_cfg(demos, out, steps=3))
    assert str(err.value) == (
        f"{out / 'train_state.pt'}: cannot resume from it: not a readable torch file (UnpicklingError);"
        " use --reset to start again"
    )


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"data": ""}, "--data = '': a directory is needed"),
        ({"policy": "diffusion"}, "--policy = 'diffusion': unknown policy (known: sst, act)"),
        ({"preset": "lerobot"}, "--preset = 'lerobot': unknown sst preset (known: sst-paper, tiny)"),
        ({"policy": "act", "preset": "sst-paper"}, "--preset = 'sst-paper': unknown act preset (known: lerobot, tiny)"),
        ({"policy": "act", "connector": "msfc"}, "--connector = 'msfc': only for --policy sst"),
        ({"policy": "act", "geometry_init": "g.pth"}, "--geometry-init = 'g.pth': only for --policy sst"),
        ({"connector": "mlp"}, "--connector = 'mlp': unknown connector (known: lfc, msc, msfc)"),
        ({"steps": 0}, "--steps = 0: must be >= 1"),
        ({"batch_size": 0}, "--batch-size = 0: must be >= 1"),
        ({"chunk_size": -1}, "--chunk-size = -1: must be >= 0"),
        ({"epochs": -2}, "--epochs = -2: must be >= 0"),
        ({"lr": 0.0}, "--lr = 0.0: must be a finite number > 0"),
        ({"lr": float("nan")}, "--lr = nan: must be a finite number > 0"),
        ({"weight_decay": -1.0}, "--weight-decay = -1.0: must be a finite number >= 0"),
        ({"grad_clip_norm": float("inf")}, "--grad-clip-norm = inf: must be a finite number >= 0"),
        ({"device": "tpu"}, "--device = 'tpu': must be one of auto, cpu, cuda"),
        ({"save_every": 0}, "--save-every = 0: must be >= 1"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, overrides, message):
    from surgical3d.policy.train import PolicyTrainConfig, train_policy

    cfg = PolicyTrainConfig(**{"data": str(tmp_path / "none"), "out": str(tmp_path / "run"), **overrides})
    with pytest.raises(OptionError) as err:
        train_policy(cfg)
    assert str(err.value) == message
    assert not (tmp_path / "run").exists()


def test_bad_inputs_name_the_file(demos, tmp_path):
    from surgical3d.model import build, save_checkpoint
    from surgical3d.policy.train import train_policy

    (tmp_path / "file").write_text("")
    with pytest.raises(OptionError) as err:
        train_policy(_cfg(demos, tmp_path / "file"))
    assert str(err.value) == f"--out = '{tmp_path / 'file'}': exists and is not a directory"
    with pytest.raises(DatasetError) as err:
        train_policy(_cfg(tmp_path, tmp_path / "run"))
    assert str(err.value).startswith(f"{tmp_path / 'meta' / 'info.json'}: not a LeRobot v3.0 dataset")
    save_checkpoint(build("tiny", dec_depth=2), tmp_path / "other.pth")
    with pytest.raises(OptionError) as err:
        train_policy(_cfg(demos, tmp_path / "run", geometry_init=str(tmp_path / "other.pth")))
    assert str(err.value) == (
        f"--geometry-init = '{tmp_path / 'other.pth'}': its architecture is not the geometry preset 'tiny'"
        " of --preset tiny"
    )
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------------------------
# A8


@pytest.mark.slow
def test_a8_tiny_sst_overfits_four_episodes(tmp_path_factory):
    """POLICY.md §5.6 A8: the tiny SST on 4 episodes reaches normalised action MSE < 1e-2 (all
    frames, eval mode, non-padded chunk entries)."""
    import torch

    from surgical3d.policy.checkpoint import load_policy
    from surgical3d.policy.data import DemoFrames
    from surgical3d.policy.train import train_policy

    demos4 = _demos(tmp_path_factory, 4)
    out = tmp_path_factory.mktemp("a8") / "run"
    t0 = time.monotonic()
    res = train_policy(_cfg(demos4, out, steps=1000, batch_size=32, log_every=50, save_every=1000))
    seconds = time.monotonic() - t0
    loaded = load_policy(out)
    frames = DemoFrames(demos4, loaded.chunk_size, loaded.image_size)
    with torch.no_grad():
        _, metrics = loaded.policy(frames.batch(range(len(frames))))
    print(f"A8: {res['step']} steps, {seconds:.1f} s, {len(frames)} frames, mse {float(metrics['mse']):.4g}")
    assert float(metrics["mse"]) < 1e-2
