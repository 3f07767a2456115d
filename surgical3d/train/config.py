"""``FinetuneConfig``: every option of a finetuning run (stored in RUN/config.json), and the
option files it loads from (``--config``; shipped ones in ``surgical3d/recipes/finetune/``). No
torch here, so the command line can build its flags from this dataclass without importing torch.

Two model families train through the same loop: the MASt3R-style geometry transformer (presets
``tiny``, ``dust3r-vitl-512-dpt``, ``mast3r-vitl-512``) and VGGT (presets ``vggt-*``). The
preset name picks the family; ``--freeze`` and the resolution rules depend on it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from ..errors import OptionError
from ..recipe import SHIPPED_RECIPES_DIR, load_config
from .augment import AugmentOptions

#: Shipped finetune option files: ``--config NAME`` finds ``NAME.toml`` here.
SHIPPED_FINETUNE_DIR = SHIPPED_RECIPES_DIR / "finetune"
#: What ``--freeze`` may name, per model family.
FREEZE_CHOICES = {"geometry": ("none", "encoder"), "vggt": ("none", "aggregator")}
#: The training size (W, H) when ``resolution`` is not given: the CPU-sized crop of the tiny
#: geometry runs, and VGGT's 518-pixel training width (4:3, both sides multiples of its patch 14).
DEFAULT_RESOLUTION = {"geometry": (64, 48), "vggt": (518, 392)}
#: Side that the training width and height must be multiples of.
RESOLUTION_MULTIPLE = {"geometry": 16, "vggt": 14}
_FAMILY_NAMES = {"geometry": "the MASt3R-style geometry transformer", "vggt": "VGGT"}


def model_family(preset: str) -> str:
    """'vggt' for the VGGT presets (``vggt-tiny``, ``vggt-1b``, any ``vggt-*``), else 'geometry'."""
    return "vggt" if preset.startswith("vggt") else "geometry"


@dataclass(frozen=True)
class FinetuneConfig:
    """Everything a run needs; stored in RUN/config.json. Steps count optimizer updates."""

    data: list[str]  # dataset directories (or shard files, globs), mixed by ``weights``
    out: str  # run directory: checkpoints, metrics.csv, config.json
    weights: list[float] | None = None  # mixing weights, one per --data
    preset: str = "tiny"  # tiny | dust3r-vitl-512-dpt | mast3r-vitl-512 | vggt-tiny | vggt-1b (picks the family)
    init: str | None = None  # checkpoint to start from (official .pth / model.pt, ours, or safetensors)
    resolution: tuple[int, int] | None = (
        None  # training crop (W, H): multiples of 16 (default 64x48); VGGT 14 (518x392)
    )
    steps: int = 100  # optimizer steps
    batch_size: int = 4  # pairs per batch
    accum_steps: int = 1  # gradient accumulation: batches per optimizer step
    lr: float = 1e-4  # peak learning rate
    min_lr: float = 1e-6  # end of the cosine decay
    warmup_steps: int = 10  # linear warm-up steps
    weight_decay: float = 0.05  # AdamW (not on biases and norms)
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW
    alpha: float = 0.2  # ConfLoss
    norm_mode: str = "?avg_dis"  # metric datasets keep their scale (MASt3R); avg_dis: scale-invariant (DUSt3R)
    depth_weight: float = 0.0  # weight of the scale-invariant log-depth term added to ConfLoss (train.depth_term)
    match_weight: float = 0.0  # MASt3R's matching loss on the descriptors (train.matching; MASt3R trains with 0.075)
    match_points: int = 1024  # ground-truth correspondences per pair for it
    freeze: str = "none"  # none | encoder (MASt3R-style) | aggregator (VGGT: train the camera, depth, point heads)
    eval_every: int = 50  # steps between held-out evaluations
    eval_batches: int = 8  # held-out batches per evaluation
    checkpoint_every: int = 50  # steps between checkpoints
    num_workers: int = 0  # DataLoader worker processes
    threads: int = 0  # torch CPU threads (0: torch's default; 1 is much faster on a loaded machine)
    seed: int = 0  # data order and initialisation
    device: str = "auto"  # auto | cpu | cuda
    amp: str = "auto"  # auto (bf16 on CUDA, none on CPU) | bf16 (CPU too) | none
    reset: bool = False  # start RUN over (delete its checkpoint and metrics) instead of resuming
    crop: str = "center"  # center | random: where the training crop window lies (K follows it)
    crop_zoom: tuple[float, float] = (
        1.0,
        1.0,
    )  # training crop window shrunk by a zoom from lo to hi (log-uniform; finer pixels, larger disparities)
    eval_resolution: tuple[int, int] | None = None  # held-out size (W, H), whole frames (default: the training size)
    swap_prob: float = 0.0  # probability that a training pair's right view becomes view 1
    hflip_prob: float = 0.0  # probability that a training pair is mirrored left-right (data.views.mirror_view)
    # Stereograms (surgical3d.train.stereogram): the pair repainted so that only disparity shows depth
    stereogram_steps: int = 0  # the first N optimizer steps train on stereograms of their batches only
    stereogram_prob: float = 0.0  # after those, the probability that a training pair is a stereogram
    # Sim-to-real augmentation of the training images (surgical3d.train.augment; 0 = off):
    aug_exposure_ev: float = 0.0  # exposure shift in [-ev, +ev] stops, clipped like a sensor
    aug_colour: float = 0.0  # contrast / saturation in [1-s, 1+s], white-balance gains in [1-s/4, 1+s/4]
    aug_blur_px: float = 0.0  # Gaussian blur sigma in [0, blur] pixels
    aug_noise: float = 0.0  # read-noise sigma in [0, noise] (image in [0, 1]), plus shot noise
    aug_jpeg_quality: int = 0  # JPEG round trip at a quality in [q, 95]; 0 = off
    aug_specular: float = 0.0  # mean number of saturated highlights added per view
    aug_relight: float = (
        0.0  # smooth illumination field, up to +-relight stops over the frame (brightness stops telling depth)
    )
    extra: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        if not self.data:
            raise OptionError("--data", self.data, "at least one dataset is needed")
        if self.weights is not None and len(self.weights) != len(self.data):
            raise OptionError("--weight", self.weights, f"give one weight per --data ({len(self.data)})")
        if self.weights is not None and not all(w > 0 and math.isfinite(w) for w in self.weights):
            raise OptionError("--weight", self.weights, "every weight must be a finite number > 0")
        family = model_family(self.preset)
        w, h = self.training_size()
        multiple = RESOLUTION_MULTIPLE[family]
        if w % multiple or h % multiple or w <= 0 or h <= 0:
            rule = f"width and height must be positive multiples of {multiple}"
            raise OptionError("--resolution", f"{w}x{h}", rule + (" (the VGGT patch)" if family == "vggt" else ""))
        for name in ("steps", "batch_size", "accum_steps", "eval_every", "checkpoint_every", "eval_batches"):
            if getattr(self, name) < 1:
                raise OptionError(f"--{name.replace('_', '-')}", getattr(self, name), "must be >= 1")
        choices = FREEZE_CHOICES[family]
        if self.freeze not in choices:
            other = [f for f, c in FREEZE_CHOICES.items() if self.freeze in c and f != family]
            hint = f" ('{self.freeze}' is for {_FAMILY_NAMES[other[0]]})" if other else ""
            raise OptionError(
                "--freeze",
                self.freeze,
                f"must be {' or '.join(repr(c) for c in choices)} for {_FAMILY_NAMES[family]} "
                f"(--preset {self.preset}){hint}",
            )
        if self.amp not in ("auto", "bf16", "none"):
            raise OptionError("--amp", self.amp, "must be 'auto', 'bf16' or 'none'")
        if self.device not in ("auto", "cpu", "cuda"):
            raise OptionError("--device", self.device, "must be 'auto', 'cpu' or 'cuda'")
        if self.threads < 0:
            raise OptionError("--threads", self.threads, "must be >= 0 (0: torch's default)")
        if self.crop not in ("center", "random"):
            raise OptionError("--crop", self.crop, "must be 'center' or 'random'")
        zoom = tuple(self.crop_zoom)
        if len(zoom) != 2 or not all(isinstance(z, int | float) and math.isfinite(z) and z >= 1 for z in zoom):
            raise OptionError("--crop-zoom", list(zoom), "must be [lo, hi], finite numbers >= 1")
        if zoom[0] > zoom[1]:
            raise OptionError("--crop-zoom", list(zoom), "lo must not exceed hi")
        if self.eval_resolution is not None:
            ew, eh = self.eval_resolution
            if ew % multiple or eh % multiple or ew <= 0 or eh <= 0:
                raise OptionError(
                    "--eval-resolution", f"{ew}x{eh}", f"width and height must be positive multiples of {multiple}"
                )
        if self.norm_mode.lstrip("?") not in ("avg_dis", "avg_log1p"):
            raise OptionError("--norm-mode", self.norm_mode, "must be [?]avg_dis or [?]avg_log1p")
        if not (isinstance(self.stereogram_steps, int) and self.stereogram_steps >= 0):
            raise OptionError("--stereogram-steps", self.stereogram_steps, "must be a whole number >= 0")
        for name in ("swap_prob", "hflip_prob", "stereogram_prob"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                raise OptionError(f"--{name.replace('_', '-')}", value, "must be a probability in [0, 1]")
        if self.match_points < 2:
            raise OptionError("--match-points", self.match_points, "must be >= 2 (a match needs negatives)")
        for name in ("alpha", "depth_weight", "match_weight"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise OptionError(f"--{name.replace('_', '-')}", value, "must be a finite number >= 0")
        self.augment_options().validate()

    def augment_options(self) -> AugmentOptions:
        """The ``aug_*`` fields as :class:`surgical3d.train.augment.AugmentOptions`."""
        return AugmentOptions(**{f.name: getattr(self, f"aug_{f.name}") for f in fields(AugmentOptions)})

    def training_size(self) -> tuple[int, int]:
        """``resolution``, or the family's default when it is not given."""
        size = self.resolution if self.resolution is not None else DEFAULT_RESOLUTION[model_family(self.preset)]
        return (int(size[0]), int(size[1]))

    def eval_size(self) -> tuple[int, int]:
        """``eval_resolution``, or the training size when it is not given."""
        size = self.eval_resolution if self.eval_resolution is not None else self.training_size()
        return (int(size[0]), int(size[1]))

    def resolved(self) -> FinetuneConfig:
        """The same options with the resolution filled in (what a run stores and compares)."""
        return replace(self, resolution=self.training_size())

    def stored(self) -> dict[str, Any]:
        """The configuration as RUN/config.json holds it (JSON values; ``reset`` left out)."""
        return {k: v for k, v in json.loads(json.dumps(asdict(self))).items() if k != "reset"}


