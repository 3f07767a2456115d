"""The CPU finetuning recipe against its targets: minutes, held-out synthetic and real AbsRel.

Run ``python benchmarks/train_recipe.py --data TRAIN --held HELD [--recipe R.toml] [--seeds 0 1 2]``.
For each seed it trains ``--recipe`` (default ``recipes/finetune/tiny_cpu.toml``) on TRAIN, then
evaluates the last checkpoint with :func:`surgical3d.evaluate.evaluate_dataset` at the recipe's
``eval_resolution`` (default: its training resolution) on HELD (held-out synthetic pairs, all shards) and on real pairs with ground truth
(``--real``; by default the three Middlebury pairs of ``tests/realdata/``, baselines scaled to
endoscope depth with ``tests/real_pairs.as_endoscope`` and imported with the middlebury
importer). Prints per seed and as mean ± standard deviation over seeds: training minutes,
median-scaled AbsRel of the model and of the constant-median predictor on the same pixels, and
their ratio (the issue's targets: <= 20 min on 2 cores, synthetic ratio <= 0.5, real ratio < 1).
Figures only, no assertions. ``--set key=value`` overrides recipe fields (e.g. ``steps=50``);
``--eval-only`` evaluates runs already in ``--work/seedN`` (e.g. trained with the CLI).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from surgical3d.evaluate import evaluate_dataset
from surgical3d.recipe import load_config
from surgical3d.train import FinetuneConfig, finetune

ROOT = Path(__file__).resolve().parents[1]

RECIPE = ROOT / "surgical3d" / "recipes" / "finetune" / "tiny_cpu.toml"
#: Nominal calibration of Cones (Middlebury 2003 publishes none): fx as a fraction of the width,
#: no principal-point offset. Median-scaled AbsRel depends on neither (depth ∝ 1 / disparity).
CONES_FX_OVER_W = 0.8


def write_middlebury(pair, folder: Path) -> None:
    """A RealPair as a Middlebury folder (im0/im1.png, disp0.pfm, calib.txt) for the importer."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for name, rgb in (("im0.png", pair.left), ("im1.png", pair.right)):
        cv2.imwrite(str(folder / name), np.ascontiguousarray(rgb[..., ::-1]))
    H, W = pair.disparity.shape
    disp = np.where(pair.disparity > 0, pair.disparity, np.inf).astype("<f4")
    (folder / "disp0.pfm").write_bytes(f"Pf\n{W} {H}\n-1\n".encode() + np.ascontiguousarray(disp[::-1]).tobytes())
    fx = pair.fx
    cx = pair.cx if pair.cx is not None else (W - 1) / 2
    cy = pair.cy if pair.cy is not None else (H - 1) / 2
    K0 = f"[{fx:.6f} 0 {cx:.6f}; 0 {fx:.6f} {cy:.6f}; 0 0 1]"
    K1 = f"[{fx:.6f} 0 {cx + pair.doffs:.6f}; 0 {fx:.6f} {cy:.6f}; 0 0 1]"
    (folder / "calib.txt").write_text(
        f"cam0={K0}\ncam1={K1}\ndoffs={pair.doffs:.6f}\nbaseline={pair.baseline_m * 1e3:.6f}\nwidth={W}\nheight={H}\n"
    )


def real_dataset(out: Path) -> Path:
    """The three vendored Middlebury pairs at endoscope depth (nearest point 6 cm) as a dataset."""
    import dataclasses

    import real_pairs

    from surgical3d.groundtruth import import_groundtruth

    if (out / "surgical3d.json").is_file():
        return out
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "middlebury_endoscope"
        for pair in real_pairs.all_pairs():
            if pair.fx is None:  # Cones: disparity only
                W = pair.disparity.shape[1]
                pair = dataclasses.replace(pair, fx=CONES_FX_OVER_W * W, baseline_m=0.1)
            write_middlebury(real_pairs.as_endoscope(pair), root / pair.name)
        import_groundtruth(root, out, format="middlebury", split="test", overwrite=True)
    return out


def _ratio(summary: dict, predictor: str = "model") -> tuple[float, float]:
    m = summary["metrics"]
    return m[f"all/{predictor}/scaled/abs_rel"], m["all/constant_median/scaled/abs_rel"]


def _spread(values: list[float]) -> str:
    values = [v for v in values if v == v]  # --eval-only runs have no minutes (NaN)
    if not values:
        return "n/a"
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:.3f} ± {sd:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="training dataset (600 pairs of surgical3d.toml at 480x270)")
    parser.add_argument(
        "--held", required=True, nargs="+", help="held-out synthetic data: datasets or shard globs (all rows evaluated)"
    )
    parser.add_argument("--real", help="real dataset with depth (default: the Middlebury pairs, imported here)")
    parser.add_argument("--recipe", default=str(RECIPE))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--set", dest="sets", action="append", default=[], help="recipe override key=value")
    parser.add_argument("--work", help="folder for runs and evaluations (default: a temporary one)")
    parser.add_argument("--max-held-rows", type=int, default=None)
    parser.add_argument("--eval-only", action="store_true", help="evaluate the runs already in --work, do not train")
    args = parser.parse_args()

    work = Path(args.work or tempfile.mkdtemp(prefix="train_recipe_"))
    real = Path(args.real) if args.real else real_dataset(work / "real")
    rows = []
    for seed in args.seeds:
        run = work / f"seed{seed}"
        cfg = load_config(
            FinetuneConfig,
            args.recipe,
            [*args.sets, f"seed={seed}"],
            {"data": [args.data], "out": str(run), "reset": not args.eval_only},
        )
        start = time.perf_counter()
        if args.eval_only:
            checkpoint = str(run / "checkpoint-last.pth")
            minutes = float("nan")
        else:
            checkpoint = finetune(cfg, show_progress=False)["checkpoint"]
            minutes = (time.perf_counter() - start) / 60
        evals = {}
        for name, data, max_rows in (("synthetic", args.held, args.max_held_rows), ("real", [str(real)], None)):
            summary = evaluate_dataset(
                checkpoint, data, out_dir=run / f"eval_{name}", resolution=cfg.eval_size(), max_rows=max_rows
            )
            evals[name] = (*_ratio(summary), summary["rows"])
        rows.append((seed, minutes, evals))
        (run / "recipe_check.json").write_text(json.dumps({"minutes": minutes, "evals": evals}, indent=2))
        syn, rl = evals["synthetic"], evals["real"]
        print(
            f"seed {seed}: {cfg.steps} steps at {cfg.resolution[0]}x{cfg.resolution[1]} in {minutes:.1f} min "
            f"(evaluated at {cfg.eval_size()[0]}x{cfg.eval_size()[1]}); "
            f"held-out synthetic AbsRel {syn[0]:.3f} vs constant {syn[1]:.3f} (ratio {syn[0] / syn[1]:.2f}, "
            f"{syn[2]} pairs); real AbsRel {rl[0]:.3f} vs constant {rl[1]:.3f} (ratio {rl[0] / rl[1]:.2f}, "
            f"{rl[2]} pairs)",
            flush=True,
        )
    print(f"recipe {args.recipe}, {len(rows)} seed(s), mean ± sd:")
    print(f"  minutes                      {_spread([r[1] for r in rows])}")
    for name in ("synthetic", "real"):
        print(f"  {name:9s} AbsRel model      {_spread([r[2][name][0] for r in rows])}")
        print(f"  {name:9s} AbsRel constant   {_spread([r[2][name][1] for r in rows])}")
        print(f"  {name:9s} ratio model/const {_spread([r[2][name][0] / r[2][name][1] for r in rows])}")


if __name__ == "__main__":
    main()
