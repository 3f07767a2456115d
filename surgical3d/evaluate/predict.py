"""A geometry model's prediction for one stereo pair, as ``evaluate`` and ``view`` both make it.

:func:`load_model` takes a model or anything :func:`surgical3d.model.load_checkpoint` reads;
:func:`predict_pair` runs it on a ``(view1, view2)`` pair of :class:`surgical3d.data.StereoPairs`
(batch of one, no gradients) and returns both point maps in view 1's camera frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def load_model(model_or_checkpoint: Any, device: str = "cpu") -> tuple[Any, str | None]:
    """(model on ``device`` in eval mode, the checkpoint path or None): a checkpoint path is
    loaded with :func:`surgical3d.model.load_checkpoint` (CheckpointError if unreadable); a
    model is moved as is."""
    from ..model import load_checkpoint

    if isinstance(model_or_checkpoint, str | Path):
        net, checkpoint = load_checkpoint(model_or_checkpoint, device).model, str(model_or_checkpoint)
    else:
        net, checkpoint = model_or_checkpoint.to(device), None
    net.eval()
    return net, checkpoint


def predict_pair(
    net: Any, view1: dict[str, Any], view2: dict[str, Any], device: str = "cpu"
) -> tuple[np.ndarray, np.ndarray]:
    """(pts1, pts2): the model's point maps (H, W, 3) float32 of view 1 (``pts3d``) and view 2
    (``pts3d_in_other_view``), both in view 1's camera frame, in the model's units (metres for
    a metric model); view 1's depth is ``pts1[..., 2]``."""
    import torch

    batch = [
        {"img": v["img"][None].to(device), "true_shape": torch.as_tensor(v["true_shape"])[None].to(device)}
        for v in (view1, view2)
    ]
    with torch.no_grad():
        r1, r2 = net(batch[0], batch[1])
    return r1["pts3d"][0].float().cpu().numpy(), r2["pts3d_in_other_view"][0].float().cpu().numpy()
