"""Evaluation: confusion matrices, Hungarian matching, OA / mAcc / mIoU."""

from logosp.evaluation.export import format_metrics_table, label_palette, write_label_ply
from logosp.evaluation.metrics import confusion_matrix, hungarian_match, segmentation_metrics

__all__ = [
    "confusion_matrix",
    "hungarian_match",
    "segmentation_metrics",
    "format_metrics_table",
    "label_palette",
    "write_label_ply",
]
