"""Shards → training: a torch dataset of DUSt3R / MASt3R stereo view pairs.

``StereoPairs(paths, split=..., resolution=...)`` is map-style (random access by index or by
shard, row group and row); ``StereoPairs(..., streaming=True)`` is a
:class:`StreamingStereoPairs` IterableDataset that splits work over DataLoader workers and
distributed ranks and resumes mid-epoch from ``state_dict()``. Items are ``(view1, view2)``
dicts with the keys DUSt3R / MASt3R training reads; both views' ``pts3d`` are in view 1's
camera frame (the left camera unless swapped). The default ``torch.utils.data.default_collate``
batches them.
"""

from .dataset import StereoPairs, StreamingStereoPairs, largest_remainder, shuffle_buffer_order
from .geometry import DUST3R_512, CropResize, parse_resolution, plan_crop, pointmap, resize_depth
from .index import ShardIndex, build_index, resolve_source
from .views import DUST3R_JITTER, ViewOptions, color_jitter, make_pair, rgb_u8

__all__ = [
    "DUST3R_512",
    "DUST3R_JITTER",
    "CropResize",
    "ShardIndex",
    "StereoPairs",
    "StreamingStereoPairs",
    "ViewOptions",
    "build_index",
    "color_jitter",
    "largest_remainder",
    "make_pair",
    "parse_resolution",
    "plan_crop",
    "pointmap",
    "resize_depth",
    "resolve_source",
    "rgb_u8",
    "shuffle_buffer_order",
]
