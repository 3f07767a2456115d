"""``sgbm`` against a bare OpenCV SGBM + 1-px left-right check on REAL pairs with ground truth
(tests/real_pairs.py: Middlebury, real cameras), and the metrics both are measured with.

The bare baseline is this module's own code (:func:`bare_lr_check`), not the labeler's: grey
images, block 7, 3-way, P1 = 8·7², P2 = 32·7², uniquenessRatio 5, speckleWindowSize 100,
speckleRange 2, preFilterCap 63, the mirrored pair for the right view and a 1-px check; it
searches the same disparities as the labeler (the depth range 0.02–0.25 m, cut at half the
image width) and keeps the same depth range. Its confidence for sparsification is 1 where it
keeps a pixel and 0 where it rejects one, ties broken by its own cost, the left-right
disagreement Δ (smaller first; a pixel whose match has no right disparity last).

Calibrated pairs are scaled to an endoscope's depth (``as_endoscope``: 60–143 mm motorcycle,
60–92 mm aloe); cones has no calibration, so it gets an invented rig (fx 450 px, principal
points 29.4 px apart) that puts its disparities at 62–150 mm: depth error there is disparity
error.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import real_pairs

from surgical3d.pseudolabel import labelers, metrics
from surgical3d.pseudolabel.frames import exclusion_mask
from surgical3d.pseudolabel.pipeline import PseudolabelOptions, filter_label

MIN_DEPTH_M, MAX_DEPTH_M = 0.02, 0.25


@dataclasses.dataclass(frozen=True)
class Case:
    """A rectified pair with a rig: RGB (H, W, 3) uint8 each, K (3, 3) each, z-depth (H, W) m."""

    name: str
    left: np.ndarray
    right: np.ndarray
    K_left: np.ndarray
    K_right: np.ndarray
    baseline_m: float
    gt_m: np.ndarray


def real_cases() -> list[Case]:
    """The three real pairs at endoscope depth (cones on an invented rig, module doc)."""
    out = []
    for p in real_pairs.all_pairs():
        H, W = p.disparity.shape
        if p.fx is None:  # cones: no calibration
            doffs, fx = 29.4, 450.0
            p = dataclasses.replace(p, fx=fx, baseline_m=0.062 * (55.0 + doffs) / fx, doffs=doffs, name="cones-rig")
        if p.cx is None:
            p = dataclasses.replace(p, cx=(W - 1) / 2, cy=(H - 1) / 2)
        if p.name != "cones-rig":
            p = real_pairs.as_endoscope(p)
        K_right = p.K.copy()
        K_right[0, 2] += p.doffs  # depth = fx B / (d + doffs): the right principal point is doffs further right
        out.append(Case(p.name, p.left, p.right, p.K, K_right, float(p.baseline_m), p.depth_m.astype(np.float32)))
    return out


@dataclasses.dataclass
class Bare:
    """The bare baseline's output: depth (H, W) m where its left pass matched, the pixels its
    check keeps and its sparsification confidence (module doc)."""

    depth_m: np.ndarray
    keep: np.ndarray
    confidence: np.ndarray


def bare_sgbm(num_disparities: int, min_disparity: int):
    """``cv2.StereoSGBM`` with the bare baseline's settings."""
    import cv2

    bs = 7
    return cv2.StereoSGBM_create(  # type: ignore[attr-defined]
        minDisparity=min_disparity,
        numDisparities=num_disparities,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=-1,
        uniquenessRatio=5,
        speckleWindowSize=100,
        speckleRange=2,
        preFilterCap=63,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def bare_range(case_K_left: np.ndarray, case_K_right: np.ndarray, baseline_m: float, width: int) -> tuple[int, int]:
    """(minDisparity, numDisparities) for depths 0.02–0.25 m, cut so that their sum <= W / 2."""
    fx, doffs = float(case_K_left[0, 0]), float(case_K_left[0, 2] - case_K_right[0, 2])
    dmin = math.floor(fx * baseline_m / MAX_DEPTH_M + doffs)
    num = max(16, math.ceil((fx * baseline_m / MIN_DEPTH_M + doffs - dmin) / 16) * 16)
    return dmin, min(num, max(16, (width // 2 - dmin) // 16 * 16))


def bare_lr_check(c: Case, matcher=None) -> Bare:
    """Bare SGBM, left and mirrored right, and a 1-px left-right check (module doc)."""
    import cv2

    W = c.gt_m.shape[1]
    dmin, num = bare_range(c.K_left, c.K_right, c.baseline_m, W)
    m = matcher if matcher is not None else bare_sgbm(num, dmin)
    gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (c.left, c.right))
    dl = m.compute(gl, gr).astype(np.float32) / 16.0
    dr = (
        m.compute(np.ascontiguousarray(gr[:, ::-1]), np.ascontiguousarray(gl[:, ::-1]))[:, ::-1].astype(np.float32)
        / 16.0
    )
    xr = np.clip(np.rint(np.arange(W)[None, :] - dl), 0, W - 1).astype(np.intp)
    dr_at = np.take_along_axis(dr, xr, 1)
    disp = dl - float(c.K_left[0, 2] - c.K_right[0, 2])
    est = (dl >= dmin) & (disp > 0)
    depth = np.where(est, float(c.K_left[0, 0]) * c.baseline_m / np.where(est, disp, 1.0), 0.0).astype(np.float32)
    delta = np.where(est & (dr_at >= dmin), np.abs(dl - dr_at), np.inf)
    keep = est & (delta <= 1.0) & (depth >= MIN_DEPTH_M) & (depth <= MAX_DEPTH_M)
    conf = keep + 0.5 / (1.0 + delta)
    return Bare(depth, keep, np.where(est, conf, 0.0))


def eligible(c: Case, depth_m: np.ndarray, opts: PseudolabelOptions | None = None) -> np.ndarray:
    """Pixels the pipeline's filter could keep whatever their confidence: an estimate inside the
    depth range, not excluded by the default masks nor outside the rectified image."""
    opts = opts or PseudolabelOptions()
    return (
        (depth_m >= opts.min_depth_m)
        & (depth_m <= opts.max_depth_m)
        & ~exclusion_mask(c.left, opts.masks, outside=True)
    )


def ours(c: Case, opts: PseudolabelOptions | None = None, labeler=None):
    """The default ``sgbm`` labeler and the pipeline's filter: (label, keep)."""
    opts = opts or PseudolabelOptions()
    lab = labeler or labelers.create("sgbm", min_depth_m=opts.min_depth_m, max_depth_m=opts.max_depth_m)
    label = lab.label(c.left, c.right, c.K_left, c.K_right, c.baseline_m)
    exclude = exclusion_mask(c.left, opts.masks, outside=True)
    keep, _thr = filter_label(label.depth_m, label.confidence, exclude, opts)
    return label, keep


def compare(c: Case, labeler=None) -> dict[str, float]:
    """Coverage, kept AbsRel and AUSE of the bare check and of ours (the default ``sgbm``, or
    ``labeler`` with the default filter); the AUSE is over the pixels with ground truth that
    both estimate (for sgbm the same left disparities: the same errors)."""
    b = bare_lr_check(c)
    label, keep = ours(c, labeler=labeler)
    common = (c.gt_m > 0) & (b.depth_m > 0) & (label.depth_m > 0)
    eb, eo = metrics.abs_rel_errors(b.depth_m, c.gt_m), metrics.abs_rel_errors(label.depth_m, c.gt_m)
    return {
        "bare_coverage": metrics.coverage(b.keep, c.gt_m),
        "ours_coverage": metrics.coverage(keep, c.gt_m),
        "bare_absrel": metrics.abs_rel(b.depth_m, c.gt_m, b.keep),
        "ours_absrel": metrics.abs_rel(label.depth_m, c.gt_m, keep),
        "ours_absrel_at_bare": kept_abs_rel_at(
            label.depth_m,
            label.confidence,
            c.gt_m,
            int(np.count_nonzero(b.keep & (c.gt_m > 0))),
            eligible(c, label.depth_m),
        ),
        # a learned labeler may give no depth at all (no metric scale): no common pixels, no AUSE
        "bare_ause": metrics.ause(eb[common], b.confidence[common]) if common.any() else float("nan"),
        "ours_ause": metrics.ause(eo[common], label.confidence[common]) if common.any() else float("nan"),
        "common": float(common.sum() / (c.gt_m > 0).sum()),
    }


# --------------------------------------------------------------------------------------------
# The metrics, on hand-computed values

ERR = np.array([0.4, 0.1, 0.3, 0.2])
CONF = np.array([0.9, 0.8, 0.1, 0.5])


def test_sparsification_curve_oracle_and_ause_match_hand_computed_values():
    # conf order keeps 0.4, 0.1, 0.2, 0.3: means of the first 4, 3, 2, 1 = 0.25, 0.7/3, 0.25, 0.4;
    # the oracle keeps 0.1, 0.2, 0.3, 0.4: 0.25, 0.2, 0.15, 0.1.
    f = np.array([0.0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(metrics.sparsification_curve(ERR, CONF, f), [0.25, 0.7 / 3, 0.25, 0.4])
    np.testing.assert_allclose(metrics.oracle_curve(ERR, f), [0.25, 0.2, 0.15, 0.1])
    gap = (0.0 + (0.7 / 3 - 0.2) + 0.1 + 0.3) * 0.25
    assert metrics.ause(ERR, CONF, f) == pytest.approx(gap, abs=1e-12)
    # the default 100 fractions remove floor(f * 4): 25 fractions on each of the four steps
    assert metrics.ause(ERR, CONF) == pytest.approx(gap, abs=1e-12)
    assert metrics.ause(ERR, -ERR) == 0.0  # confidence = -error is the oracle
    # ties keep the given order (a stable sort): the first pixel stays
    np.testing.assert_allclose(metrics.sparsification_curve([0.2, 0.0], [1.0, 1.0], np.array([0.0, 0.5])), [0.1, 0.2])


def test_coverage_and_abs_rel_match_hand_computed_values():
    gt = np.array([[1.0, 1.0], [0.0, 2.0]])
    depth = np.array([[1.1, 5.0], [3.0, 1.8]])
    keep = np.array([[True, False], [True, True]])
    assert metrics.coverage(keep, gt) == pytest.approx(2 / 3)  # 3 ground-truth pixels, 2 kept
    assert metrics.abs_rel(depth, gt, keep) == pytest.approx(0.1)  # (0.1 + 0.2 / 2) / 2
    np.testing.assert_allclose(metrics.abs_rel_errors(depth, gt), [[0.1, 4.0], [0.0, 0.1]])
    assert np.isnan(metrics.abs_rel(depth, gt, np.zeros_like(keep)))


@pytest.mark.parametrize(
    ("err", "conf", "message"),
    [
        ([], [], "err and conf must be non-empty and alike, got (0,) and (0,)"),
        ([0.1, 0.2], [1.0], "err and conf must be non-empty and alike, got (2,) and (1,)"),
    ],
)
def test_sparsification_rejects_bad_input(err, conf, message):
    with pytest.raises(ValueError) as e:
        metrics.sparsification_curve(err, conf)
    assert str(e.value) == message


# --------------------------------------------------------------------------------------------
# Real pairs: default sgbm against the bare check

CASES = {c.name: c for c in real_cases()}
#: Kept AbsRel may exceed the bare check's by this much (absolute): measured on the three pairs,
#: ours is lower on all (motorcycle 0.0110 vs 0.0153, cones 0.0051 vs 0.0052, aloe 0.0045 vs
#: 0.0073), so the margin only absorbs OpenCV-version noise.
ABSREL_MARGIN = 2e-4
#: The sparsification curve of ours may exceed the bare check's by this much at a fraction
#: (measured: at most 9e-5, motorcycle at 69 % removed; below it at 99 % of the fractions).
CURVE_MARGIN = 2e-4


@pytest.fixture(scope="module", params=sorted(CASES))
def measured(request):
    c = CASES[request.param]
    return c, bare_lr_check(c), *ours(c)


def test_default_sgbm_keeps_more_at_no_worse_error_than_bare_lr_check(measured):
    c, bare, label, keep = measured
    # Measured (bare → ours): coverage motorcycle 0.354 → 0.780, cones 0.112 → 0.729, aloe
    # 0.082 → 0.534 (the bare check loses the two passes' blind bands at the image edges).
    cov_b, cov_o = metrics.coverage(bare.keep, c.gt_m), metrics.coverage(keep, c.gt_m)
    assert cov_o >= cov_b + 0.3, (cov_o, cov_b)
    assert (
        metrics.abs_rel(label.depth_m, c.gt_m, keep) <= metrics.abs_rel(bare.depth_m, c.gt_m, bare.keep) + ABSREL_MARGIN
    )


def test_default_sgbm_confidence_ranks_better_than_bare_lr_check(measured):
    c, bare, label, _keep = measured
    common = (c.gt_m > 0) & (bare.depth_m > 0) & (label.depth_m > 0)
    eb = metrics.abs_rel_errors(bare.depth_m, c.gt_m)[common]
    eo = metrics.abs_rel_errors(label.depth_m, c.gt_m)[common]
    np.testing.assert_array_equal(eo, eb)  # the same SGBM settings: the same estimates, ranked differently
    cb = metrics.sparsification_curve(eb, bare.confidence[common])
    co = metrics.sparsification_curve(eo, label.confidence[common])
    assert np.all(co <= cb + CURVE_MARGIN), float((co - cb).max())
    # Measured AUSE (bare → ours): motorcycle 0.0123 → 0.0077, cones 0.0052 → 0.0025, aloe 0.0133 → 0.0030.
    assert metrics.ause(eo, label.confidence[common]) < 0.7 * metrics.ause(eb, bare.confidence[common])


def test_pseudolabel_dataset_keeps_a_real_pair_with_default_options(tmp_path):
    """Motorcycle at endoscope depth as an image-folder recording with a rectified P1 / P2
    calibration (principal points doffs apart, T in mm): the default run keeps the frame, and
    its stored depth is the labeler's kept depth, as good as measured above."""
    import json

    import cv2
    import pyarrow.parquet as pq

    from surgical3d import dataset
    from surgical3d.pseudolabel import pseudolabel_dataset

    c = CASES["motorcycle-endoscope"]
    rec = tmp_path / "in" / "rec"
    for eye, img in (("left", c.left), ("right", c.right)):
        (rec / eye).mkdir(parents=True)
        cv2.imwrite(str(rec / eye / "000000.png"), img[..., ::-1])
    P1 = np.c_[c.K_left, np.zeros(3)]
    P2 = np.c_[c.K_right, [-c.K_right[0, 0] * c.baseline_m * 1e3, 0, 0]]
    cal = tmp_path / "in" / "rectified.json"
    cal.write_text(json.dumps({"P1": P1.tolist(), "P2": P2.tolist()}))
    res = pseudolabel_dataset(tmp_path / "in", tmp_path / "out", calibration=cal, calibration_units="mm")
    assert (res["rows"], res["dropped"]) == (1, {"blurry": 0, "duplicate": 0, "few_valid_pixels": 0})
    (row,) = pq.read_table(next((tmp_path / "out" / "data").glob("*.parquet"))).to_pylist()
    depth = dataset.decode_depth(row["left_depth"], row["depth_scale"])
    label, keep = ours(c)
    np.testing.assert_array_equal(depth > 0, keep)
    np.testing.assert_allclose(depth[keep], label.depth_m[keep], atol=1e-5)
    bare = bare_lr_check(c)
    assert metrics.coverage(depth > 0, c.gt_m) >= metrics.coverage(bare.keep, c.gt_m)
    assert metrics.abs_rel(depth, c.gt_m, depth > 0) <= metrics.abs_rel(bare.depth_m, c.gt_m, bare.keep) + ABSREL_MARGIN


def test_labeler_options_reject_bad_values():
    bad = [
        ({"unchecked_confidence": 1.5}, "sgbm.unchecked_confidence = 1.5: must be in [0, 1]"),
        ({"smooth_window": 4}, "sgbm.smooth_window = 4: must be odd and >= 3"),
        ({"relative_error": 0.0}, "sgbm.relative_error = 0.0: must be > 0"),
        ({"subpixel_px": -0.1}, "sgbm.subpixel_px = -0.1: must be >= 0"),
        ({"speckle_window_px": -1}, "sgbm.speckle_window_px = [-1, 2]: must be >= 0"),
        ({"uniqueness_ratio": 101}, "sgbm.uniqueness_ratio = 101: must be in [0, 100]"),
    ]
    from surgical3d.errors import OptionError

    for kwargs, message in bad:
        with pytest.raises(OptionError) as e:
            labelers.create("sgbm", **kwargs)
        assert str(e.value) == message


def test_search_range_is_cut_at_half_the_width():
    """Aloe at endoscope depth: 0.02 m is 586 px of disparity on a 641-px image (OpenCV cannot
    even allocate it); the search stops at W / 2 so both passes keep a field of view."""
    c = CASES["aloe-endoscope"]
    lab = labelers.create("sgbm")
    fx, doffs, W = float(c.K_left[0, 0]), float(c.K_left[0, 2] - c.K_right[0, 2]), c.left.shape[1]
    dmin, num = lab.disparity_range(fx, c.baseline_m, doffs)
    assert (dmin, num) == (-78, 672)
    assert lab.disparity_range(fx, c.baseline_m, doffs, W) == (-78, 384)  # -78 + 384 = 306 <= 320
    assert (dmin, num) == bare_range(c.K_left, c.K_right, c.baseline_m, 10**6)
    assert ours(c)[0].stats["disparity_range"] == [-78, 306]


# --------------------------------------------------------------------------------------------
# Rendered pairs: the same comparison on the quickstart scenes the pseudolabel tests use


@pytest.fixture(scope="module")
def rendered(renderer_factory, tmp_path_factory):
    from test_pseudolabel_helpers import BASELINE_M, render_pairs

    pairs = render_pairs(renderer_factory, tmp_path_factory.mktemp("sgbm-renders"))
    return [Case(f"render{i}", p.left, p.right, p.K, p.K, BASELINE_M, p.depth_m) for i, p in enumerate(pairs)]


def kept_abs_rel_at(
    depth_m: np.ndarray, confidence: np.ndarray, gt_m: np.ndarray, n: int, eligible: np.ndarray | None = None
) -> float:
    """AbsRel of the ``n`` most confident pixels with ground truth and an estimate (and, given
    ``eligible``, that the filter could keep: not masked, inside the depth range)."""
    has = (gt_m > 0) & (depth_m > 0)
    if eligible is not None:
        has &= eligible
    err = metrics.abs_rel_errors(depth_m, gt_m)[has]
    order = np.argsort(-confidence[has], kind="stable")
    return float(err[order[:n]].mean()) if n > 0 and has.any() else float("nan")


def test_default_sgbm_ranks_better_and_keeps_more_than_bare_on_renders(rendered):
    """Six rendered scenes (far tissue at 3-6 px of disparity, instruments, highlights). Over the
    six, the default keeps more pixels than the bare check, its sparsification area is smaller,
    and at the bare check's coverage its most confident pixels have a lower AbsRel, each by a
    clear margin (measured: coverage 1.32x, AUSE 0.77x, AbsRel 0.73x). On each scene it is never
    clearly worse: some scenes give both nearly the same (render3: coverage 0.50 against 0.50,
    AUSE 1.00x before the seamless textures and 1.02x after, so a strict per-scene order is a
    coin toss there). (Its own larger kept set may have a higher AbsRel than the bare one's:
    measured +3 % on render0 at 0.75 against 0.54 coverage; the price of the extra pixels.)"""
    rows = []
    for c in rendered:
        bare = bare_lr_check(c)
        label, keep = ours(c)
        common = (c.gt_m > 0) & (bare.depth_m > 0) & (label.depth_m > 0)
        eb = metrics.abs_rel_errors(bare.depth_m, c.gt_m)[common]
        eo = metrics.abs_rel_errors(label.depth_m, c.gt_m)[common]
        n = int(np.count_nonzero(bare.keep & (c.gt_m > 0)))
        row = {
            "cov": (metrics.coverage(keep, c.gt_m), metrics.coverage(bare.keep, c.gt_m)),
            "ause": (metrics.ause(eo, label.confidence[common]), metrics.ause(eb, bare.confidence[common])),
            "abs_rel": (
                kept_abs_rel_at(label.depth_m, label.confidence, c.gt_m, n, eligible(c, label.depth_m)),
                metrics.abs_rel(bare.depth_m, c.gt_m, bare.keep),
            ),
        }
        (co, cb), (ao, ab), (ro, rb) = row["cov"], row["ause"], row["abs_rel"]
        assert co >= 0.95 * cb and ao <= 1.05 * ab and ro <= 1.05 * rb, (c.name, row)
        rows.append(row)
    ours_, bare_ = (np.array([[r[k][i] for k in ("cov", "ause", "abs_rel")] for r in rows]) for i in (0, 1))
    assert ours_[:, 0].mean() > 1.15 * bare_[:, 0].mean(), rows
    assert ours_[:, 1].sum() < 0.85 * bare_[:, 1].sum(), rows
    assert ours_[:, 2].mean() < 0.85 * bare_[:, 2].mean(), rows


def test_kept_abs_rel_at_takes_the_most_confident_pixels():
    gt = np.array([[1.0, 1.0, 1.0, 0.0]])
    depth = np.array([[1.1, 1.3, 2.0, 1.0]])
    conf = np.array([[0.9, 0.5, 0.7, 1.0]])  # the last pixel has no ground truth
    assert kept_abs_rel_at(depth, conf, gt, 2) == pytest.approx((0.1 + 1.0) / 2)
    assert kept_abs_rel_at(depth, conf, gt, 1) == pytest.approx(0.1)
    assert kept_abs_rel_at(depth, conf, gt, 1, np.array([[False, True, True, True]])) == pytest.approx(1.0)


def test_outside_and_specular_masks_match_a_plain_computation():
    from surgical3d.pseudolabel.frames import outside_mask, specular_mask

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    rgb[5:9, 7:20] = 0  # outside the rectified image
    rgb[30, 40] = (255, 250, 240)  # one highlight: sum 745 >= 0.96 * 765
    rgb[31, 41] = (255, 255, 220)  # sum 730: not one
    np.testing.assert_array_equal(outside_mask(rgb), [[all(int(v) == 0 for v in p) for p in row] for row in rgb])
    plain = np.array([[sum(int(v) for v in p) >= 0.96 * 765 for p in row] for row in rgb])
    np.testing.assert_array_equal(specular_mask(rgb, grow_px=1), plain)
    grown = specular_mask(rgb, grow_px=3)
    ys, xs = np.nonzero(plain)
    expect = np.zeros_like(plain)
    for y, x in zip(ys, xs):
        expect[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2] = True
    np.testing.assert_array_equal(grown, expect)


def test_forward_warp_and_grid_median_match_plain_loops():
    from surgical3d.pseudolabel.labelers.sgbm import _forward_warp, _median_on_grid

    rng = np.random.default_rng(5)
    H, W = 7, 23
    dr = (rng.integers(-16, 9 * 16, (H, W)) / 16.0).astype(np.float32)
    valid = rng.random((H, W)) < 0.8
    expect = np.full((H, W), -np.inf, np.float32)
    for y in range(H):
        for x in range(W):
            xl = int(np.rint(x + dr[y, x]))
            if valid[y, x] and 0 <= xl < W:
                expect[y, xl] = max(expect[y, xl], dr[y, x])
    np.testing.assert_array_equal(_forward_warp(dr, valid), expect)

    delta = (rng.integers(0, 40, (H, W)) / 16.0).astype(np.float32)
    for where in (valid, valid & (rng.random((H, W)) < 0.5), np.eye(H, W, dtype=bool)[:, :W]):
        assert _median_on_grid(delta, where, 1.0 / 16.0) == float(np.median(delta[where]))
    assert _median_on_grid(delta, np.zeros((H, W), bool), 1.0 / 16.0) is None
    two = np.array([[0.0625, 0.25, 2.0]], np.float32)
    assert _median_on_grid(two, np.array([[True, True, False]]), 1.0 / 16.0) == 0.15625  # even: the mean of two
