"""Looking at a dataset in 3D: rows of any dataset (and a model's prediction) as a Rerun recording.

``view_dataset(data, out, rows=..., model=...)`` (:mod:`.recording`) writes an ``.rrd`` file that
``rerun FILE`` opens: both cameras with their poses and intrinsics, the images, the depth images
and depth as world-frame point clouds coloured by the image, and, with a model, its prediction
beside the ground truth. Needs the ``view`` extra (``pip install 'surgical3d[view]'``).
"""

from .recording import DEFAULT_MAX_POINTS, DEFAULT_ROWS, VIEW_RRD, ViewResult, parse_rows, subsample, view_dataset

__all__ = ["DEFAULT_MAX_POINTS", "DEFAULT_ROWS", "VIEW_RRD", "ViewResult", "parse_rows", "subsample", "view_dataset"]
