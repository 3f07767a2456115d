"""The shipped CPU finetuning recipe: it loads as FinetuneConfig, runs and improves at toy size,
and its augmented runs resume exactly."""

from __future__ import annotations

from pathlib import Path

import pytest

from surgical3d.recipe import load_config
from surgical3d.train import FinetuneConfig
from surgical3d.train.trainer import finetune

RECIPE = Path(__file__).resolve().parents[2] / "surgical3d" / "recipes" / "finetune" / "tiny_cpu.toml"
#: Toy size: the recipe's model, loss, schedule shape and augmentations, a few seconds of steps.
TOY = [
    "resolution=[64, 48]",
    "batch_size=4",
    "num_workers=0",
    "threads=0",
    "eval_every=1000",
    "checkpoint_every=1000",
    "eval_batches=1",
]


def _recipe(data: Path, out: Path, *sets: str) -> FinetuneConfig:
    return load_config(FinetuneConfig, RECIPE, [*TOY, *sets], {"data": [str(data)], "out": str(out)})


def test_the_recipe_is_valid_and_uses_what_it_was_tuned_with():
    cfg = load_config(FinetuneConfig, RECIPE, [], {"data": ["d"], "out": "o"})
    cfg.validate()
    assert cfg.norm_mode == "avg_dis"  # scale-invariant: the recipe trains shape, not metric scale
    assert cfg.augment_options().enabled


@pytest.mark.slow
def test_the_recipe_at_toy_size_runs_and_improves(quickstart, tmp_path):
    res = finetune(_recipe(quickstart, tmp_path / "run", "steps=20", "warmup_steps=3"), show_progress=False)
    before, after = res["before"], res["after"]
    assert after["eval_loss"] < before["eval_loss"]
    assert (tmp_path / "run" / "checkpoint-last.pth").is_file()


def test_an_augmented_run_resumes_on_the_same_losses(quickstart, tmp_path):
    cfg = _recipe(quickstart, tmp_path / "full", "steps=4", "warmup_steps=1")
    full = finetune(cfg, show_progress=False)["train_losses"]
    part = _recipe(quickstart, tmp_path / "part", "steps=4", "warmup_steps=1")
    first = finetune(part, show_progress=False, stop_at=2)["train_losses"]
    rest = finetune(part, show_progress=False)["train_losses"]
    assert first + rest == full


def test_the_recipe_preset_round_trips_through_a_checkpoint(tmp_path):
    import torch

    from surgical3d.model import build, load_checkpoint, save_checkpoint
    from surgical3d.model.config import ARCH_MAST3R

    model = build(load_config(FinetuneConfig, RECIPE, [], {"data": ["d"], "out": "o"}).preset)
    assert model.config.arch == ARCH_MAST3R and model.config.head_type == "catmlp+dpt"
    save_checkpoint(model, tmp_path / "c.pth")
    loaded = load_checkpoint(tmp_path / "c.pth")
    assert loaded.model.config == model.config and not loaded.missing_keys
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.model.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(a, b)
