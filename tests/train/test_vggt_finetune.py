"""finetune --preset vggt-*: the frozen aggregator stays bit-identical while the heads learn, the
loss falls on a fixed batch, the checkpoint is the official plain state dict, resume (also after
a kill between its two files) gives the uninterrupted run, and the option errors and the
--config file precedence."""

from __future__ import annotations

import math
import shutil

import pytest
import torch
from helpers import cli

from surgical3d.errors import CheckpointError, OptionError
from surgical3d.model import VGGT, build, build_vggt, load_checkpoint, save_checkpoint
from surgical3d.train.config import FinetuneConfig, load_finetune_config, shipped_finetune_configs
from surgical3d.train.trainer import finetune

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SIZE = (56, 42)  # 4 x 3 patches of 14


@pytest.fixture(scope="module")
def vggt_init(tmp_path_factory):
    """A random vggt-tiny in the official model.pt layout, the runs' --init."""
    torch.manual_seed(3)
    return save_checkpoint(build_vggt("vggt-tiny"), tmp_path_factory.mktemp("vggt-init") / "init.pt")


def _cfg(data, out, init, **kw) -> FinetuneConfig:
    base = {
        "preset": "vggt-tiny",
        "init": str(init),
        "freeze": "aggregator",
        "resolution": SIZE,
        "steps": 4,
        "batch_size": 2,
        "lr": 1e-3,
        "warmup_steps": 1,
        "eval_every": 100,
        "checkpoint_every": 100,
        "eval_batches": 1,
    }
    base.update(kw)
    return FinetuneConfig(data=[str(data)], out=str(out), **base)


def test_frozen_aggregator_heads_learn_plain_checkpoint_and_exact_resume(quickstart, vggt_init, tmp_path):
    full = finetune(_cfg(quickstart, tmp_path / "full", vggt_init), show_progress=False)
    assert all(math.isfinite(x) for x in full["train_losses"]) and len(full["train_losses"]) == 4
    ckpt = tmp_path / "full" / "checkpoint-last.pth"
    # The official layout: a plain state dict of tensors, the keys of VGGT(config), nothing else.
    plain = torch.load(ckpt, map_location="cpu", weights_only=True)
    loaded = load_checkpoint(ckpt)
    assert isinstance(loaded.model, VGGT) and loaded.config_source == "preset vggt-tiny"
    assert set(plain) == set(VGGT(loaded.config).state_dict()) and all(torch.is_tensor(v) for v in plain.values())
    init = torch.load(vggt_init, map_location="cpu", weights_only=True)
    agg = [k for k in plain if k.startswith("aggregator.")]
    assert len(agg) > 50 and all(torch.equal(plain[k], init[k]) for k in agg)  # bit-identical
    for head in ("camera_head.", "depth_head.", "point_head."):
        keys = [k for k in plain if k.startswith(head)]
        changed = [k for k in keys if not torch.equal(plain[k], init[k])]
        assert len(changed) == len(keys), (head, sorted(set(keys) - set(changed))[:5])
    # Resume: stop after step 2, then after step 3 put back step 2's checkpoint, as a kill
    # between writing train-state.pth (step 3) and the checkpoint would leave it; finish.
    cut = tmp_path / "cut"
    first = finetune(_cfg(quickstart, cut, vggt_init, checkpoint_every=1), show_progress=False, stop_at=2)
    at2 = shutil.copy(cut / "checkpoint-last.pth", tmp_path / "at2.pth")
    second = finetune(_cfg(quickstart, cut, vggt_init, checkpoint_every=1), show_progress=False, stop_at=3)
    shutil.copy(at2, cut / "checkpoint-last.pth")
    rest = finetune(_cfg(quickstart, cut, vggt_init, checkpoint_every=1), show_progress=False)
    assert first["train_losses"] + second["train_losses"] + rest["train_losses"] == full["train_losses"]
    got = torch.load(cut / "checkpoint-last.pth", map_location="cpu", weights_only=True)
    assert all(torch.equal(got[k], plain[k]) for k in plain)
    assert sorted(p.name for p in cut.iterdir()) == [
        "checkpoint-last.pth",
        "config.json",
        "metrics.csv",
        "train-state.pth",
    ]


def test_the_loss_falls_on_a_fixed_batch(quickstart, vggt_init):
    from torch.utils.data import DataLoader

    from surgical3d.data import StereoPairs
    from surgical3d.train.trainer import family_for, param_groups

    cfg = _cfg(quickstart, "unused", vggt_init)
    family = family_for(cfg)
    model = family.build().train()
    v1, v2 = next(iter(DataLoader(StereoPairs(str(quickstart), resolution=SIZE), batch_size=2)))
    opt = torch.optim.AdamW(param_groups(model, 0.0), lr=2e-3, betas=(0.9, 0.95))
    off = {"device_type": "cpu", "enabled": False}
    losses = []
    for _ in range(30):
        opt.zero_grad()
        loss = sum(family.loss_terms(model, v1, v2, off))
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(math.isfinite(x) for x in losses)
    assert losses[-1] < 0.5 * losses[0], losses
    assert sum(losses[-5:]) < sum(losses[5:10]) < sum(losses[:5]), losses


