"""Evaluation: per-utterance metrics, paired tests and state-path statistics (Sec. 2.5, 4.3).

Definitions, formulas and the reasoning behind them are in ``docs/metrics.md``.

Public API
----------
utterance_metrics     N-M, N-E, K-L, Corr, RMSE and LVE of one utterance (``metrics``)
normalised_manhattan, normalised_euclidean, kl_distance, pearson_r, rmse, lip_vertex_error
paired_tests          paired t-tests with Bonferroni correction (``stats``); paired_t
collapse_path, enumerate_paths, n_paths, entropy_bound, path_distribution, path_entropy,
most_frequent_path, classify_path, path_mode, path_label, class_shares, format_path
                      joint-state paths through phone models (``paths``, Table 2)
lip_curves, plot_lip_curves  lip width and opening, Figure 4 (``lips``)
"""

from talkface.evaluation.metrics import (
    METRIC_LABELS,
    kl_distance,
    lip_vertex_error,
    normalised_euclidean,
    normalised_manhattan,
    pearson_r,
    rmse,
    utterance_metrics,
)
from talkface.evaluation.paths import (
    PATH_CLASSES,
    class_shares,
    classify_path,
    collapse_path,
    entropy_bound,
    enumerate_paths,
    format_path,
    most_frequent_path,
    n_paths,
    path_distribution,
    path_entropy,
    path_label,
    path_mode,
)
from talkface.evaluation.stats import paired_t, paired_tests

__all__ = [
    "METRIC_LABELS",
    "PATH_CLASSES",
    "class_shares",
    "classify_path",
    "collapse_path",
    "entropy_bound",
    "enumerate_paths",
    "format_path",
    "kl_distance",
    "lip_vertex_error",
    "most_frequent_path",
    "n_paths",
    "normalised_euclidean",
    "normalised_manhattan",
    "paired_t",
    "paired_tests",
    "path_distribution",
    "path_entropy",
    "path_label",
    "path_mode",
    "pearson_r",
    "rmse",
    "utterance_metrics",
]
