"""What the finetune loop needs of a model family, and the MASt3R-style geometry transformer's.

A :class:`ModelFamily` builds (and freezes) the model, turns a batch of (view1, view2) into
loss terms, adds a batch to the held-out sums, and writes / reads the run's checkpoint. The loop
(:mod:`.trainer`) is the same for every family; ``trainer.family_for(cfg)`` picks one by the preset.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..errors import CheckpointError, OptionError
from ..model import GeometryTransformer, build, load_checkpoint, save_checkpoint
from ..model.checkpoint import canonicalize_state_dict
from .config import FinetuneConfig
from .depth_term import WithDepthTerm
from .losses import ConfLoss, Regr3D, l21
from .matching import ConfMatchingLoss, match_counts

log = logging.getLogger(__name__)

#: Keys every training state holds.
STATE_KEYS = ("model", "optimizer", "step", "data", "torch_rng")


@dataclass
class EvalSums:
    """Held-out sums of one batch: loss, AbsRel and δ<1.25 over images (median scaled), image
    count, point error (metres) over valid pixels, and pixel count."""

    loss: float
    abs_rel: float
    delta1: float
    images: int
    pts_err_m: float
    pixels: int


def depth_metrics(pred_depth: Tensor, gt_depth: Tensor, valid: Tensor) -> tuple[float, float, int]:
    """Sums of AbsRel and δ<1.25 over images after per-image median scaling, and image count.
    pred_depth, gt_depth: (B, H, W); valid: (B, H, W) bool."""
    abs_rel = delta = 0.0
    n = 0
    for p, g, v in zip(pred_depth, gt_depth, valid, strict=True):
        v = v & (g > 0) & torch.isfinite(p) & (p > 0)
        if int(v.sum()) < 10:
            continue
        p, g = p[v].double(), g[v].double()
        p = p * (g.median() / p.median())
        abs_rel += float(((p - g).abs() / g).mean())
        delta += float((torch.maximum(p / g, g / p) < 1.25).double().mean())
        n += 1
    return abs_rel, delta, n


def read_training_state(path: Path) -> dict[str, Any]:
    """The dict a torch file of training state holds ({} for any other object); CheckpointError
    naming ``path`` when it is not a readable torch file."""
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # arbitrary bytes make the unpickler fail in arbitrary ways
        reason = f"not a readable torch checkpoint ({type(err).__name__})"
        raise CheckpointError(path, f"cannot resume from it: {reason}; use --reset to start again") from err
    if not isinstance(state, dict):
        state = {}
    return state


def missing_state(state: dict[str, Any], keys: tuple[str, ...], path: Path) -> None:
    """CheckpointError naming ``path`` when ``state`` lacks any of ``keys``."""
    missing = [k for k in keys if k not in state]
    if missing:
        raise CheckpointError(
            path, f"holds no training state (no {', '.join(missing)}); use --reset to start again or another --out"
        )


class ModelFamily:
    """The model-family side of the finetune loop (see the module docstring)."""

    #: Files in RUN besides checkpoint-last.pth, metrics.csv and config.json that this family writes.
    run_files: tuple[str, ...] = ()

    def __init__(self, cfg: FinetuneConfig):
        self.cfg = cfg

    def build(self) -> torch.nn.Module:
        """The model to train: ``cfg.init`` loaded, or ``cfg.preset`` initialised; frozen per ``cfg.freeze``."""
        raise NotImplementedError

    def term_counts(self, v1: dict[str, Any], v2: dict[str, Any]) -> list[int]:
        """What each loss term of this batch averages over (from the ground truth only)."""
        raise NotImplementedError

    def loss_terms(
        self, model, v1: dict[str, Any], v2: dict[str, Any], autocast: dict[str, Any], seed: int | None = None
    ) -> list[Tensor]:
        """The loss terms of a batch (scalars, each a mean over its :meth:`term_counts`); the loss is
        their sum. ``seed``: for terms that draw at random (the trainer passes one per step and
        micro-batch, so a resumed run draws the same); None: torch's global generator."""
        raise NotImplementedError

    def eval_batch(self, model, v1: dict[str, Any], v2: dict[str, Any], autocast: dict[str, Any]) -> EvalSums:
        """The held-out sums of one batch (under no_grad, eval mode)."""
        raise NotImplementedError

    def save(self, path: Path, model, extra: dict[str, Any]) -> None:
        """Write RUN's checkpoint ``path`` with the training state ``extra``."""
        raise NotImplementedError

    def read_resume(self, path: Path) -> dict[str, Any]:
        """The training state (:data:`STATE_KEYS`, ``model`` a full state dict) of the run whose
        checkpoint is ``path``; CheckpointError when it holds none."""
        raise NotImplementedError

    def load_model_state(self, model, state: dict[str, Tensor]) -> None:
        """Put a resumed ``state['model']`` into ``model``."""
        model.load_state_dict(state, strict=True)