def test_freeze_resolution_and_family_errors(quickstart, tmp_path):
    def refused(**kw):
        with pytest.raises(OptionError) as err:
            FinetuneConfig(data=["d"], out="o", **kw).validate()
        return str(err.value)

    assert refused(preset="vggt-tiny", freeze="encoder") == (
        "--freeze = 'encoder': must be 'none' or 'aggregator' for VGGT (--preset vggt-tiny) "
        "('encoder' is for the MASt3R-style geometry transformer)"
    )
    assert refused(preset="tiny", freeze="aggregator") == (
        "--freeze = 'aggregator': must be 'none' or 'encoder' for the MASt3R-style geometry transformer "
        "(--preset tiny) ('aggregator' is for VGGT)"
    )
    assert refused(preset="vggt-1b", freeze="heads") == (
        "--freeze = 'heads': must be 'none' or 'aggregator' for VGGT (--preset vggt-1b)"
    )
    assert refused(preset="vggt-tiny", resolution=(64, 48)) == (
        "--resolution = '64x48': width and height must be positive multiples of 14 (the VGGT patch)"
    )
    # Each family's default size fits its rule.
    assert FinetuneConfig(data=["d"], out="o", preset="vggt-1b").resolved().resolution == (518, 392)
    assert FinetuneConfig(data=["d"], out="o").resolved().resolution == (64, 48)
    # --init must hold the family the preset names.
    geometry = save_checkpoint(build("tiny"), tmp_path / "mast3r.pth")
    with pytest.raises(CheckpointError, match="holds a GeometryTransformer model; --preset vggt-tiny trains VGGT"):
        finetune(_cfg(quickstart, tmp_path / "r1", geometry), show_progress=False)
    vggt = save_checkpoint(build_vggt("vggt-tiny"), tmp_path / "vggt.pt")
    with pytest.raises(CheckpointError, match="holds a VGGT model; finetune trains the DUSt3R/MASt3R"):
        finetune(FinetuneConfig(data=[str(quickstart)], out=str(tmp_path / "r2"), init=str(vggt)), show_progress=False)
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()
    res = cli("finetune", "--preset", "vggt-tiny", "--freeze", "encoder", "--data", "d", "--out", str(tmp_path / "r"))
    assert (res.returncode, res.stderr.strip().splitlines()) == (
        2,
        [
            "error: --freeze = 'encoder': must be 'none' or 'aggregator' for VGGT (--preset vggt-tiny) "
            "('encoder' is for the MASt3R-style geometry transformer)"
        ],
    )


def test_config_file_under_set_under_flags(tmp_path):
    f = tmp_path / "run.toml"
    f.write_text('preset = "vggt-tiny"\nsteps = 5\nlr = 0.1\nbatch_size = 3\nresolution = [70, 56]\n')
    cfg = load_finetune_config(f, ["lr=0.01", "steps=7"], {"steps": 2, "data": ["d"], "out": "o"})
    assert (cfg.preset, cfg.steps, cfg.lr, cfg.batch_size, cfg.resolution) == ("vggt-tiny", 2, 0.01, 3, (70, 56))
    assert load_finetune_config(f, [], {"data": ["d"], "out": "o"}).steps == 5
    (tmp_path / "bad.toml").write_text("stepz = 3\n")
    with pytest.raises(OptionError) as err:
        load_finetune_config(tmp_path / "bad.toml", [], {"data": ["d"], "out": "o"})
    assert str(err.value).startswith(f"{tmp_path / 'bad.toml'}: stepz = 3: unknown key (known: ['accum_steps', ")
    # Shipped files by name, with or without .toml; an unknown name lists the shipped ones.
    shipped = shipped_finetune_configs()
    assert "vggt_heads_cpu" in shipped
    for name in ("vggt_heads_cpu", "vggt_heads_cpu.toml"):
        cfg = load_finetune_config(name, [], {"data": ["d"], "out": "o"})
        assert (cfg.preset, cfg.freeze, cfg.resolution) == ("vggt-tiny", "aggregator", (140, 112))
        cfg.validate()
    with pytest.raises(OptionError) as err:
        load_finetune_config("no_such_config", [], {})
    assert str(err.value) == (
        f"--config = 'no_such_config': no such file or shipped finetune config (shipped: {sorted(shipped)})"
    )
