"""Evaluating a geometry model on any dataset with depth (synthetic, pseudo, real), beside baselines.

``evaluate_dataset(model_or_checkpoint, data, out_dir=...)`` is the entry point (:mod:`.run`);
:mod:`.predict` loads a model and predicts one pair (``surgical3d view`` uses it too),
:mod:`.metrics` holds the depth metrics, :mod:`.baselines` the constant-median predictor and bare
OpenCV SGBM, :mod:`.figures` the error-against-depth plot and the worst-rows sheet.
"""

from .baselines import SGBM_PARAMS, constant_prediction, is_rectified_pair, sgbm_depth
from .metrics import METRICS, MIN_DEPTH_M, MODES, depth_errors, depth_metrics, evaluation_mask, prepare
from .predict import load_model, predict_pair
from .run import PLOT_PNG, ROWS_CSV, SUMMARY_JSON, WORST_PNG, evaluate_dataset, metric_columns

__all__ = [
    "METRICS",
    "MIN_DEPTH_M",
    "MODES",
    "PLOT_PNG",
    "ROWS_CSV",
    "SGBM_PARAMS",
    "SUMMARY_JSON",
    "WORST_PNG",
    "constant_prediction",
    "depth_errors",
    "depth_metrics",
    "evaluate_dataset",
    "evaluation_mask",
    "is_rectified_pair",
    "load_model",
    "metric_columns",
    "predict_pair",
    "prepare",
    "sgbm_depth",
]
