"""``sgbm``: OpenCV semi-global matching with a left-right consistency check (no weights).

Both passes run on grey images: the left one and the mirrored pair (the right view's disparity).
A left pixel whose match both passes found is *checked*: Δ is the left-right disagreement in
pixels and ``c_lr = 1 / (1 + (Δ / τ)²)``, τ ``lr_tolerance_px`` (Δ = τ gives 0.5). A pixel that
only one pass can see gets ``c_lr = unchecked_confidence``: OpenCV leaves the left
``minDisparity + numDisparities`` columns of each pass without a disparity, so a left pixel in
that band (or one SGBM's filters rejected) takes the right pass's disparity forward-warped to it
(the nearer surface wins), and a left pixel whose match lies in the right pass's blind band keeps
its unchecked left disparity.
Measured on real Middlebury pairs, with SGBM's own uniqueness and speckle filters, these pixels
are nearly as accurate as the checked ones; without them a search range of a third of the image
width leaves a third of the pixels to the check.

Confidence ranks the expected *relative depth* error, which is what depth metrics (AbsRel) and
the pseudo-label filter care about: depth ∝ 1 / disparity, so a disparity error ε costs ε / d of
the depth. ε is estimated per pixel as ``sqrt(σ² + q² + Δ²)``: σ the standard deviation of the
matched disparities in a ``smooth_window``² window (disparity edges, noise), q
``subpixel_px`` (SGBM's sub-pixel floor) and Δ the left-right disagreement (0 unchecked), and

    confidence = c_lr · density / (1 + ε / (d · relative_error))

with density the matched fraction of the window and d the disparity: a checked pixel on a smooth,
densely matched surface has confidence 0.5 where its expected relative error is
``relative_error`` (6 %). Ranking by ε alone (in pixels) put far surfaces, whose few pixels of
disparity make every 1/16-px step a percent of depth, above near ones: on a rendered pair the
area under its sparsification curve was twice the bare check's (``benchmarks/sparsification.py``).
Pixels no pass matched have confidence 0. Depth is ``fx · baseline_m / (d - doffs)``.

The search covers ``min_depth_m``..``max_depth_m`` but never more than half the image width
(``minDisparity + numDisparities <= W / 2``): wider, the two passes' blind bands would meet.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...errors import OptionError
from . import Labeler, StereoLabel, register

_MODES = {"sgbm": 0, "hh": 1, "3way": 2, "hh4": 3}
_RIGHT_PASSES = ("full", "half")


def _forward_warp(dr: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Right-view disparities (H, W) moved to the left view (x_left = x_right + d); where two
    land on one pixel the larger (nearer) wins; -inf where none lands."""
    H, W = dr.shape
    target = np.arange(W, dtype=np.float32)[None, :] + dr
    np.rint(target, out=target)
    ok = valid & (target >= 0) & (target < W)
    flat = target.astype(np.int32)
    flat += np.arange(0, H * W, W, dtype=np.int32)[:, None]
    flat[~ok] = H * W  # a spare last element takes the pixels that land nowhere
    out = np.full(H * W + 1, -np.inf, np.float32)
    np.maximum.at(out, flat.ravel(), dr.ravel())
    return out[:-1].reshape(H, W)


