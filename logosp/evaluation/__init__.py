"""Evaluation: confusion matrices, Hungarian matching, OA / mAcc / mIoU; inference with a
trained network, cross-dataset centroids and pattern plots; the matching as an artefact
(``matching.json``) and exports in the benchmarks' formats."""

from logosp.evaluation.export import format_metrics_table, label_palette, write_label_ply
from logosp.evaluation.cross_dataset import centroids_from_features, superpoint_features
from logosp.evaluation.evaluate import evaluate_store
from logosp.evaluation.patterns import plot_store_patterns
from logosp.evaluation.predict import (PREDICTION_KEY, checkpoint_digest, forget_models,
                                       load_trained, matching_for, matching_key,
                                       open_prediction_dir,
                                       predict_labels, predict_scene, prediction_meta,
                                       scene_names)
from logosp.evaluation.metrics import confusion_matrix, hungarian_match, segmentation_metrics
from logosp.evaluation.matching import MATCHING_FILE, Matching, load_matching
from logosp.evaluation.submission import FORMATS, benchmark_split, export_split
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
    "PREDICTION_KEY",
    "forget_models",
    "matching_for",
    "matching_key",
    "open_prediction_dir",
    "predict_scene",
    "prediction_meta",
    "scene_names",
    "superpoint_features",
    "centroids_from_features",
    "plot_confusion",
    "pattern_energy",
    "pattern_signatures",
    "plot_global_patterns",
    "plot_grouper_patterns",
    "plot_store_patterns",
    "MATCHING_FILE",
    "Matching",
    "load_matching",
    "FORMATS",
    "benchmark_split",
    "export_split",
]
