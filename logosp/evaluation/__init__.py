"""Evaluation: confusion matrices, Hungarian matching, OA / mAcc / mIoU; inference with a
trained network, cross-dataset centroids and pattern plots."""

from logosp.evaluation.export import format_metrics_table, label_palette, write_label_ply
from logosp.evaluation.cross_dataset import centroids_from_features, superpoint_features
from logosp.evaluation.evaluate import evaluate_store
from logosp.evaluation.patterns import plot_store_patterns
from logosp.evaluation.predict import checkpoint_digest, load_trained, predict_labels, predict_store
from logosp.evaluation.metrics import confusion_matrix, hungarian_match, segmentation_metrics
from logosp.evaluation.plots import (pattern_energy, pattern_signatures, plot_confusion,
                                     plot_global_patterns, plot_grouper_patterns)

__all__ = [
    "confusion_matrix",
    "hungarian_match",
    "segmentation_metrics",
    "format_metrics_table",
    "label_palette",
    "write_label_ply",
    "load_trained",
    "checkpoint_digest",
    "predict_labels",
    "evaluate_store",
    "predict_store",
    "superpoint_features",
    "centroids_from_features",
    "plot_confusion",
    "pattern_energy",
    "pattern_signatures",
    "plot_global_patterns",
    "plot_grouper_patterns",
    "plot_store_patterns",
]
