"""Training the sparse network: distillation of 2D features and segmentation rounds."""

from logosp.training.augment import ELASTIC_INDOOR, Augmentation, augment_points
from logosp.training.distill import (
    DistillBatch,
    DistillItem,
    distill,
    distillation_loss,
    network_inputs,
    prepare_distill_batch,
)
from logosp.training.segment import (
    SegmentBatch,
    SegmentItem,
    SegmentResult,
    balanced_class_weights,
    cosine_logits,
    logit_loss,
    point_features,
    prepare_segment_batch,
    segmentation_loss,
    train_segmentation,
)

__all__ = [
    "Augmentation",
    "augment_points",
    "ELASTIC_INDOOR",
    "DistillItem",
    "DistillBatch",
    "network_inputs",
    "prepare_distill_batch",
    "distillation_loss",
    "distill",
    "SegmentItem",
    "SegmentBatch",
    "SegmentResult",
    "balanced_class_weights",
    "cosine_logits",
    "logit_loss",
    "prepare_segment_batch",
    "segmentation_loss",
    "train_segmentation",
    "point_features",
]
