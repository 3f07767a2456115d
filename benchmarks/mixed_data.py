"""The paper's mixed-data figure at CPU scale: synthetic only, pseudo only, and mixed, each
finetuned with the same budget and evaluated on held-out real ground truth (issues 14 and 15).

Run ``python benchmarks/mixed_data.py --synthetic SYN [--steps N] [--folds 3]``.

- **synthetic**: SYN, rendered shards (e.g. 600 pairs of ``surgical3d.toml`` at 480x270).
- **real**: the three vendored Middlebury pairs of ``tests/realdata/`` at endoscope depth
  (``tests/real_pairs.as_endoscope``: only the baseline changes, the pixels stay real). They
  are not endoscopic: no stereo-endoscopy set with ground truth may be redistributed here.
- **folds**: leave one pair out. The other two are *unlabelled recordings*: ``surgical3d
  pseudolabel`` (``--labeler``, default ``sgbm``, default options) labels them; the left-out
  pair is imported with its measured depth (``surgical3d import --format middlebury``) and is
  the only thing evaluated.
- **runs**: the finetuning recipe (``--recipe``, default ``tiny_cpu``) with ``--steps`` steps on
  SYN alone, on the pseudo-labels alone, and on both (``--weight`` of the pseudo-labels, default
  1:1); the same seed, resolution, batch and steps for all three.
- **figure**: median-scaled AbsRel on the left-out pair's ground-truth pixels, beside the
  constant-median predictor on the same pixels (``surgical3d evaluate``), per fold and as the
  mean over folds.

Figures only, no assertions. Three pairs make a small, non-surgical real set: the rows say whether
the real pseudo-labels help at this budget, nothing about the paper's scale.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from train_recipe import CONES_FX_OVER_W, write_middlebury  # noqa: E402


def endoscope_pairs() -> list:
    """The three real pairs at endoscope depth (Cones gets the nominal rig train_recipe uses)."""
    import real_pairs

    out = []
    for pair in real_pairs.all_pairs():
        if pair.fx is None:
            pair = dataclasses.replace(pair, fx=CONES_FX_OVER_W * pair.disparity.shape[1], baseline_m=0.1)
        out.append(real_pairs.as_endoscope(pair))
    return out


def write_recording(pair, root: Path) -> Path:
    """A pair as an unlabelled image-folder recording with its rectified P1 / P2 (mm) in
    ``calib.json`` beside the frames (pseudolabel finds it per recording)."""
    import cv2

    rec = root / pair.name
    for eye, img in (("left", pair.left), ("right", pair.right)):
        (rec / eye).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(rec / eye / "000000.png"), np.ascontiguousarray(img[..., ::-1]))
    H, W = pair.disparity.shape
    cx = pair.cx if pair.cx is not None else (W - 1) / 2
    cy = pair.cy if pair.cy is not None else (H - 1) / 2
    K1 = np.array([[pair.fx, 0, cx], [0, pair.fx, cy], [0, 0, 1]])
    K2 = K1.copy()
    K2[0, 2] += pair.doffs
    P1 = np.c_[K1, np.zeros(3)]
    P2 = np.c_[K2, [-pair.fx * pair.baseline_m * 1e3, 0, 0]]
    (rec / "calib.json").write_text(json.dumps({"P1": P1.tolist(), "P2": P2.tolist()}))
    return rec / "calib.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--synthetic", required=True, help="rendered training shards (a dataset directory)")
    parser.add_argument("--recipe", default="tiny_cpu", help="finetune options file or shipped name")
    parser.add_argument("--steps", type=int, default=None, help="the budget of every run (default: the recipe's)")
    parser.add_argument("--pseudo-weight", type=float, default=1.0, help="mixing weight of the pseudo-labels")
    parser.add_argument("--labeler", default="sgbm")
    parser.add_argument("--folds", type=int, default=3, help="how many of the three pairs to leave out in turn")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="sets", action="append", default=[], help="recipe override key=value")
    parser.add_argument("--work", help="keep the data and runs here (default: a temporary folder)")
    args = parser.parse_args()

    from surgical3d.evaluate import evaluate_dataset
    from surgical3d.groundtruth import import_groundtruth
    from surgical3d.pseudolabel import pseudolabel_dataset
    from surgical3d.train import finetune
    from surgical3d.train.config import load_finetune_config

    work = Path(args.work or tempfile.mkdtemp(prefix="mixed_data_"))
    pairs = endoscope_pairs()
    table: dict[str, list[tuple[float, float]]] = {"synthetic only": [], "pseudo only": [], "mixed": []}
    print(f"synthetic: {args.synthetic}; real pairs: {', '.join(p.name for p in pairs)}; labeler {args.labeler}")
    for fold, held in enumerate(pairs[: args.folds]):
        fdir = work / f"fold{fold}-{held.name}"
        pseudo = fdir / "pseudo"
        if not (pseudo / "surgical3d.json").is_file():
            for pair in pairs:
                if pair is not held:
                    write_recording(pair, fdir / "recordings")
            res = pseudolabel_dataset(
                fdir / "recordings", pseudo, labeler=args.labeler, calibration_units="mm", overwrite=True
            )
            print(f"fold {fold}: pseudo-labels of {res['recordings']} recordings, {res['rows']} rows", flush=True)
        gt = fdir / "gt"
        if not (gt / "surgical3d.json").is_file():
            with tempfile.TemporaryDirectory() as tmp:
                write_middlebury(held, Path(tmp) / held.name)
                import_groundtruth(Path(tmp), gt, format="middlebury", split="test", overwrite=True)
        runs = {
            "synthetic only": ([args.synthetic], None),
            "pseudo only": ([str(pseudo)], None),
            "mixed": ([args.synthetic, str(pseudo)], [1.0, args.pseudo_weight]),
        }
        for name, (data, weights) in runs.items():
            run = fdir / name.replace(" ", "-")
            sets = [*args.sets, f"seed={args.seed}"] + ([f"steps={args.steps}"] if args.steps else [])
            fixed = {"data": data, "out": str(run), "reset": True, **({"weights": weights} if weights else {})}
            cfg = load_finetune_config(args.recipe, sets, fixed)
            start = time.perf_counter()
            ckpt = finetune(cfg, show_progress=False)["checkpoint"]
            minutes = (time.perf_counter() - start) / 60
            summary = evaluate_dataset(ckpt, [str(gt)], out_dir=run / "eval_real", resolution=cfg.training_size())
            m = summary["metrics"]
            model, const = m["all/model/scaled/abs_rel"], m["all/constant_median/scaled/abs_rel"]
            table[name].append((model, const))
            print(
                f"fold {fold} (held out: {held.name}), {name}: {cfg.steps} steps in {minutes:.1f} min, "
                f"real AbsRel {model:.3f} vs constant {const:.3f} (ratio {model / const:.2f})",
                flush=True,
            )
    print()
    print(f"| training data | real AbsRel (median-scaled), mean over {args.folds} folds | constant median | ratio |")
    print("|---|---|---|---|")
    for name, rows in table.items():
        model = statistics.fmean(r[0] for r in rows)
        const = statistics.fmean(r[1] for r in rows)
        per = ", ".join(f"{r[0]:.3f}" for r in rows)
        print(f"| {name} | {model:.3f} ({per}) | {const:.3f} | {model / const:.2f} |")


if __name__ == "__main__":
    main()
