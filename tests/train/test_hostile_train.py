"""finetune against bad input, changed options and kill -9: refused runs give one line and exit 2
and leave RUN as it was; a run killed at any write stage resumes to the uninterrupted result."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import ROOT, cli

from surgical3d.train.trainer import CHECKPOINT, METRICS, FinetuneConfig

#: The run every test starts from: 2 steps, a checkpoint after each.
SHORT = ("--steps", "2", "--batch-size", "2", "--eval-every", "2", "--checkpoint-every", "1", "--eval-batches", "1")


def _files(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def done_run(quickstart, tmp_path_factory) -> Path:
    """A finished short run of the quickstart dataset, made by the CLI."""
    run = tmp_path_factory.mktemp("hostile") / "run"
    res = cli("-q", "finetune", "--data", str(quickstart), "--out", str(run), *SHORT)
    assert res.returncode == 0, res.stderr
    return run


@pytest.fixture
def run(done_run, tmp_path) -> Path:
    """A copy of the finished run that a test may damage."""
    return Path(shutil.copytree(done_run, tmp_path / "run"))


def _refused(run: Path, args: list[str], expected: str) -> None:
    """The command exits 2 with exactly ``error: expected`` and leaves every file of RUN as it was."""
    before = _files(run)
    res = cli("-q", "finetune", "--out", str(run), *args)
    assert (res.returncode, res.stderr.strip()) == (2, f"error: {expected}"), res.stderr
    assert _files(run) == before


def test_missing_data_directory(run, tmp_path):
    _refused(
        run, ["--data", str(tmp_path / "none"), *SHORT], f"{tmp_path / 'none'}: no such dataset directory or shard file"
    )


def test_dataset_without_a_train_split(run, quickstart, tmp_path):
    only_val = tmp_path / "only_val"
    only_val.mkdir()
    for shard in (quickstart / "data").glob("val-*.parquet"):
        shutil.copy(shard, only_val / shard.name)
    _refused(run, ["--data", str(only_val), *SHORT], f"{only_val}: no train shards")


def test_empty_init_checkpoint(run, quickstart, tmp_path):
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    _refused(
        run,
        ["--data", str(quickstart), "--init", str(empty), *SHORT],
        f"{empty}: empty file (0 bytes), not a checkpoint",
    )


def test_weight_count_and_sign(run, quickstart):
    data = ["--data", str(quickstart), "--data", str(quickstart)]
    _refused(run, [*data, "--weight", "1", *SHORT], "--weight = [1.0]: give one weight per --data (2)")
    _refused(
        run,
        [*data, "--weight", "1", "--weight", "-0.5", *SHORT],
        "--weight = [1.0, -0.5]: every weight must be a finite number > 0",
    )


def test_options_file_with_bad_toml_or_an_unknown_key(run, quickstart, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("steps = [\n")
    _refused(
        run,
        ["--options", str(bad), "--data", str(quickstart)],
        f"{bad}: <toml> = 'Invalid value (at end of document)': not valid TOML",
    )
    bad.write_text("stepz = 3\n")
    known = sorted(f.name for f in dataclasses.fields(FinetuneConfig))
    _refused(run, ["--options", str(bad), "--data", str(quickstart)], f"{bad}: stepz = 3: unknown key (known: {known})")


def test_resolution_that_is_not_w_x_h(run, quickstart):
    _refused(
        run,
        ["--data", str(quickstart), *SHORT, "--resolution", "64by48"],
        "--resolution = '64by48': expected WxH, e.g. 512x384",
    )


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_cuda(run, quickstart):
    _refused(
        run,
        ["--data", str(quickstart), *SHORT, "--device", "cuda"],
        "--device = 'cuda': CUDA is not available on this machine",
    )


def test_damaged_run_config(run, quickstart):
    (run / "config.json").write_text('{"steps": 2')
    _refused(
        run,
        ["--data", str(quickstart), *SHORT],
        f"{run / 'config.json'}: not a readable run configuration "
        "(Expecting ',' delimiter: line 1 column 12 (char 11)); use --reset to start again or another --out",
    )


def test_damaged_or_foreign_resume_checkpoint(run, quickstart):
    ckpt = run / CHECKPOINT
    ckpt.write_bytes(b"not a checkpoint")
    _refused(
        run,
        ["--data", str(quickstart), *SHORT],
        f"{ckpt}: cannot resume from it: not a readable torch checkpoint (UnpicklingError); use --reset to start again",
    )
    from surgical3d.model import build, save_checkpoint

    save_checkpoint(build("tiny"), ckpt)  # weights, but no optimizer or data position
    _refused(
        run,
        ["--data", str(quickstart), *SHORT],
        f"{ckpt}: holds no training state (no optimizer, step, data, torch_rng); use --reset to start again or another --out",
    )


def test_changed_options_are_refused_and_reset_starts_over(run, quickstart):
    _refused(
        run,
        ["--data", str(quickstart), *SHORT, "--steps", "3", "--lr", "0.001"],
        f"{run / 'config.json'}: holds a run with other options (steps 2 -> 3, lr 0.0001 -> 0.001); "
        "use --reset to start again or another --out",
    )
    _refused(
        run,
        ["--data", str(quickstart), "--data", str(quickstart), *SHORT],
        f'{run / "config.json"}: holds a run with other options (data ["{quickstart}"] -> ["{quickstart}", '
        f'"{quickstart}"]); use --reset to start again or another --out',
    )
    # What does not change the computation may change: the same run, resumed, is complete.
    before = _files(run)
    res = cli("-q", "finetune", "--out", str(run), "--data", str(quickstart), *SHORT, "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert _files(run)[METRICS] == before[METRICS] and _files(run)[CHECKPOINT] == before[CHECKPOINT]
    # --reset: a new run of 1 step with the new options; its metrics start over.
    res = cli("-q", "finetune", "--out", str(run), "--data", str(quickstart), *SHORT, "--steps", "1", "--reset")
    assert res.returncode == 0, res.stderr
    saved = json.loads((run / "config.json").read_text())
    assert saved["steps"] == 1 and "reset" not in saved
    rows = (run / METRICS).read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["step", "0", "1"]
    assert rows[:2] == before[METRICS].decode().splitlines()[:2]  # the same start: seed 0, step 0
    state = torch.load(run / CHECKPOINT, map_location="cpu", weights_only=False)
    assert state["step"] == 1


# --------------------------------------------------------------------------------------------
# kill -9 at every write stage

#: Runs finetune with the stages of one named write stopped at STEP: the process prints HOLD and
#: waits there to be killed. Stage 'none' runs to the end. The writes themselves are real.
DRIVER = r"""
import csv, io, json, sys, time
import torch
torch.set_num_threads(1)
from surgical3d.train import family, trainer

