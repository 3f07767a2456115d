"""The VGGT family of the finetune loop: stereo pairs as 2-frame sequences, VGGT's losses,
``--freeze aggregator``, and checkpoints in the official plain state-dict layout.

**Input.** A pair is the sequence (left, right), as the vggt labeller feeds it: the views' images
mapped from [-1, 1] to [0, 1] (the model normalises them itself), at the run's resolution (W, H),
both multiples of the patch 14 (default 518 x 392, VGGT's training width).

**Freezing.** ``--freeze aggregator`` freezes the whole aggregator (the DINO patch embed, the
camera and register tokens, the frame and global blocks) and trains the camera, depth and point
heads; no gradient flows into the aggregator, so its activations are not kept for backward.

**Files.** ``RUN/checkpoint-last.pth`` is the plain state dict of the model (what the official
code, :func:`surgical3d.model.load_checkpoint` and ``pseudolabel --labeler vggt --checkpoint``
read). The optimizer state, step, data position, RNG state, and the trainable parameters sit
beside it in ``RUN/train-state.pth``, written first: a resume takes the frozen parameters from the
checkpoint and the trained ones from the training state, so a kill between the two writes still
resumes one consistent step.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointError
from ..model import VGGT, build_vggt, load_checkpoint, save_checkpoint
from .family import STATE_KEYS, EvalSums, ModelFamily, depth_metrics, missing_state, read_training_state
from .vggt_losses import loss_terms, term_counts, vggt_targets

#: The training state beside the plain checkpoint.
TRAIN_STATE = "train-state.pth"


def sequence_images(v1: dict[str, Any], v2: dict[str, Any]) -> torch.Tensor:
    """(B, 2, 3, H, W) in [0, 1]: frame 0 view 1 (left), frame 1 view 2, from the [-1, 1] ``img``."""
    return torch.stack([(v1["img"] + 1) / 2, (v2["img"] + 1) / 2], dim=1).clamp(0, 1)


def freeze_aggregator(model: VGGT) -> None:
    """Stop gradients into the aggregator (patch embed included); the heads stay trainable."""
    for p in model.aggregator.parameters():
        p.requires_grad_(False)


def _atomic_torch_save(obj: Any, path: Path) -> None:
    fd, tmp_name = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        torch.save(obj, tmp)
        os.chmod(tmp, 0o644)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class VGGTFamily(ModelFamily):
    """VGGT (presets ``vggt-tiny``, ``vggt-1b``, or ``--init`` a VGGT checkpoint) with the losses
    of :mod:`.vggt_losses` (confidence ``alpha`` from the run's options)."""

    run_files = (TRAIN_STATE,)

    def build(self) -> torch.nn.Module:
        cfg = self.cfg
        if cfg.init:
            model = load_checkpoint(cfg.init).model
            if not isinstance(model, VGGT):
                raise CheckpointError(
                    cfg.init,
                    f"holds a {type(model).__name__} model; --preset {cfg.preset} trains VGGT "
                    "(a MASt3R / DUSt3R checkpoint needs a geometry preset such as --preset tiny)",
                )
        else:
            model = build_vggt(cfg.preset)
        if cfg.freeze == "aggregator":
            freeze_aggregator(model)
        return model

    def _predict(self, model, v1, v2, autocast):
        with torch.autocast(**autocast):
            return model(sequence_images(v1, v2))

    def term_counts(self, v1, v2):
        return term_counts(vggt_targets(v1, v2))

    def loss_terms(self, model, v1, v2, autocast, seed=None):
        return loss_terms(self._predict(model, v1, v2, autocast), vggt_targets(v1, v2), self.cfg.alpha)

    def eval_batch(self, model, v1, v2, autocast):
        """Loss; AbsRel and δ<1.25 of frame 0's depth (median scaled); point error in metres of
        ``world_points`` times the ground truth's scene scale (VGGT predicts in normalised units)."""
        pred = self._predict(model, v1, v2, autocast)
        targets = vggt_targets(v1, v2)
        loss = float(sum(loss_terms(pred, targets, self.cfg.alpha)))
        a = d = err = 0.0
        n = px = 0
        if "depth" in pred:
            a, d, n = depth_metrics(pred["depth"][:, 0, ..., 0].float(), v1["depthmap"].float(), targets.valid[:, 0])
        if "world_points" in pred:
            metric = pred["world_points"].float() * targets.scale.reshape(-1, 1, 1, 1, 1)
            gt = torch.stack([v1["pts3d"].float(), v2["pts3d"].float()], dim=1)
            err = float((metric - gt).norm(dim=-1)[targets.valid].sum())
            px = int(targets.valid.sum())
        return EvalSums(loss, a, d, n, err, px)

    def save(self, path, model, extra):
        trainable = {n: p.detach().cpu() for n, p in model.named_parameters() if p.requires_grad}
        _atomic_torch_save({**extra, "trainable": trainable}, path.parent / TRAIN_STATE)
        save_checkpoint(model, path)

    def read_resume(self, path):
        side = path.parent / TRAIN_STATE
        if not side.is_file():
            raise CheckpointError(
                path,
                f"holds no training state (no {TRAIN_STATE} beside it); use --reset to start again or another --out",
            )
        state = read_training_state(side)
        missing_state(state, (*(k for k in STATE_KEYS if k != "model"), "trainable"), side)
        weights = read_training_state(path)
        if not all(isinstance(v, torch.Tensor) for v in weights.values()) or not weights:
            raise CheckpointError(path, "cannot resume from it: not a VGGT state dict; use --reset to start again")
        state["model"] = {**weights, **state.pop("trainable")}
        return state