def _median_on_grid(values: np.ndarray, where: np.ndarray, step: float) -> float | None:
    """``np.median(values[where])`` for values >= 0 on a grid of ``step`` (exact; a histogram
    instead of a sort)."""
    k = (values * (1.0 / step) + 0.5).astype(np.int32)
    top = int(k.max(initial=0)) + 1
    k[~where] = top
    counts = np.bincount(k.ravel(), minlength=top + 1)[:top]
    n = int(counts.sum())
    if n == 0:
        return None
    cum = np.cumsum(counts)
    lo = int(np.searchsorted(cum, (n - 1) // 2, side="right"))
    hi = int(np.searchsorted(cum, n // 2, side="right"))
    return (lo + hi) * step / 2


def _smoothness(disp: np.ndarray, matched: np.ndarray, win: int) -> tuple[np.ndarray, np.ndarray]:
    """(σ², density): the variance of the matched disparities in each ``win``² window and the
    matched fraction of it, (H, W) float32 each."""
    import cv2

    m = matched.astype(np.float32)
    d = disp * m
    k = (win, win)
    n = np.asarray(cv2.boxFilter(m, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT), np.float32)
    s = cv2.boxFilter(d, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    s2 = cv2.boxFilter(d * d, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    n1 = np.maximum(n, 1.0)
    mu = s / n1
    var = s2 / n1 - mu * mu
    np.maximum(var, 0.0, out=var)
    n *= 1.0 / float(win * win)
    return var, n


@register("sgbm")
class SGBMLabeler(Labeler):
    """Semi-global block matching (``cv2.StereoSGBM``). The disparity search covers depths
    ``min_depth_m``..``max_depth_m``; ``block_size`` is odd; ``p1, p2`` are the smoothness
    penalties per block pixel; ``mode``: 3way | sgbm | hh | hh4; ``uniqueness_ratio``,
    ``speckle_window_px`` and ``speckle_range_px`` are OpenCV's filters; ``right_pass``: 'full'
    matches the mirrored pair at full resolution for the consistency check, 'half' at half
    resolution (about 1/8 of the time, coarser check); ``lr_tolerance_px`` is τ;
    ``unchecked_confidence`` the ``c_lr`` of pixels only one pass sees (0: drop them);
    ``smooth_window`` is the window of σ and density, ``subpixel_px`` the disparity error floor
    q and ``relative_error`` the relative depth error at which a clean pixel's confidence is
    0.5 (module doc)."""

    def __init__(
        self,
        *,
        min_depth_m: float = 0.02,
        max_depth_m: float = 0.25,
        block_size: int = 7,
        p1: float = 8.0,
        p2: float = 32.0,
        mode: str = "3way",
        uniqueness_ratio: int = 5,
        speckle_window_px: int = 100,
        speckle_range_px: int = 2,
        right_pass: str = "full",
        lr_tolerance_px: float = 1.0,
        unchecked_confidence: float = 0.6,
        smooth_window: int = 5,
        subpixel_px: float = 0.05,
        relative_error: float = 0.06,
    ):
        if not 0 < min_depth_m < max_depth_m:
            raise OptionError("--depth-range-m", [min_depth_m, max_depth_m], "needs 0 < min < max")
        if block_size < 1 or block_size % 2 == 0:
            raise OptionError("sgbm.block_size", block_size, "must be odd and >= 1")
        if mode not in _MODES:
            raise OptionError("sgbm.mode", mode, f"must be one of {list(_MODES)}")
        if right_pass not in _RIGHT_PASSES:
            raise OptionError("--sgbm-right-pass", right_pass, f"must be one of {list(_RIGHT_PASSES)}")
        if not lr_tolerance_px > 0:
            raise OptionError("sgbm.lr_tolerance_px", lr_tolerance_px, "must be > 0")
        if not 0 <= uniqueness_ratio <= 100:
            raise OptionError("sgbm.uniqueness_ratio", uniqueness_ratio, "must be in [0, 100]")
        if speckle_window_px < 0 or speckle_range_px < 0:
            raise OptionError("sgbm.speckle_window_px", [speckle_window_px, speckle_range_px], "must be >= 0")
        if not 0 <= unchecked_confidence <= 1:
            raise OptionError("sgbm.unchecked_confidence", unchecked_confidence, "must be in [0, 1]")
        if smooth_window < 3 or smooth_window % 2 == 0:
            raise OptionError("sgbm.smooth_window", smooth_window, "must be odd and >= 3")
        if not subpixel_px >= 0:
            raise OptionError("sgbm.subpixel_px", subpixel_px, "must be >= 0")
        if not relative_error > 0:
            raise OptionError("sgbm.relative_error", relative_error, "must be > 0")
        self.opts: dict[str, Any] = {
            "min_depth_m": min_depth_m,
            "max_depth_m": max_depth_m,
            "block_size": block_size,
            "p1": p1,
            "p2": p2,
            "mode": mode,
            "uniqueness_ratio": uniqueness_ratio,
            "speckle_window_px": speckle_window_px,
            "speckle_range_px": speckle_range_px,
            "right_pass": right_pass,
            "lr_tolerance_px": lr_tolerance_px,
            "unchecked_confidence": unchecked_confidence,
            "smooth_window": smooth_window,
            "subpixel_px": subpixel_px,
            "relative_error": relative_error,
        }
        self._matchers: dict[tuple[int, int], Any] = {}
        self._rows: dict[tuple[int, int], np.ndarray] = {}  # remap's row coordinates per image size

    def params(self) -> dict[str, Any]:
        """Options and the OpenCV version."""
        import cv2

        return {**self.opts, "opencv": cv2.__version__}

    def disparity_range(
        self, fx: float, baseline_m: float, doffs: float = 0.0, width: int | None = None
    ) -> tuple[int, int]:
        """(minDisparity, numDisparities) covering the depth range, numDisparities a multiple of
        16; with ``width``, cut so that minDisparity + numDisparities <= width / 2."""
        lo = fx * baseline_m / self.opts["max_depth_m"] + doffs
        hi = fx * baseline_m / self.opts["min_depth_m"] + doffs
        dmin = math.floor(lo)
        num = max(16, math.ceil((hi - dmin) / 16) * 16)
        if width is not None:
            num = min(num, max(16, (width // 2 - dmin) // 16 * 16))
        return dmin, num

    def matcher(self, dmin: int, num: int):
        """A cached ``cv2.StereoSGBM`` for this disparity range (the labeler's settings)."""
        import cv2

        key = (dmin, num)
        if key not in self._matchers:
            bs = self.opts["block_size"]
            self._matchers[key] = cv2.StereoSGBM_create(  # type: ignore[attr-defined]
                minDisparity=dmin,
                numDisparities=num,
                blockSize=bs,
                P1=int(self.opts["p1"] * bs * bs),
                P2=int(self.opts["p2"] * bs * bs),
                disp12MaxDiff=-1,
                uniquenessRatio=self.opts["uniqueness_ratio"],
                speckleWindowSize=self.opts["speckle_window_px"],
                speckleRange=self.opts["speckle_range_px"],
                preFilterCap=63,
                mode=_MODES[self.opts["mode"]],
            )
        return self._matchers[key]

    def _right_disparity(self, gl: np.ndarray, gr: np.ndarray, dmin: int, num: int) -> tuple[np.ndarray, int, float]:
        """The right view's disparity (H, W) float32 from the mirrored pair, its smallest valid
        value and the consistency tolerance (doubled for the half-resolution pass)."""
        import cv2

        tau = float(self.opts["lr_tolerance_px"])
        if self.opts["right_pass"] == "full":
            dr = self.matcher(dmin, num).compute(np.ascontiguousarray(gr[:, ::-1]), np.ascontiguousarray(gl[:, ::-1]))
            out = dr[:, ::-1].astype(np.float32)
            out *= 1.0 / 16.0
            return out, dmin, tau
        H, W = gl.shape
        size = (W // 2, H // 2)
        lh, rh = (cv2.resize(x, size, interpolation=cv2.INTER_AREA) for x in (gl, gr))
        hmin = math.floor(dmin / 2)
        hnum = max(16, math.ceil((dmin + num - hmin * 2) / 32) * 16)
        drh = self.matcher(hmin, hnum).compute(np.ascontiguousarray(rh[:, ::-1]), np.ascontiguousarray(lh[:, ::-1]))
        drh = drh[:, ::-1].astype(np.float32) / 8.0  # half-resolution disparity, in full-resolution pixels
        return cv2.resize(drh, (W, H), interpolation=cv2.INTER_NEAREST), 2 * hmin, 2 * tau

    def label(
        self, left: np.ndarray, right: np.ndarray, K_left: np.ndarray, K_right: np.ndarray, baseline_m: float
    ) -> StereoLabel:
        """Both passes, consistency, smoothness → depth and confidence (see module doc)."""
        import cv2

        if left.shape != right.shape or left.ndim != 3:
            raise ValueError(f"left and right must both be (H, W, 3), got {left.shape} and {right.shape}")
        W = left.shape[1]
        fx = float(K_left[0, 0])
        doffs = float(K_left[0, 2] - K_right[0, 2])
        dmin, num = self.disparity_range(fx, baseline_m, doffs, W)
        gl = cv2.cvtColor(np.ascontiguousarray(left), cv2.COLOR_RGB2GRAY)
        gr = cv2.cvtColor(np.ascontiguousarray(right), cv2.COLOR_RGB2GRAY)
        dl = self.matcher(dmin, num).compute(gl, gr).astype(np.float32)
        dl *= 1.0 / 16.0
        dr, rmin, tau = self._right_disparity(gl, gr, dmin, num)
        left_ok, right_ok = dl >= dmin, dr >= rmin

        # the right disparity at each left pixel's match (nearest pixel; outside the image: none)
        H = left.shape[0]
        if (H, W) not in self._rows:
            self._rows[(H, W)] = np.repeat(np.arange(H, dtype=np.float32)[:, None], W, 1)
        match_x = np.arange(W, dtype=np.float32)[None, :] - dl
        dr_at = cv2.remap(dr, match_x, self._rows[(H, W)], cv2.INTER_NEAREST, borderValue=float(rmin - 1))
        checked = left_ok & (dr_at >= rmin)
        unchecked = ~checked
        delta = dl - dr_at
        np.abs(delta, out=delta)
        delta[unchecked] = 0.0
        warped = _forward_warp(dr, right_ok)
        from_right = ~left_ok & (warped > -np.inf)
        d = np.where(left_ok, dl, warped)
        matched = left_ok | from_right
        d[~matched] = 0.0
        disp = d - doffs
        good = matched & (disp > 0)
        bad = ~good

        # expected disparity error² = σ² + q² + Δ², relative depth error = sqrt of it / disparity
        err2, density = _smoothness(d, good, self.opts["smooth_window"])
        err2 += delta * delta
        err2 += float(self.opts["subpixel_px"]) ** 2
        disp[bad] = 1.0
        rel = np.sqrt(err2)
        rel /= disp * float(self.opts["relative_error"])
        rel += 1.0
        c_lr = delta / tau
        c_lr *= c_lr
        c_lr += 1.0
        np.divide(density, c_lr, out=c_lr)
        c_lr[unchecked] = density[unchecked] * float(self.opts["unchecked_confidence"])
        conf = c_lr
        conf /= rel
        conf[bad] = 0.0
        depth = np.float32(fx * baseline_m) / disp
        depth[bad] = 0.0
        both = checked & good
        n_both = int(np.count_nonzero(both))
        stats = {
            "disparity_range": [dmin, dmin + num],
            "matched_fraction": np.count_nonzero(good) / good.size,
            "checked_fraction": n_both / good.size,
            "median_lr_px": _median_on_grid(delta, both, 1.0 / 16.0),
        }
        return StereoLabel(depth, conf, None, stats)