cfg = trainer.FinetuneConfig(**json.loads(sys.argv[1]))
stage, at = sys.argv[2], int(sys.argv[3])

def hold():
    print("HOLD", flush=True)
    time.sleep(600)

real_save, real_append, real_torch_save = family.save_checkpoint, trainer.MetricsLog.append, torch.save

def half_torch_save(obj, f, *args, **kwargs):  # the temporary gets half its bytes, then the kill
    buf = io.BytesIO()
    real_torch_save(obj, buf, *args, **kwargs)
    with open(f, "wb") as fh:
        fh.write(buf.getvalue()[: len(buf.getvalue()) // 2])
    hold()

def save(model, path, *args, extra=None, **kwargs):
    here = extra["step"] == at
    if here and stage == "before-checkpoint":
        hold()
    if here and stage == "during-checkpoint":
        torch.save = half_torch_save
    real_save(model, path, *args, extra=extra, **kwargs)
    if here and stage == "after-checkpoint":
        hold()

def append(self, row):
    here = row["step"] == at
    if here and stage == "during-metrics":
        buf = io.StringIO()
        csv.DictWriter(buf, fieldnames=trainer.METRIC_FIELDS).writerow(row)
        self.file.write(buf.getvalue()[:7])
        self.file.flush()
        hold()
    real_append(self, row)
    if here and stage == "after-metrics":
        hold()

family.save_checkpoint, trainer.MetricsLog.append = save, append
trainer.finetune(cfg, show_progress=False)
"""


def _drive(cfg: dict, stage: str, at: int, script: Path) -> int:
    proc = subprocess.Popen(
        [sys.executable, str(script), json.dumps(cfg), stage, str(at)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    if stage != "none":
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line == "HOLD\n", proc.stderr.read() if proc.stderr else line
        os.kill(proc.pid, signal.SIGKILL)  # from outside, at the point the child stopped at
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == (-signal.SIGKILL if stage != "none" else 0), err
    return proc.returncode


def _cfg(quickstart: Path, out: Path) -> dict:
    return {
        "data": [str(quickstart)],
        "out": str(out),
        "steps": 4,
        "batch_size": 2,
        "checkpoint_every": 2,
        "eval_every": 2,
        "eval_batches": 1,
        "warmup_steps": 2,
    }


@pytest.fixture(scope="module")
def reference(quickstart, tmp_path_factory) -> tuple[Path, Path]:
    here = tmp_path_factory.mktemp("kill")
    script = here / "driver.py"
    script.write_text(DRIVER)
    _drive(_cfg(quickstart, here / "ref"), "none", 0, script)
    return here / "ref", script


@pytest.mark.parametrize(
    ("stage", "at"),
    [
        ("during-metrics", 0),  # the first row, before any checkpoint: the rerun starts over
        ("after-metrics", 3),  # row 3 written, the checkpoint is step 2's
        ("before-checkpoint", 4),  # rows 3 and 4 written, checkpoint 4 not begun
        ("during-checkpoint", 4),  # half of checkpoint 4's temporary written
        ("after-checkpoint", 2),  # checkpoint 2 in place, the next step not begun
    ],
)
def test_kill_at_a_write_stage_then_rerun_gives_the_uninterrupted_result(quickstart, reference, tmp_path, stage, at):
    ref, script = reference
    run = tmp_path / "run"
    cfg = _cfg(quickstart, run)
    _drive(cfg, stage, at, script)
    if stage == "during-checkpoint":
        assert list(run.glob(f"{CHECKPOINT}.*.tmp"))  # the half-written temporary is there
        assert torch.load(run / CHECKPOINT, map_location="cpu", weights_only=False)["step"] == 2
    _drive(cfg, "none", 0, script)
    assert (run / METRICS).read_bytes() == (ref / METRICS).read_bytes()
    got = torch.load(run / CHECKPOINT, map_location="cpu", weights_only=False)
    want = torch.load(ref / CHECKPOINT, map_location="cpu", weights_only=False)
    assert got["step"] == want["step"] == 4 and got["data"] == want["data"]
    assert got["model"].keys() == want["model"].keys()
    assert all(torch.equal(got["model"][k], want["model"][k]) for k in want["model"])
    g, w = got["optimizer"]["state"], want["optimizer"]["state"]
    assert g.keys() == w.keys() and all(torch.equal(g[i]["exp_avg"], w[i]["exp_avg"]) for i in w)
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in ref.iterdir())  # no temporary, no lock
