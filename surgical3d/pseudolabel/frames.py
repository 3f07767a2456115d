"""Reading stereo frames from real recordings: stereo layouts, frame counts and truncation,
frame sampling, blur and near-duplicate tests, specular and instrument masks.

Layouts (docs/DOMAIN.md §2): ``stacked`` (left on top, right below: SCARED, StereoMIS),
``side-by-side`` (left half, right half: Hamlyn ``stereo.avi``), ``interlaced`` (even rows
left, odd rows right), ``separate`` (a left and a right video) and ``pairs`` (folders of left
and right images).
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import OptionError, VideoError

log = logging.getLogger(__name__)

FRAME_LAYOUTS = ("stacked", "side-by-side", "interlaced")
LAYOUTS = (*FRAME_LAYOUTS, "separate", "pairs")
_ALIASES = {"vertical": "stacked", "top-bottom": "stacked", "horizontal": "side-by-side", "sbs": "side-by-side"}
MASKS = ("specular", "instruments")


def canonical_layout(name: str | None) -> str | None:
    """``name`` or its alias as one of LAYOUTS (None stays None: detect it)."""
    if name is None or name == "auto":
        return None
    name = _ALIASES.get(name, name)
    if name not in LAYOUTS:
        raise OptionError("--layout", name, f"unknown layout (known: auto, {', '.join(LAYOUTS)})")
    return name


@dataclass(frozen=True)
class StereoSource:
    """One recording. ``kind``: 'video' (both eyes in each frame), 'video-pair' (left and right
    files) or 'pairs' (left and right image folders); ``paths``: its file(s) or folders;
    ``key``: a stable name unique in the dataset (also its ``scene_id``)."""

    key: str
    kind: str
    paths: tuple[Path, ...]
    relpath: str

    @property
    def path(self) -> Path:
        """The file or folder that names this source in messages."""
        return self.paths[0]


# --------------------------------------------------------------------------------------------
# Layout


def split_frame(frame: np.ndarray, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) frame holding both eyes → left, right (each (H/2, W, 3) or (H, W/2, 3))."""
    H, W = frame.shape[:2]
    if layout == "stacked":
        h = H // 2
        return frame[:h], frame[h : 2 * h]
    if layout == "side-by-side":
        w = W // 2
        return frame[:, :w], frame[:, w : 2 * w]
    if layout == "interlaced":
        h = H // 2
        return np.ascontiguousarray(frame[0 : 2 * h : 2]), np.ascontiguousarray(frame[1 : 2 * h : 2])
    raise ValueError(f"not a single-frame layout: {layout}")


def _halves_similarity(a: np.ndarray, b: np.ndarray, max_shift: int = 16) -> float:
    """Best normalised correlation of two grey images over horizontal shifts up to 1/6 of the
    width (disparities of close-range endoscopy), on their detail (each minus its blur): the
    endoscope light's smooth falloff, which any two halves of one image share, must not pass
    for a stereo pair."""
    import cv2

    a = cv2.resize(a, (96, 64), interpolation=cv2.INTER_AREA).astype(np.float32)
    b = cv2.resize(b, (96, 64), interpolation=cv2.INTER_AREA).astype(np.float32)
    a = a - cv2.GaussianBlur(a, (0, 0), 4.0)
    b = b - cv2.GaussianBlur(b, (0, 0), 4.0)
    best = -1.0
    for s in range(-max_shift, max_shift + 1):
        x = a[:, max(0, s) : 96 + min(0, s)]
        y = b[:, max(0, -s) : 96 - max(0, s)]
        x, y = x - x.mean(), y - y.mean()
        den = float(np.sqrt((x * x).sum() * (y * y).sum()))
        if den > 0:
            best = max(best, float((x * y).sum()) / den)
    return best


