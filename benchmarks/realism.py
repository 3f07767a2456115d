"""Realism statistics of a recipe's renders against what real laparoscopy measures (issue 13).

Renders ``--samples`` pairs of ``--recipe`` (left eye, effects applied, as a dataset row holds
them) and prints, per statistic, the median and 95th percentile over the frames:
- ``clipped``: fraction of pixels with any channel >= 250;
- ``luminance``: mean Rec. 709 luma of the 8-bit image, as a fraction of 255;
- ``tissue R/G``, ``tissue B/G``: mean R over mean G (and B over G) on lit tissue pixels (tissue
  instances, grey in [0.1, 0.98] x 255);
- ``detail``: band-pass detail, mean |Laplacian| / mean grey on a 640-wide copy (area-resized),
  lit pixels (grey in [0.1, 0.98] x 255);
- ``highlights``: connected specular spots per frame (pixels whose channels are all >= 235, at
  least 2 px), at full resolution;
and the frames darker than 5 % or brighter than 85 % mean luminance. Targets on
``recipes/surgical3d.toml`` (>= 64 samples at 1920x1080): clipped median <= 3 %, p95 <= 10 %;
detail median >= 0.15; tissue R/G 1.25-1.65 and B/G >= 0.95 (medians); no frame below 5 % or
above 85 % luminance. ``--sheet`` writes a contact sheet of full-resolution centre crops (of the
first ``--sheet-frames`` frames, or of ``--sheet-indices I,J,...``; ``--sheet-whole N``: whole
frames downscaled N times instead, two a row).

    python benchmarks/realism.py --recipe recipes/surgical3d.toml --samples 64 --sheet benchmarks/realism.png
    python benchmarks/realism.py --samples 16 --size 960x540            # quicker, while iterating

To compare with the code before a change, run this same file against another checkout, e.g.
``git archive HEAD | tar -x -C /tmp/realism-before`` and
``PYTHONPATH=/tmp/realism-before python benchmarks/realism.py ...`` (it adapts to a renderer
without auto exposure).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _trees import effects_like_the_worker

ROOT = Path(__file__).resolve().parents[1]
LIT = (0.1 * 255, 0.98 * 255)


def grey(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luma of an 8-bit RGB image, float32 in [0, 255]."""
    return (rgb.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)).astype(np.float32)


def band_pass_detail(rgb: np.ndarray) -> float:
    """Mean |Laplacian| / mean grey of the lit pixels of a 640-wide copy of ``rgb``."""
    import cv2

    g = grey(rgb)
    H, W = g.shape
    if W != 640:
        g = cv2.resize(g, (640, max(1, round(H * 640 / W))), interpolation=cv2.INTER_AREA)
    lap = np.abs(cv2.Laplacian(g, cv2.CV_32F, ksize=1))
    lit = (g >= LIT[0]) & (g <= LIT[1])
    lit[[0, -1], :] = False
    lit[:, [0, -1]] = False
    if not lit.any():
        return 0.0
    return float(lap[lit].mean() / g[lit].mean())


def highlight_count(rgb: np.ndarray, level: int = 235, min_px: int = 2) -> int:
    """Connected spots (8-connected) of at least ``min_px`` pixels whose channels are all >= ``level``."""
    import cv2

    mask = (rgb.min(-1) >= level).astype(np.uint8)
    _, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    return int((stats[1:, cv2.CC_STAT_AREA] >= min_px).sum())


def frame_stats(rgb: np.ndarray, tissue: np.ndarray) -> dict[str, float]:
    """The statistics of one frame: ``rgb`` (H, W, 3) uint8, ``tissue`` (H, W) bool."""
    g = grey(rgb)
    lit = tissue & (g >= LIT[0]) & (g <= LIT[1])
    px = rgb[lit].astype(np.float64)
    mean = px.mean(0) if len(px) else np.full(3, np.nan)
    return {
        "clipped": float((rgb >= 250).any(-1).mean()),
        "luminance": float(g.mean() / 255.0),
        "tissue R/G": float(mean[0] / mean[1]) if len(px) else float("nan"),
        "tissue B/G": float(mean[2] / mean[1]) if len(px) else float("nan"),
        "detail": band_pass_detail(rgb),
        "highlights": float(highlight_count(rgb)),
    }


