"""``sgbm`` confidence against a bare OpenCV SGBM + 1-px left-right check, on the real
Middlebury pairs (tests/real_pairs.py, endoscope depth) and on rendered and noise pairs
(tests/pseudolabel/test_pseudolabel_helpers.py): per pair, coverage of the ground-truth pixels,
AbsRel of the kept pixels and AUSE (surgical3d.pseudolabel.metrics) of both, and the time of our
per-frame labelling (labeler + filter) over the time of the two bare SGBM calls, interleaved
medians measured in this one run. "@bare" is the AbsRel of our most confident pixels at the bare
check's coverage (the same number of pixels it keeps). The bare baseline and the pairs' rigs are
tests/pseudolabel/test_sgbm_real.py's.

    python benchmarks/sparsification.py [--repeats 3] [--no-render] [--renders 6]
    python benchmarks/sparsification.py --labeler geometry|vggt --checkpoint C   # a learned labeler

With ``--labeler`` the same figures are printed for that labeler (its default options and the
pipeline's default filter) against the same bare check; its time is per frame on this CPU.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "pseudolabel")]


def cases(render: bool, renders: int = 6):
    """Every pair: real, rendered (192x160, ``renders`` scenes), noise (two)."""
    import test_pseudolabel_helpers as ph
    import test_sgbm_real as T

    out = T.real_cases()
    if render:
        from surgical3d.synth import StageRenderer

        with tempfile.TemporaryDirectory() as d:
            pairs = ph.render_pairs(lambda w, h: StageRenderer(w, h), Path(d), renders)
        out += [T.Case(f"render{i}", p.left, p.right, p.K, p.K, ph.BASELINE_M, p.depth_m) for i, p in enumerate(pairs)]
    out += [
        T.Case(f"noise{i}", p.left, p.right, p.K, p.K, ph.BASELINE_M, p.depth_m)
        for i, p in enumerate(ph.noise_pairs(2))
    ]
    return out


def timing(c, repeats: int, lab=None) -> tuple[float, float]:
    """Median seconds of our labelling (labeler + exclusion masks + filter) and of the two bare
    SGBM calls (left, mirrored right) on grey images, interleaved so load hits both alike."""
    import cv2
    import test_sgbm_real as T

    from surgical3d.pseudolabel import labelers

    lab = lab or labelers.create("sgbm")
    m = T.bare_sgbm(*reversed(T.bare_range(c.K_left, c.K_right, c.baseline_m, c.left.shape[1])))
    ours, bare = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        T.ours(c, labeler=lab)
        ours.append(time.perf_counter() - t)
        t = time.perf_counter()
        gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (c.left, c.right))
        m.compute(gl, gr)
        m.compute(np.ascontiguousarray(gr[:, ::-1]), np.ascontiguousarray(gl[:, ::-1]))
        bare.append(time.perf_counter() - t)
    return float(np.median(ours)), float(np.median(bare))


def main() -> None:
    import cv2
    import test_sgbm_real as T

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-render", action="store_true")
    ap.add_argument("--renders", type=int, default=6, help="rendered scenes (quickstart, 192x160)")
    ap.add_argument("--labeler", default="sgbm", help="sgbm (default), geometry or vggt")
    ap.add_argument("--checkpoint", help="the checkpoint of a learned labeler")
    ap.add_argument("--threads", type=int, help="OpenCV threads (default: OpenCV's; 1 is steadier on a loaded machine)")
    args = ap.parse_args()
    if args.threads:
        cv2.setNumThreads(args.threads)
    from surgical3d.pseudolabel import labelers

    kwargs = {"checkpoint": args.checkpoint} if args.checkpoint else {}
    lab = labelers.create(args.labeler, **kwargs)
    print(f"opencv {cv2.__version__}, {cv2.getNumThreads()} threads; labeler {lab.identity}")
    print(
        f"{'pair':22s} {'size':>9s} | {'coverage bare/ours':>18s} | {'AbsRel bare/ours/@bare':>26s} | "
        f"{'AUSE bare/ours':>15s} | {'ms ours/2 bare':>14s}  ratio"
    )
    rows = []
    for c in cases(not args.no_render, args.renders):
        r = T.compare(c, labeler=lab)
        t_ours, t_bare = timing(c, args.repeats, lab)
        H, W = c.gt_m.shape
        print(
            f"{c.name:22s} {W:4d}x{H:<4d} | {r['bare_coverage']:8.3f} {r['ours_coverage']:8.3f}  | "
            f"{r['bare_absrel']:8.4f} {r['ours_absrel']:8.4f} {r['ours_absrel_at_bare']:8.4f} | {r['bare_ause']:7.4f} {r['ours_ause']:7.4f} | "
            f"{t_ours * 1e3:6.1f} {t_bare * 1e3:6.1f}  {t_ours / t_bare:5.2f}x"
        )
        rows.append((c.name, r, t_ours / t_bare))
    n = len(rows)
    wins = {
        "coverage >= bare": sum(r["ours_coverage"] >= r["bare_coverage"] for _, r, _ in rows),
        "AUSE < bare": sum(r["ours_ause"] < r["bare_ause"] for _, r, _ in rows),
        "kept AbsRel <= bare": sum(r["ours_absrel"] <= r["bare_absrel"] for _, r, _ in rows),
        "AbsRel @bare coverage <= bare": sum(r["ours_absrel_at_bare"] <= r["bare_absrel"] for _, r, _ in rows),
    }
    print("pairs where ours: " + ", ".join(f"{k} {v}/{n}" for k, v in wins.items()))
    for group in ("render", "noise"):
        ratios = [t for name, _, t in rows if name.startswith(group)]
        if ratios:
            print(
                f"time ratio, {group} pairs: median {np.median(ratios):.2f}x, range {min(ratios):.2f}-{max(ratios):.2f}x"
            )
    real = [t for name, _, t in rows if not name.startswith(("render", "noise"))]
    print(f"time ratio, real pairs: median {np.median(real):.2f}x, range {min(real):.2f}-{max(real):.2f}x")


if __name__ == "__main__":
    main()
