"""The paper's loop as the README's three commands, end to end at toy size: VGGT's heads trained
on synthetic pairs with the aggregator frozen, that checkpoint labelling a recording in a real
layout, then the MASt3R-style model on synthetic + pseudo with weights; every output checks out."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
from helpers import cli
from test_pseudolabel_helpers import noise_pairs, rectified_yaml, write_recording

from surgical3d.dataset import validate_dataset
from surgical3d.model import VGGT, GeometryTransformer, load_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TOY = ("--steps", "2", "--batch-size", "2", "--eval-every", "2", "--checkpoint-every", "2", "--eval-batches", "1")


def _finite_metrics(run) -> list[dict]:
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["0", "1", "2"]
    assert all(math.isfinite(float(v)) for r in rows for k, v in r.items() if v and k != "step")
    return rows


def test_the_papers_loop_runs_end_to_end(quickstart, tmp_path):
    # 1. VGGT heads on the synthetic pairs: the shipped config, with flags over its values.
    vggt_run = tmp_path / "runs" / "vggt"
    res = cli(
        "-q", "finetune", "--config", "vggt_heads_cpu", "--data", str(quickstart), "--out", str(vggt_run),
        "--resolution", "56x42", *TOY,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    saved = json.loads((vggt_run / "config.json").read_text())
    assert (saved["preset"], saved["freeze"], saved["lr"]) == ("vggt-tiny", "aggregator", 1e-3)  # from the file
    assert (saved["steps"], saved["resolution"]) == (2, [56, 42])  # from the flags
    _finite_metrics(vggt_run)
    ckpt = vggt_run / "checkpoint-last.pth"
    assert isinstance(load_checkpoint(ckpt).model, VGGT)

    # 2. That checkpoint labels a recording (left/ right/ PNG pairs and a rectified calibration).
    pairs = noise_pairs(3)
    write_recording(tmp_path / "real" / "rec", pairs, "pairs")
    rectified_yaml(tmp_path / "real" / "rec" / "calibration.yaml", pairs[0].K)
    pseudo = tmp_path / "data" / "pseudo"
    res = cli(
        "-q", "pseudolabel", str(tmp_path / "real"), "--labeler", "vggt", "--checkpoint", str(ckpt),
        "--out", str(pseudo), "--set", "labeler_options.max_size=56", "--device", "cpu",
        "--min-confidence", "0", "--min-valid-fraction", "0", "--max-duplicate-diff", "0", "--max-depth-m", "0.6",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert validate_dataset(pseudo) == []  # what `surgical3d validate` runs
    manifest = json.loads((pseudo / "surgical3d.json").read_text())
    assert manifest["source"] == "pseudo" and manifest["num_rows"] == 3
    assert 'labeler = "vggt"' in manifest["recipe"]

    # 3. The MASt3R-style model on synthetic + pseudo, weighted; held out on the synthetic val split.
    mix_run = tmp_path / "runs" / "mix"
    res = cli(
        "-q", "finetune", "--preset", "tiny", "--data", str(quickstart), "--data", str(pseudo),
        "--weight", "1", "--weight", "0.5", "--out", str(mix_run), *TOY,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    saved = json.loads((mix_run / "config.json").read_text())
    assert saved["data"] == [str(quickstart), str(pseudo)] and saved["weights"] == [1.0, 0.5]
    _finite_metrics(mix_run)
    loaded = load_checkpoint(mix_run / "checkpoint-last.pth")
    assert isinstance(loaded.model, GeometryTransformer) and not loaded.missing_keys
    assert torch.load(mix_run / "checkpoint-last.pth", weights_only=False)["step"] == 2
    assert validate_dataset(quickstart) == []
