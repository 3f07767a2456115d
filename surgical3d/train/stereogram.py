"""Stereograms: training pairs whose only depth cue is the disparity between the two views.

A geometry transformer trained from scratch on renders learns monocular cues first (where
organs usually lie, how tissue looks near and far) and, at the budget of a CPU recipe, never
learns to match the two views: given view 1 as both views it predicts the same depth
(``benchmarks/train_error_sources.py``). Because the renders' geometry is exact, a pair can be
repainted so that only stereo explains its depth: a random texture is laid on the scene as a
projector at camera 1 would lay it — view 1 *is* the texture, and each pixel of view 2 takes the
texture at the projection of its own 3D point into view 1 (``pts3d`` of view 2, which is in view
1's frame, through view 1's intrinsics). Depth, point maps, masks, intrinsics and poses are
untouched, so the supervision is exactly that of the rendered pair; the picture no longer says
anything about depth except through the shift between the views. Pixels of view 2 with no
geometry, or whose point falls outside view 1, get an independent texture (no correspondence,
as for a surface the projector does not reach).

The texture is value noise summed over octaves of 2–16 pixels, per colour channel, normalised
per image: distinctive at every scale a 16-pixel patch sees. It is drawn from the caller's
``rng``, so a resumed run repaints the same pairs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Octave cell sizes (pixels) of the texture: from finer than a patch to a whole patch.
OCTAVES_PX = (2, 4, 8, 16)


def random_texture(batch: int, height: int, width: int, rng: np.random.Generator) -> Any:
    """(batch, 3, height, width) float32 in [-1, 1]: value noise over :data:`OCTAVES_PX`,
    each octave weighted by the square root of its cell size, normalised to zero mean and unit
    spread per image and channel, scaled by 0.35 and clipped."""
    import torch
    import torch.nn.functional as F

    tex = torch.zeros(batch, 3, height, width)
    for cell in OCTAVES_PX:
        grid = rng.random((batch, 3, height // cell + 2, width // cell + 2), dtype=np.float32)
        up = F.interpolate(torch.from_numpy(grid), size=(height, width), mode="bilinear", align_corners=False)
        tex += up * float(np.sqrt(cell))
    tex = (tex - tex.mean(dim=(2, 3), keepdim=True)) / tex.std(dim=(2, 3), keepdim=True).clamp_min(1e-6)
    return (tex * 0.35).clamp_(-1.0, 1.0)


def stereogram_images(v1: dict[str, Any], v2: dict[str, Any], rng: np.random.Generator) -> tuple[Any, Any]:
    """New ``img`` tensors (B, 3, H, W) in [-1, 1] for a batch of pairs (the loader's view
    dicts: ``img``, ``pts3d`` (B, H, W, 3) in view 1's frame, ``valid_mask``,
    ``camera_intrinsics`` (B, 3, 3)): view 1 a random texture, view 2 that texture seen through
    the pair's exact geometry. The inputs are not modified."""
    import torch
    import torch.nn.functional as F

    from .projection import project

    img = v1["img"]
    batch, _, height, width = img.shape
    tex1 = random_texture(batch, height, width, rng).to(img)
    tex2 = random_texture(batch, height, width, rng).to(img)  # where view 1 sees nothing of it
    u, v, ahead = project(v2["pts3d"], v1["camera_intrinsics"])
    # Pixel-centre convention: pixel (u, v) covers [u - 0.5, u + 0.5]; grid_sample's -1 / +1 are
    # the outer edges of the image with align_corners=False.
    grid = torch.stack([(u + 0.5) / width * 2 - 1, (v + 0.5) / height * 2 - 1], dim=-1)
    seen = v2["valid_mask"].bool() & ahead & (grid.abs() <= 1).all(dim=-1)
    warped = F.grid_sample(tex1, grid.to(img.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    out2 = torch.where(seen[:, None], warped, tex2)
    return tex1, out2
