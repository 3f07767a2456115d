"""Seconds per optimizer step of the CPU recipe's model at several training resolutions.

Run ``python benchmarks/train_step_time.py DATA [--resolutions 128x96 192x144 256x192] [--batch-size 8]``.
For each resolution it builds the recipe's model, loss and AdamW (``recipes/finetune/tiny_cpu.toml``
with the resolution and batch size replaced), reads four training batches of DATA (random crops),
and times forward + backward + step of each on one torch thread (the recipe's ``threads = 1``);
the first step includes one-off allocation. Loading is not timed (the recipe decodes in a worker
process on the other core). Figures only, no assertions.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from surgical3d.recipe import load_config
from surgical3d.train import FinetuneConfig
from surgical3d.train.trainer import _make_datasets, family_for, param_groups

RECIPE = Path(__file__).resolve().parents[1] / "surgical3d" / "recipes" / "finetune" / "tiny_cpu.toml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--resolutions", nargs="+", default=["128x96", "192x144", "256x192"])
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    from torch.utils.data import DataLoader

    for res in args.resolutions:
        w, h = (int(v) for v in res.split("x"))
        cfg = load_config(
            FinetuneConfig,
            RECIPE,
            [],
            {"data": [args.data], "out": "unused", "resolution": [w, h], "batch_size": args.batch_size},
        ).resolved()
        train, _ = _make_datasets(cfg)
        family = family_for(cfg)
        model = family.build()
        model.train()
        optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
        loader = iter(DataLoader(train, batch_size=cfg.batch_size))
        batches = [next(loader) for _ in range(args.steps)]
        autocast = {"device_type": "cpu", "dtype": torch.bfloat16, "enabled": False}
        times = []
        for v1, v2 in batches:
            start = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            loss = sum(family.loss_terms(model, v1, v2, autocast))
            assert isinstance(loss, torch.Tensor)
            loss.backward()
            optimizer.step()
            times.append(time.perf_counter() - start)
        print(
            f"{w}x{h} ({w // 16}x{h // 16} tokens), batch {cfg.batch_size}: "
            + " ".join(f"{t:.2f}" for t in times)
            + " s/step",
            flush=True,
        )


if __name__ == "__main__":
    main()
