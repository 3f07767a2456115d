"""Pseudo-labelling real stereo endoscopic recordings into confidence-filtered shards.

``pseudolabel_dataset(inputs, out, labeler="sgbm", ...)`` is the entry point; the stages are
``discover`` (recordings under a folder), ``calibration`` (the file formats), ``rectify``,
``frames`` (layouts, sampling, masks), ``labelers`` (a registry: sgbm, geometry) and
``pipeline`` (filtering, rows, resumption, manifest).
"""

from . import labelers
from .calibration import CalibrationError, StereoCalibration, find_calibration, load_calibration, rectified_calibration
from .discover import discover_sources
from .frames import StereoSource, open_source
from .pipeline import PseudolabelOptions, pseudolabel_dataset
from .rectify import Rectification, rectify_calibration

__all__ = [
    "CalibrationError",
    "PseudolabelOptions",
    "Rectification",
    "StereoCalibration",
    "StereoSource",
    "discover_sources",
    "find_calibration",
    "labelers",
    "load_calibration",
    "open_source",
    "pseudolabel_dataset",
    "rectified_calibration",
    "rectify_calibration",
]
