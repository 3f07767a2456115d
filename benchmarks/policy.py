"""Policy comparison on held-out peg pick-up episodes (issue 17; POLICY.md §5.6 A9, A10).

Every variant gets the same demonstrations (``--train-episodes`` episodes 0..N-1 of the recipe)
and the same budget (``--steps`` optimizer steps, ``--batch-size``), and is evaluated closed loop
on the same held-out episodes (``--eval-start`` …, ``--eval-episodes`` of them), reported per
region (inner = the paper's Test1, outer = Test2) with Wilson 95 % intervals:

- ``msfc``: tiny SST with the paper's connector over a geometry transformer finetuned on renders
  of the same recipe (the "w/ ToS" analogue: ``surgical3d render`` + ``surgical3d finetune``,
  ``--geometry-steps`` steps; or ``--geometry-init CKPT``);
- ``lfc``, ``msc``: the ablation connectors over the same geometry;
- ``no-tos``: MSFC over a randomly initialised geometry transformer ("w/o ToS");
- ``act``: the ACT baseline (tiny preset, in-house ResNet18 from random init).

A second table repeats ``msfc`` with a constant kinematic offset (``--offset 5mm,5deg``).
The expert row is the ceiling. This is a pipeline check on a 2-core CPU, not a reproduction
of the paper's tables: tiny models, few demonstrations, a short budget.

    python benchmarks/policy.py --train-episodes 8 --steps 400 --eval-episodes 8

``--overfit`` instead trains tiny SST (MSFC, random-init geometry) on ``--train-episodes``
episodes for ``--steps`` steps, prints the normalised action MSE over all their frames, and
evaluates it closed loop on those same episodes (A8: memorising a few demonstrations must give
their successes back):

    python benchmarks/policy.py --overfit --train-episodes 4 --steps 1000

``--overfit --ensembling`` adds A11 on those episodes: the same policy executed with temporal
ensembling m in {0, 0.01, 0.1} in both orders (m = 0 weighs every prediction alike, so the order
does not matter there) and with no ensembling (the whole chunk executed open loop, n_action_steps
= k): success and action jerk (RMS of the second difference of the executed tool translation).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def fmt(rate: dict) -> str:
    lo, hi = rate["wilson95"]
    return f"{rate['success']}/{rate['episodes']} ({100 * lo:.0f}-{100 * hi:.0f} %)"


def row(name: str, res: dict) -> str:
    regions = res["by_region"]
    cells = [fmt(regions[r]) if r in regions else "-" for r in ("inner", "outer")]
    return f"| {name:28s} | {fmt(res):18s} | {cells[0]:18s} | {cells[1]:18s} |"


def train_config(args, demos: Path, run: Path, **variant):
    """The one training budget every row gets: tiny preset, ``--steps`` at ``--batch-size``."""
    from surgical3d.policy.train import PolicyTrainConfig

    return PolicyTrainConfig(
        data=str(demos),
        out=str(run),
        preset="tiny",
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        num_threads=1,
        save_every=args.steps,
        **variant,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recipe", default="demo_peg_pickup")
    ap.add_argument("--size", default="128x96", help="render size per eye WxH (the tiny policy reads 128x96)")
    ap.add_argument("--train-episodes", type=int, default=8)
    ap.add_argument("--eval-start", type=int, default=1000)
    ap.add_argument("--eval-episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--variants", default="msfc,lfc,msc,no-tos,act")
    ap.add_argument("--geometry-init", default="", help="a geometry checkpoint; default: finetune one here")
    ap.add_argument("--geometry-steps", type=int, default=200)
    ap.add_argument("--offset", default="5mm,5deg")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", default="", help="keep the data and runs here (default: a temporary folder)")
    ap.add_argument("--overfit", action="store_true", help="A8: train and evaluate on the same episodes")
    ap.add_argument(
        "--ensembling",
        action="store_true",
        help="with --overfit, A11: also evaluate m in {0, 0.01, 0.1} x both orders and no ensembling",
    )
    args = ap.parse_args()

    import torch

    from surgical3d.demos import generate_demos
    from surgical3d.policy.evaluate import eval_policy
    from surgical3d.policy.train import train_policy
    from surgical3d.synth import load_recipe, render_dataset
    from surgical3d.train import FinetuneConfig, finetune

    torch.set_num_threads(1)
    W, H = (int(v) for v in args.size.split("x"))
    sets = [f"render.width={W}", f"render.height={H}"]
    recipe = load_recipe(args.recipe, sets)
    tmp = tempfile.TemporaryDirectory()
    work = Path(args.work or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    print(f"machine: {os.cpu_count()} CPUs, torch {torch.__version__}; recipe {args.recipe} at {W}x{H}")

    t = time.perf_counter()
    demos = work / "demos"
    m = generate_demos(recipe, demos, episodes=args.train_episodes, workers=args.workers)
    print(
        f"demonstrations: {m['total_episodes']} episodes, {m['total_frames']} frames, {time.perf_counter() - t:.0f} s"
    )

    if args.overfit:
        overfit(args, recipe, demos, work)
        return
    geometry = args.geometry_init
    if not geometry:
        t = time.perf_counter()
        shards = work / "renders"
        geo_recipe = load_recipe(args.recipe, [*sets, "render.seed=9001", "render.num_samples=48"])
        render_dataset(geo_recipe, shards, workers=args.workers)
        run = work / "geometry"
        finetune(
            FinetuneConfig(
                data=[str(shards)], out=str(run), preset="tiny", steps=args.geometry_steps, eval_every=10**6
            ),
            show_progress=False,
        )
        geometry = str(run / "checkpoint-last.pth")
        print(
            f"geometry (w/ ToS): tiny finetuned {args.geometry_steps} steps on 48 renders, {time.perf_counter() - t:.0f} s"
        )

    variants = {
        "msfc": {"policy": "sst", "connector": "msfc", "geometry_init": geometry},
        "lfc": {"policy": "sst", "connector": "lfc", "geometry_init": geometry},
        "msc": {"policy": "sst", "connector": "msc", "geometry_init": geometry},
        "no-tos": {"policy": "sst", "connector": "msfc", "geometry_init": ""},
        "act": {"policy": "act"},
    }
    evalargs = dict(strips=False)
    results = {}
    expert = eval_policy("expert", recipe, args.eval_start, args.eval_episodes, render=False)
    results["expert (ceiling)"] = expert
    for name in args.variants.split(","):
        t = time.perf_counter()
        run = work / f"run-{name}"
        fin = train_policy(train_config(args, demos, run, **variants[name]))
        t_train = time.perf_counter() - t
        res = eval_policy(str(run), recipe, args.eval_start, args.eval_episodes, **evalargs)
        results[name] = res
        print(
            f"{name}: train {t_train:.0f} s (final loss {fin['loss']:.4f}), eval {time.perf_counter() - t - t_train:.0f} s,"
            f" latency {res['latency_ms']:.1f} ms/step"
        )
    print()
    print(
        f"held-out episodes {args.eval_start}..{args.eval_start + args.eval_episodes - 1}, trained on {args.train_episodes}"
    )
    print("| variant                      | all                | inner (Test1)      | outer (Test2)      |")
    print("|---|---|---|---|")
    for name, res in results.items():
        print(row(name, res))
    if args.offset and "msfc" in results:
        mm_s, deg_s = args.offset.split(",")
        mm, deg = float(mm_s.removesuffix("mm")), float(deg_s.removesuffix("deg"))
        off = eval_policy(
            str(work / "run-msfc"),
            recipe,
            args.eval_start,
            args.eval_episodes,
            kinematic_offset_mm=mm,
            kinematic_offset_deg=deg,
            **evalargs,
        )
        ex = eval_policy(
            "expert",
            recipe,
            args.eval_start,
            args.eval_episodes,
            kinematic_offset_mm=mm,
            kinematic_offset_deg=deg,
            render=False,
        )
        print()
        print(f"with a constant kinematic offset of {args.offset}")
        print("| variant                      | all                | inner (Test1)      | outer (Test2)      |")
        print("|---|---|---|---|")
        print(row("expert (ceiling)", ex))
        print(row("msfc", off))


def overfit(args, recipe, demos: Path, work: Path) -> None:
    import torch

    from surgical3d.policy.checkpoint import load_policy
    from surgical3d.policy.data import DemoFrames
    from surgical3d.policy.evaluate import eval_policy
    from surgical3d.policy.train import train_policy

    run = work / "run-overfit"
    t = time.perf_counter()
    fin = train_policy(train_config(args, demos, run, reset=True))
    t_train = time.perf_counter() - t
    loaded = load_policy(run)
    frames = DemoFrames(demos, loaded.chunk_size, loaded.image_size)
    policy, se, n = loaded.policy, 0.0, 0
    with torch.no_grad():
        for start in range(0, len(frames), 64):
            idx = list(range(start, min(start + 64, len(frames))))
            batch = frames.batch(idx)
            pred = policy.predict_chunk(batch)
            norm = policy.normalizer
            err = (norm.normalize("action", pred) - norm.normalize("action", batch["action"])) ** 2
            keep = ~batch["action_is_pad"]
            se += float(err[keep].sum())
            n += int(keep.sum()) * err.shape[-1]
    print(f"overfit: {args.train_episodes} episodes, {len(frames)} frames, {args.steps} steps, batch {args.batch_size}")
    print(
        f"  training {t_train:.1f} s, final loss {fin['loss']:.4f}, normalised action MSE over all frames {se / n:.5f}"
    )
    res = eval_policy(str(run), recipe, 0, args.train_episodes, strips=False)
    print(
        f"  closed loop on the training episodes: {res['success']}/{res['episodes']}, latency {res['latency_ms']:.1f} ms/step"
    )
    if args.ensembling:
        ensembling_table(run, recipe, args.train_episodes, loaded.chunk_size)


def ensembling_table(run: Path, recipe, episodes: int, chunk: int) -> None:
    """A11: one trained policy, executed with each ensembling setting on the same episodes."""
    from surgical3d.policy.evaluate import eval_policy

    settings: list[tuple[str, dict]] = [("m = 0 (uniform)", {"ensemble_coeff": 0.0})]
    for m in (0.01, 0.1):
        for order in ("oldest_first", "newest_first"):
            settings.append((f"m = {m}, {order}", {"ensemble_coeff": m, "ensemble_order": order}))
    settings.append((f"no ensembling (queue of k = {chunk})", {"n_action_steps": chunk}))
    print()
    print(f"A11 ensembling, episodes 0..{episodes - 1} (the training episodes)")
    print("| execution                          | success            | jerk RMS (mm) | steps (mean) |")
    print("|---|---|---|---|")
    for name, kw in settings:
        res = eval_policy(str(run), recipe, 0, episodes, strips=False, **kw)
        steps = sum(r["steps"] for r in res["results"]) / len(res["results"])
        print(f"| {name:34s} | {fmt(res):18s} | {res['jerk_rms_mm']:13.4f} | {steps:12.1f} |", flush=True)


if __name__ == "__main__":
    main()
