"""Does the geometry transformer learn to use the second view? Training on stereograms, measured.

Run ``python benchmarks/train_stereo_probe.py DATA [--steps 2500] [--mode stereogram|renders|mix]``.
The pairs of DATA's train split are decoded once at ``--resolution`` (centre crop; ``--zoom Z``: a
window Z times smaller than the fitted one, so disparities are Z times larger), like
``train_ablation.py``; each training batch is used as rendered (``renders``), repainted as
stereograms (``stereogram``: :mod:`surgical3d.train.stereogram`, a fresh texture every step, so
only disparity shows depth), or every other batch repainted (``mix``). ``--init`` starts from a
state dict saved by an earlier run's ``--save``. Every ``--eval-every`` steps it prints view-1
AbsRel (median scaled; per-image mean) on 30 held-out pairs (``--held-split``), beside the
constant-median predictor on the same pixels, for the held-out pairs as stereograms (one fixed
texture each) and as rendered — and for each, the same model given view 1 as both views. A model
that uses stereo is worse without the second view; one that does not gives the same figure.
``--real DIR`` measures the final model on DIR's test split the same way (e.g. the Middlebury
pairs at endoscope depth that ``train_recipe.py`` imports). Figures only, no assertions.
"""

from __future__ import annotations

import argparse
import ast
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_ablation import cached, measure, take

from surgical3d.model import build
from surgical3d.train.config import FinetuneConfig
from surgical3d.train.losses import ConfLoss, Regr3D, l21
from surgical3d.train.stereogram import stereogram_images
from surgical3d.train.trainer import lr_at, param_groups


def painted(v1: dict, v2: dict, rng: np.random.Generator) -> tuple[dict, dict]:
    a, b = dict(v1), dict(v2)
    a["img"], b["img"] = stereogram_images(v1, v2, rng)
    return a, b


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--mode", choices=("stereogram", "renders", "mix"), default="stereogram")
    parser.add_argument("--steps", type=int, default=2500)
    parser.add_argument("--resolution", default="128x96")
    parser.add_argument(
        "--zoom",
        type=float,
        default=1.0,
        help="centre crops this much smaller than the fitted one (larger disparities)",
    )
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--warmup-steps", type=int, default=50)
    parser.add_argument("--train-rows", type=int, default=540)
    parser.add_argument("--held-split", default="val")
    parser.add_argument("--held-rows", type=int, default=30)
    parser.add_argument("--model", default="{'output_mode': 'pts3d+desc8'}", help="tiny preset overrides")
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--init", help="state dict (torch.save) to start from")
    parser.add_argument("--save", help="write the final state dict here")
    parser.add_argument("--real", help="at the end, also measure on this dataset's test split (real pairs with depth)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    w, h = (int(x) for x in args.resolution.split("x"))
    start = time.perf_counter()
    train = cached(args.data, "train", args.train_rows, (w, h), zoom=args.zoom)
    held = cached(args.data, args.held_split, args.held_rows, (w, h), zoom=args.zoom)
    held_sg = painted(*held, np.random.default_rng([args.seed, 1]))
    print(f"cached {len(train[0]['img'])} + {len(held[0]['img'])} pairs in {time.perf_counter() - start:.0f} s")
    cfg = FinetuneConfig(
        data=[args.data], out="-", steps=args.steps, lr=args.lr, min_lr=1e-5, warmup_steps=args.warmup_steps
    )
    torch.manual_seed(args.seed)
    model = build("tiny", **ast.literal_eval(args.model)).train()
    if args.init:
        model.load_state_dict(torch.load(args.init))
    opt = torch.optim.AdamW(param_groups(model, 0.05), lr=args.lr, betas=(0.9, 0.95))
    crit = ConfLoss(Regr3D(l21, norm_mode="avg_dis"), alpha=0.2)
    rng = np.random.default_rng(args.seed)
    n = len(train[0]["img"])
    order: list[int] = []
    losses: list[float] = []
    start = time.perf_counter()
    print(f"{vars(args)}", flush=True)

    def report(step: int) -> None:
        sg, sg_c = measure(model, held_sg, args.batch_size)
        sg_1, _ = measure(model, held_sg, args.batch_size, same=True)
        rd, rd_c = measure(model, held, args.batch_size)
        rd_1, _ = measure(model, held, args.batch_size, same=True)
        loss = np.mean(losses[-args.eval_every :]) if losses else float("nan")
        print(
            f"step {step}: loss {loss:.3f}  "
            f"stereograms {sg:.3f} (constant {sg_c:.3f}, ratio {sg / sg_c:.2f}; view 1 as both {sg_1 / sg_c:.2f})  "
            f"renders {rd:.3f} (constant {rd_c:.3f}, ratio {rd / rd_c:.2f}; view 1 as both {rd_1 / rd_c:.2f})  "
            f"{(time.perf_counter() - start) / 60:.1f} min",
            flush=True,
        )

    if args.steps == 0:  # measure --init as it is
        report(0)
    for step in range(args.steps):
        if len(order) < args.batch_size:
            order += rng.permutation(n).tolist()
        idx, order = torch.tensor(order[: args.batch_size]), order[args.batch_size :]
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        v1, v2 = take(train[0], idx), take(train[1], idx)
        if args.mode == "stereogram" or (args.mode == "mix" and step % 2 == 0):
            v1, v2 = painted(v1, v2, rng)
        opt.zero_grad(set_to_none=True)
        r1, r2 = model(v1, v2)
        loss, _ = crit(v1, v2, r1, r2)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if (step + 1) % args.eval_every == 0 or step + 1 == args.steps:
            report(step + 1)
    if args.real:
        real = cached(args.real, "test", 100, (w, h))
        rl, rl_c = measure(model, real, args.batch_size)
        rl_1, _ = measure(model, real, args.batch_size, same=True)
        print(
            f"real ({len(real[0]['img'])} pairs): {rl:.3f} (constant {rl_c:.3f}, ratio {rl / rl_c:.2f}; "
            f"view 1 as both {rl_1 / rl_c:.2f})",
            flush=True,
        )
    if args.save:
        torch.save(model.state_dict(), args.save)


if __name__ == "__main__":
    main()