class GeometryFamily(ModelFamily):
    """The MASt3R-style geometry transformer: ConfLoss(Regr3D(L21, norm_mode)) (plus
    ``depth_weight`` times the log-depth shape term of :mod:`.depth_term`), checkpoints in
    the official MASt3R ``.pth`` layout with the optimizer state in the same file."""

    def __init__(self, cfg: FinetuneConfig):
        super().__init__(cfg)
        conf_loss = ConfLoss(Regr3D(l21, norm_mode=cfg.norm_mode), alpha=cfg.alpha)
        self.criterion = WithDepthTerm(conf_loss, cfg.depth_weight) if cfg.depth_weight else conf_loss
        self.matching = ConfMatchingLoss(cfg.match_points) if cfg.match_weight > 0 else None

    def build(self) -> torch.nn.Module:
        model = self._build()
        self._check_matching(model)
        return model

    def _build(self) -> torch.nn.Module:
        cfg = self.cfg
        if not cfg.init:
            return build(cfg.preset, freeze=cfg.freeze)
        loaded = load_checkpoint(cfg.init)
        model = loaded.model
        if not isinstance(model, GeometryTransformer):
            raise CheckpointError(
                cfg.init,
                f"holds a {type(model).__name__} model; finetune trains the DUSt3R/MASt3R geometry transformer "
                "(a VGGT checkpoint needs --preset vggt-tiny or vggt-1b)",
            )
        if loaded.missing_keys:
            log.warning(
                "%s: %d missing keys (initialised randomly), e.g. %s",
                cfg.init,
                len(loaded.missing_keys),
                loaded.missing_keys[:3],
            )
        if cfg.freeze != "none":
            model._apply_freeze(cfg.freeze)
        return model

    def _check_matching(self, model) -> None:
        if self.matching is not None and not model.config.local_feat_dim:
            raise OptionError(
                "--match-weight",
                self.cfg.match_weight,
                f"needs a MASt3R model with local descriptors (output_mode pts3d+desc<N>); "
                f"this one has output_mode {model.config.output_mode!r}",
            )

    def term_counts(self, v1, v2):
        m1, m2 = self.criterion.pixel_loss.reduction_masks(v1, v2)
        counts = [int(m1.sum()), int(m2.sum())]
        if self.matching is not None:
            counts.append(sum(match_counts(v1, v2, self.matching.n)))
        return counts

    def loss_terms(self, model, v1, v2, autocast, seed=None):
        with torch.autocast(**autocast):
            r1, r2 = model(v1, v2)
        c1, c2, _ = self.criterion.view_terms(v1, v2, r1, r2)
        if self.matching is None:
            return [c1, c2]
        generator = None if seed is None else torch.Generator().manual_seed(seed)
        return [c1, c2, self.cfg.match_weight * self.matching(v1, v2, r1, r2, generator)]

    def eval_batch(self, model, v1, v2, autocast):
        with torch.autocast(**autocast):
            r1, r2 = model(v1, v2)
        loss = float(self.criterion(v1, v2, r1, r2)[0])
        a, d, n = depth_metrics(r1["pts3d"][..., 2].float(), v1["depthmap"].float(), v1["valid_mask"].bool())
        err, px = 0.0, 0
        for pred, gt in ((r1["pts3d"], v1), (r2["pts3d_in_other_view"], v2)):
            m = gt["valid_mask"].bool()
            err += float((pred.float() - gt["pts3d"].float()).norm(dim=-1)[m].sum())
            px += int(m.sum())
        return EvalSums(loss, a, d, n, err, px)

    def save(self, path, model, extra):
        save_checkpoint(model, path, extra=extra)

    def read_resume(self, path):
        state = read_training_state(path)
        missing_state(state, STATE_KEYS, path)
        return state

    def load_model_state(self, model, state):
        model.load_state_dict(canonicalize_state_dict(state), strict=False)
