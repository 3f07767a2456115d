"""Short diagnostic training runs of the ``tiny`` geometry transformer on cached pairs.

Run ``python benchmarks/train_ablation.py DATA --train-rows 64 --held-rows 16 --steps 150 ...``.
The pairs are decoded once (``StereoPairs`` at ``--resolution``, centre crop; the first
``--train-rows`` rows of the train split to train on, the first ``--held-rows`` of ``--held-split``
to measure), then trained with the library's model, ConfLoss(Regr3D) and lr schedule, without the
run-directory machinery, so each row of the ablation table costs only the training steps. Prints
the training loss and, every ``--eval-every`` steps, view-1 AbsRel (median scaled) of the model and
of the constant-median predictor on the same pixels, on the held-out and on the training rows.
Figures only, no assertions.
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

from surgical3d.data import StereoPairs
from surgical3d.model import build
from surgical3d.train.augment import AugmentOptions, augment_pair
from surgical3d.train.config import FinetuneConfig
from surgical3d.train.depth_term import WithDepthTerm
from surgical3d.train.losses import ConfLoss, Regr3D, l21
from surgical3d.train.trainer import lr_at, param_groups

KEYS = ("img", "true_shape", "pts3d", "valid_mask", "depthmap", "is_metric_scale", "camera_intrinsics")


def cached(
    data: str, split: str, rows: int, resolution: tuple[int, int], first: int = 0, zoom: float = 1.0
) -> tuple[dict, dict]:
    """Pairs ``first`` to ``first + rows`` of ``split`` as two batched view dicts (tensors only:
    :data:`KEYS`); centre crops, the window shrunk by ``zoom`` (``StereoPairs(crop_zoom=...)``)."""
    ds = StereoPairs(data, split=split, resolution=resolution, crop="center", crop_zoom=(zoom, zoom))
    items = [ds[i] for i in range(first, min(first + rows, len(ds)))]
    out = []
    for k in range(2):
        view = {}
        for key in KEYS:
            vals = [it[k][key] for it in items]
            view[key] = torch.stack([torch.as_tensor(v) for v in vals])
        out.append(view)
    return out[0], out[1]


def take(view: dict, idx: torch.Tensor) -> dict:
    return {k: v[idx] for k, v in view.items()}


def abs_rel(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> tuple[float, float]:
    """Mean over images of median-scaled AbsRel of ``pred`` and of the constant-median predictor."""
    model, const = [], []
    for p, g, v in zip(pred, gt, valid, strict=True):
        v = v & (g > 0) & torch.isfinite(p) & (p > 0)
        if int(v.sum()) < 10:
            continue
        p, g = p[v].double(), g[v].double()
        med = g.median()
        model.append(float(((p * (med / p.median()) - g).abs() / g).mean()))
        const.append(float(((med - g).abs() / g).mean()))
    return float(np.mean(model)), float(np.mean(const))


@torch.no_grad()
def measure(model, views: tuple[dict, dict], batch: int, same: bool = False) -> tuple[float, float]:
    """View-1 AbsRel of ``model`` and of the constant on ``views``; ``same``: view 1 given as both views."""
    model.eval()
    v1, v2 = views
    preds = []
    for s in range(0, len(v1["img"]), batch):
        idx = torch.arange(s, min(s + batch, len(v1["img"])))
        a, b = take(v1, idx), take(v2, idx)
        if same:
            b = dict(b, img=a["img"])
        r1, _ = model(a, b)
        preds.append(r1["pts3d"][..., 2])
    model.train()
    return abs_rel(torch.cat(preds), v1["depthmap"], v1["valid_mask"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--held-data", help="held-out dataset (default: DATA)")
    parser.add_argument("--held-split", default="val")
    parser.add_argument("--train-rows", type=int, default=64)
    parser.add_argument("--held-rows", type=int, default=16)
    parser.add_argument("--resolution", default="128x96")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--min-lr", type=float, default=1e-6)
    parser.add_argument("--warmup-steps", type=int, default=10)
    parser.add_argument("--weight-decay", type=float, default=0.05)
    parser.add_argument("--alpha", type=float, default=0.2)
    parser.add_argument("--norm-mode", default="?avg_dis")
    parser.add_argument("--depth-weight", type=float, default=0.0)
    parser.add_argument("--model", default="{}", help="preset overrides, a Python dict literal")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--eval-every", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--real", help="also measure on this dataset (all rows of its test split)")
    parser.add_argument("--aug", default="{}", help="AugmentOptions fields, a Python dict literal")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    if args.threads:
        torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.resolution.split("x"))
    start = time.perf_counter()
    train = cached(args.data, "train", args.train_rows, (w, h))
    # Held-out rows from the train split (no val shard rendered yet) follow the training rows.
    first = args.train_rows if args.held_split == "train" and not args.held_data else 0
    held = cached(args.held_data or args.data, args.held_split, args.held_rows, (w, h), first)
    real = cached(args.real, "test", 100, (w, h)) if args.real else None
    aug = AugmentOptions(**ast.literal_eval(args.aug))
    aug.validate()
    print(
        f"cached {len(train[0]['img'])} train + {len(held[0]['img'])} held-out pairs at {w}x{h} "
        f"in {time.perf_counter() - start:.0f} s",
        flush=True,
    )
    cfg = FinetuneConfig(
        data=[args.data], out="-", steps=args.steps, lr=args.lr, min_lr=args.min_lr, warmup_steps=args.warmup_steps
    )
    torch.manual_seed(args.seed)
    model = build(args.preset, **ast.literal_eval(args.model)).train()
    n_params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(param_groups(model, args.weight_decay), lr=args.lr, betas=(0.9, 0.95))
    crit = ConfLoss(Regr3D(l21, norm_mode=args.norm_mode), alpha=args.alpha)
    if args.depth_weight:
        crit = WithDepthTerm(crit, args.depth_weight)
    rng = np.random.default_rng(args.seed)
    n = len(train[0]["img"])
    print(f"{args.preset} {args.model}: {n_params / 1e6:.2f} M parameters; {vars(args)}", flush=True)
    mh, ch = measure(model, held, args.batch_size)
    mt, ct = measure(model, train, args.batch_size)
    print(f"step 0: held AbsRel {mh:.3f} (constant {ch:.3f})  train AbsRel {mt:.3f} (constant {ct:.3f})", flush=True)
    start = time.perf_counter()
    order: list[int] = []
    losses = []
    for step in range(args.steps):
        if len(order) < args.batch_size:
            order += rng.permutation(n).tolist()
        idx, order = torch.tensor(order[: args.batch_size]), order[args.batch_size :]
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        v1, v2 = take(train[0], idx), take(train[1], idx)
        v1["img"], v2["img"] = augment_pair(v1["img"], v2["img"], aug, np.random.default_rng([args.seed, step]))
        opt.zero_grad(set_to_none=True)
        r1, r2 = model(v1, v2)
        loss, _ = crit(v1, v2, r1, r2)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if (step + 1) % args.eval_every == 0 or step + 1 == args.steps:
            mh, ch = measure(model, held, args.batch_size)
            mt, ct = measure(model, train, args.batch_size)
            print(
                f"step {step + 1}: loss {np.mean(losses[-args.eval_every :]):.4f}  held AbsRel {mh:.3f} "
                f"(constant {ch:.3f})  train AbsRel {mt:.3f} (constant {ct:.3f})  "
                f"{(time.perf_counter() - start) / 60:.1f} min",
                flush=True,
            )
    if real is not None:
        mr, cr = measure(model, real, args.batch_size)
        print(f"REAL AbsRel {mr:.3f} constant {cr:.3f} ratio {mr / cr:.2f} ({len(real[0]['img'])} pairs)")
    print(
        f"RESULT held {mh:.3f} constant {ch:.3f} ratio {mh / ch:.2f}; train {mt:.3f} constant {ct:.3f} "
        f"ratio {mt / ct:.2f}; {args.steps} steps {(time.perf_counter() - start) / 60:.1f} min",
        flush=True,
    )


if __name__ == "__main__":
    main()
