"""Evaluation: confusion matrices, Hungarian matching, OA / mAcc / mIoU."""

from logosp.evaluation.metrics import confusion_matrix, hungarian_match, segmentation_metrics

__all__ = ["confusion_matrix", "hungarian_match", "segmentation_metrics"]