def detect_layout(frame: np.ndarray, path: Path) -> str:
    """Guess a single video's stereo layout from one (H, W, 3) frame.

    Interlaced rows differ more from their neighbours than from the row two below; otherwise the
    two halves (top / bottom or left / right) that look alike up to a small horizontal shift win.
    Raises VideoError when no layout fits.
    """
    import cv2

    g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float32)
    H, W = g.shape
    if H >= 8:
        adj = float(np.abs(g[0:-1:2] - g[1::2][: len(g[0:-1:2])]).mean())
        two = float(np.abs(g[0:-2:2] - g[2::2][: len(g[0:-2:2])]).mean())
        if adj > 1.5 * two + 1.0:
            return "interlaced"
    scores = {
        "stacked": _halves_similarity(g[: H // 2], g[H // 2 : 2 * (H // 2)]),
        "side-by-side": _halves_similarity(g[:, : W // 2], g[:, W // 2 : 2 * (W // 2)]),
    }
    best = max(scores, key=lambda k: scores[k])
    log.debug("%s: layout scores %s", path, scores)
    if scores[best] < 0.6:
        raise VideoError(
            path, f"cannot tell the stereo layout of a {W}x{H} video; pass --layout {'|'.join(FRAME_LAYOUTS)}"
        )
    return best


# --------------------------------------------------------------------------------------------
# Readers


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _open_capture(path: Path):
    import cv2

    # FFmpeg writes its decoder complaints straight to fd 2, past logging; the damage they
    # describe comes back as a VideoError instead. Read at FFmpeg's first use; a user's value wins.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    if not path.is_file():
        raise VideoError(path, "no such file")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(path, "cannot open: not a video OpenCV can read")
    return cap


def count_frames(path: Path) -> tuple[int, float | None]:
    """Frames that really decode in a video, and its frame rate (None if unknown).

    Raises VideoError for a file that does not open, holds no frame, or decodes fewer frames
    than its header promises (truncated).
    """
    import cv2

    cap = _open_capture(path)
    try:
        header = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
        n = 0
        while cap.grab():
            n += 1
    finally:
        cap.release()
    if n == 0:
        raise VideoError(path, "no frames: empty, or not a video")
    if header > 0 and n + max(1, header // 100) <= header:
        raise VideoError(path, f"truncated: only {n} of the {header} frames in its header decode", frame=n)
    return n, fps


def _list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


_DIGITS = re.compile(r"\d+")
#: How many unmatched or clashing names an error lists.
SHOW_NAMES = 3


def frame_key(path: Path) -> int | str:
    """What pairs a left image with a right one: the last number in its stem (``000012.png``,
    ``left_12.png`` and ``frame12_R.png`` are all frame 12), or the whole stem if it has none."""
    numbers = _DIGITS.findall(path.stem)
    return int(numbers[-1]) if numbers else path.stem.lower()


def _keyed(folder: Path, images: list[Path]) -> dict[int | str, Path]:
    keyed: dict[int | str, Path] = {}
    for img in images:
        other = keyed.setdefault(frame_key(img), img)
        if other is not img:
            raise VideoError(folder, f"{other.name} and {img.name} are both frame {frame_key(img)}")
    return keyed


def pair_images(left_dir: Path, right_dir: Path) -> list[tuple[Path, Path]]:
    """Left and right images of two folders paired by frame number (:func:`frame_key`), in the
    sorted order of the left names. Raises VideoError naming the left folder when a folder is
    empty, two images of one folder share a frame number, or a frame lacks its other eye (the
    first unmatched names are listed)."""
    lefts, rights = _list_images(left_dir), _list_images(right_dir)
    if not lefts:
        raise VideoError(left_dir, "no images")
    lk, rk = _keyed(left_dir, lefts), _keyed(right_dir, rights)
    unmatched = sorted(
        [f"{left_dir.name}/{p.name}" for k, p in lk.items() if k not in rk]
        + [f"{right_dir.name}/{p.name}" for k, p in rk.items() if k not in lk]
    )
    if unmatched:
        more = f" and {len(unmatched) - SHOW_NAMES} more" if len(unmatched) > SHOW_NAMES else ""
        raise VideoError(
            left_dir,
            f"frames without the other eye's image (paired by frame number): {', '.join(unmatched[:SHOW_NAMES])}{more}",
        )
    return [(p, rk[frame_key(p)]) for p in lefts]


def _read_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise VideoError(path, "cannot decode image")
    return np.ascontiguousarray(img[..., ::-1])


@dataclass
class OpenedSource:
    """A source checked and ready to read: ``count`` frames at ``fps`` (None: unknown) in
    ``layout``, ``size`` = (W, H) per eye."""

    source: StereoSource
    layout: str
    count: int
    fps: float | None
    size: tuple[int, int]
    images: list[tuple[Path, Path]] | None = None  # 'pairs': the (left, right) image files

    def _checked(self, i: int, left: np.ndarray, right: np.ndarray, paths: tuple[Path, Path]) -> None:
        """Raise VideoError naming the file and frame when a pair's size is not the recording's."""
        W, H = self.size
        for eye, img, path in (("left", left, paths[0]), ("right", right, paths[1])):
            if img.shape[:2] != (H, W):
                raise VideoError(
                    path,
                    f"{eye} image is {img.shape[1]}x{img.shape[0]} but the recording's frames are {W}x{H}",
                    frame=i,
                )

    def frames(self, indices: list[int]) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """Yield (frame index, left (H, W, 3) uint8 RGB, right) for sorted ``indices``.

        Raises VideoError naming the file and frame where decoding stops early.
        """
        wanted = set(indices)
        if not wanted:
            return
        last = max(wanted)
        src = self.source
        if src.kind == "pairs":
            images = self.images if self.images is not None else pair_images(*src.paths[:2])
            for i in sorted(wanted):
                left, right = _read_image(images[i][0]), _read_image(images[i][1])
                self._checked(i, left, right, images[i])
                yield i, left, right
            return
        caps = [_open_capture(p) for p in src.paths]
        try:
            for i in range(last + 1):
                if i in wanted:
                    got = [c.read() for c in caps]
                    if not all(ok for ok, _ in got):
                        bad = src.paths[[ok for ok, _ in got].index(False)]
                        raise VideoError(bad, "decoding stopped early (truncated or corrupt)", frame=i)
                    imgs = [np.ascontiguousarray(f[..., ::-1]) for _, f in got]
                    if src.kind == "video":
                        left, right = split_frame(imgs[0], self.layout)
                    else:
                        left, right = imgs
                    self._checked(i, left, right, (src.paths[0], src.paths[-1]))
                    yield i, left, right
                elif not all(c.grab() for c in caps):
                    raise VideoError(src.path, "decoding stopped early (truncated or corrupt)", frame=i)
        finally:
            for c in caps:
                c.release()


def open_source(src: StereoSource, layout: str | None = None) -> OpenedSource:
    """Check a source (frame counts, left / right agreement, layout) without labelling it;
    image folders pair by frame number (:func:`pair_images`).

    ``layout`` forces the layout of a single video (None: detect it from the first frame).
    Raises VideoError naming the file for every defect.
    """
    if src.kind == "pairs":
        images = pair_images(src.paths[0], src.paths[1])
        first_l, first_r = _read_image(images[0][0]), _read_image(images[0][1])
        if first_l.shape != first_r.shape:
            raise VideoError(
                images[0][1],
                f"right image is {first_r.shape[1]}x{first_r.shape[0]}, left {first_l.shape[1]}x{first_l.shape[0]}",
            )
        return OpenedSource(src, "pairs", len(images), None, (first_l.shape[1], first_l.shape[0]), images)
    counts = [count_frames(p) for p in src.paths]
    n, fps = counts[0]
    first = [_first_frame(p) for p in src.paths]
    if src.kind == "video-pair":
        if counts[0][0] != counts[1][0]:
            raise VideoError(src.paths[0], f"left has {counts[0][0]} frames but {src.paths[1].name} has {counts[1][0]}")
        if first[0].shape != first[1].shape:
            raise VideoError(
                src.paths[1],
                f"right frames are {first[1].shape[1]}x{first[1].shape[0]}, left "
                f"{first[0].shape[1]}x{first[0].shape[0]}",
            )
        return OpenedSource(src, "separate", n, fps, (first[0].shape[1], first[0].shape[0]))
    lay = layout if layout not in (None, "separate", "pairs") else None
    if layout in ("separate", "pairs"):
        raise VideoError(src.path, f"--layout {layout} needs a left and a right file, but this is one video")
    lay = lay or detect_layout(first[0], src.path)
    left, _ = split_frame(first[0], lay)
    return OpenedSource(src, lay, n, fps, (left.shape[1], left.shape[0]))


def _first_frame(path: Path) -> np.ndarray:
    cap = _open_capture(path)
    try:
        ok, frame = cap.read()
    finally:
        cap.release()
    if not ok:
        raise VideoError(path, "no frames: empty, or not a video", frame=0)
    return np.ascontiguousarray(frame[..., ::-1])


# --------------------------------------------------------------------------------------------
# Selection and masks


def sample_indices(
    count: int,
    fps: float | None,
    *,
    every: int = 1,
    per_second: float | None = None,
    start: int = 0,
    max_frames: int | None = None,
    path: Path | None = None,
) -> list[int]:
    """Candidate frame indices: every ``every``-th frame from ``start``, or ``per_second``
    frames per second of video (needs a frame rate); at most ``max_frames``."""
    if per_second is not None:
        if not fps:
            raise VideoError(
                path or "?", "has no frame rate (image folders have none); use --every instead of --per-second"
            )
        step = max(1, round(fps / per_second))
    else:
        step = every
    idx = list(range(start, count, step))
    return idx[:max_frames] if max_frames is not None else idx


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image (H, W, 3) uint8: low means blurry."""
    import cv2

    return float(cv2.Laplacian(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())


def thumbnail(rgb: np.ndarray) -> np.ndarray:
    """A 64-pixel-wide grey float32 thumbnail for near-duplicate tests."""
    import cv2

    h = max(1, round(64 * rgb.shape[0] / rgb.shape[1]))
    return cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (64, h), interpolation=cv2.INTER_AREA).astype(np.float32)


def specular_mask(rgb: np.ndarray, level: float = 0.96, grow_px: int = 11) -> np.ndarray:
    """(H, W) bool, True on specular highlights: sum(RGB) >= level·3·255, grown by a
    ``grow_px`` square (the filter robust-pose-estimator uses; docs/DOMAIN.md §3)."""
    import cv2

    total: np.ndarray = rgb[..., 0].astype(np.uint16)  # three strided adds: 3x faster than a sum over the last axis
    total += rgb[..., 1]
    total += rgb[..., 2]
    m: np.ndarray = (total >= level * 3 * 255).astype(np.uint8)
    if grow_px > 1 and m.any():
        m = cv2.dilate(m, np.ones((grow_px, grow_px), np.uint8))
    return m.astype(bool)


def instrument_mask(
    rgb: np.ndarray, max_saturation: float = 0.25, min_value: float = 0.04, grow_px: int = 5
) -> np.ndarray:
    """(H, W) bool, True on likely instruments: a heuristic for grey metal and black shafts
    among reddish tissue (HSV saturation below ``max_saturation``), cleaned by an opening and
    grown by ``grow_px``. Use real instrument masks where a dataset ships them."""
    import cv2

    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    m: np.ndarray = ((hsv[..., 1] < max_saturation * 255) & (hsv[..., 2] >= min_value * 255)) | (
        hsv[..., 2] < min_value * 255
    )
    m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    if grow_px > 1 and m.any():
        m = cv2.dilate(m, np.ones((grow_px, grow_px), np.uint8))
    return m.astype(bool)


def outside_mask(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool, True where all three channels are 0: outside a rectified image."""
    return ~(rgb[..., 0] | rgb[..., 1] | rgb[..., 2]).astype(bool)


def exclusion_mask(rgb: np.ndarray, masks: tuple[str, ...], *, outside: bool = False) -> np.ndarray:
    """Union of the named masks (see MASKS) on a rectified left image, and with ``outside`` the
    pixels outside the rectified image (:func:`outside_mask`): (H, W) bool, True = drop."""
    out = outside_mask(rgb) if outside else np.zeros(rgb.shape[:2], bool)
    for name in masks:
        if name == "specular":
            out |= specular_mask(rgb)
        elif name == "instruments":
            out |= instrument_mask(rgb)
        else:
            raise OptionError("--mask", name, f"unknown mask (known: {', '.join(MASKS)})")
    return out