def render_frames(recipe_path: str, n: int, size: str | None):
    """Yield (index, left rgb after effects, tissue mask, seconds of rendering) for ``n`` samples."""
    from surgical3d.assets import OBJECT_KINDS
    from surgical3d.recipe import load_recipe
    from surgical3d.synth import StageRenderer, apply_effects, build_stage, draw_sample

    overrides = [f"render.num_samples={max(n, 1)}"]
    if size:
        w, h = size.split("x")
        overrides += [f"render.width={w}", f"render.height={h}"]
    recipe = load_recipe(
        ROOT / recipe_path if not Path(recipe_path).is_absolute() else recipe_path, overrides=overrides
    )
    kinds = {a.class_name: a.kind for a in recipe.scene.assets}
    renderer = StageRenderer(recipe.render.width, recipe.render.height, backend=recipe.render.backend)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            sample = draw_sample(recipe, i)
            textures: dict = {}
            stage = build_stage(sample, tmp, textures=textures)
            t0 = time.perf_counter()
            eye = renderer.render_stage(stage, textures)["left"]
            dt = time.perf_counter() - t0
            rgb = effects_like_the_worker(apply_effects, eye, sample.effects, 0)
            tissue_ids = [
                rec["id"] for rec in sample.params["instances"] if kinds.get(rec["class"], "") not in OBJECT_KINDS
            ]
            yield i, rgb, np.isin(eye.instances, tissue_ids), dt


def contact_sheet(crops: list[np.ndarray], cols: int = 4) -> np.ndarray:
    """Crops (equal size) in a grid of ``cols`` columns, black padding."""
    h, w = crops[0].shape[:2]
    rows = -(-len(crops) // cols)
    sheet = np.zeros((rows * h, cols * w, 3), np.uint8)
    for k, c in enumerate(crops):
        r, q = divmod(k, cols)
        sheet[r * h : (r + 1) * h, q * w : (q + 1) * w] = c
    return sheet


def centre_crop(rgb: np.ndarray, w: int = 480, h: int = 360) -> np.ndarray:
    """A full-resolution crop of ``w`` x ``h`` about the image centre (the whole image if smaller)."""
    H, W = rgb.shape[:2]
    w, h = min(w, W), min(h, H)
    y0, x0 = (H - h) // 2, (W - w) // 2
    return rgb[y0 : y0 + h, x0 : x0 + w]


def summarise(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Median and 95th percentile over the frames of each statistic (NaNs left out)."""
    out = {}
    for key in rows[0]:
        v = np.array([r[key] for r in rows], np.float64)
        v = v[np.isfinite(v)]
        out[key] = {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))} if len(v) else {}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recipe", default="recipes/surgical3d.toml")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--size", default=None, help="WxH instead of the recipe's size")
    p.add_argument("--sheet", default=None, help="write a contact sheet of full-resolution crops here")
    p.add_argument("--sheet-frames", type=int, default=12, help="frames on the contact sheet (the first N)")
    p.add_argument("--sheet-indices", default=None, help="comma-separated sample indices on the sheet instead")
    p.add_argument(
        "--sheet-whole", type=int, default=0, help="whole frames downscaled this many times instead of centre crops"
    )
    p.add_argument("--json", default=None, help="also write the per-frame statistics here")
    args = p.parse_args()

    import cv2

    on_sheet = [int(x) for x in args.sheet_indices.split(",")] if args.sheet_indices else list(range(args.sheet_frames))
    rows, seconds = [], []
    crops: dict[int, np.ndarray] = {}
    for i, rgb, tissue, dt in render_frames(args.recipe, args.samples, args.size):
        rows.append(frame_stats(rgb, tissue))
        seconds.append(dt)
        if i in on_sheet:
            if args.sheet_whole > 1:
                h, w = rgb.shape[:2]
                crops[i] = cv2.resize(rgb, (w // args.sheet_whole, h // args.sheet_whole), interpolation=cv2.INTER_AREA)
            else:
                crops[i] = centre_crop(rgb)
    summary = summarise(rows)
    lum = np.array([r["luminance"] for r in rows])
    print(f"{args.recipe}: {len(rows)} frames ({args.size or 'recipe size'}), render {np.mean(seconds):.2f} s/pair")
    print(f"{'statistic':<12} {'median':>9} {'p95':>9}")
    for key, v in summary.items():
        if v:
            print(f"{key:<12} {v['median']:>9.3f} {v['p95']:>9.3f}")
    print(f"frames below 5 % luminance: {int((lum < 0.05).sum())}, above 85 %: {int((lum > 0.85).sum())}")
    if args.sheet:
        missing = [i for i in on_sheet if i not in crops]
        if missing:
            raise SystemExit(f"--sheet-indices {missing}: beyond the {args.samples} samples rendered")
        cv2.imwrite(
            args.sheet, contact_sheet([crops[i] for i in on_sheet], cols=4 if args.sheet_whole <= 1 else 2)[..., ::-1]
        )
        print(f"contact sheet: {args.sheet}")
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "frames": rows}, indent=1))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