def resolve_finetune_config(name_or_path: str | Path) -> Path:
    """An option file: ``name_or_path`` itself when it exists (or names a folder), else the
    shipped file of that name (``vggt_heads_cpu`` or ``vggt_heads_cpu.toml``), else the path as
    given (reading it fails with the shipped names listed)."""
    path = Path(name_or_path)
    if path.exists() or len(path.parts) != 1:
        return path
    shipped = shipped_finetune_configs().get(path.stem if path.suffix == ".toml" else path.name)
    return shipped if shipped is not None else path


def shipped_finetune_configs() -> dict[str, Path]:
    """Name -> file of every finetune option file shipped with the package."""
    return {p.stem: p for p in sorted(SHIPPED_FINETUNE_DIR.glob("*.toml"))}


def load_finetune_config(
    config: str | Path | None = None, overrides: list[str] | None = None, values: dict[str, Any] | None = None
) -> FinetuneConfig:
    """FinetuneConfig from its defaults < the TOML file ``config`` (a path or a shipped name;
    keys are the field names, unknown keys refused) < ``--set`` ``overrides`` < explicit flags
    (``values``). Errors are OptionError naming the file and key."""
    path = None if config is None else resolve_finetune_config(config)
    if path is not None and not path.is_file() and len(path.parts) == 1 and path.suffix in ("", ".toml"):
        names = sorted(shipped_finetune_configs())
        raise OptionError("--config", str(config), f"no such file or shipped finetune config (shipped: {names})")
    return load_config(FinetuneConfig, path, overrides, values)
