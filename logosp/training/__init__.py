"""Training the sparse network: distillation of 2D features and segmentation rounds.

``network_inputs`` and ``point_features`` live in :mod:`logosp.models.network` (evaluation
uses them too); they stay importable from here.
"""

from logosp.models.network import network_inputs, point_features
from logosp.training._loop import make_adam, poly_lambda
from logosp.training.augment import ELASTIC_INDOOR, Augmentation, augment_points
from logosp.training.distill import (
    DistillBatch,
    DistillItem,
    cosine_loss,
    distill,
    distillation_loss,
    prepare_distill_batch,
)
from logosp.training.driver import fit
from logosp.training.phase import run_phase
from logosp.training.pseudo_labels import load_pseudo_labels, make_pseudo_labels
from logosp.training.schedule import plan, round_schedule
from logosp.training.segment import (
    SegmentBatch,
    SegmentItem,
    SegmentResult,
    balanced_class_weights,
    cosine_logits,
    logit_loss,
    prepare_segment_batch,
    segmentation_loss,
    train_segmentation,
)
from logosp.training.spec import TrainSpec, check_spec

__all__ = [
    "TrainSpec",
    "check_spec",
    "fit",
    "plan",
    "round_schedule",
    "run_phase",
    "make_pseudo_labels",
    "load_pseudo_labels",
    "make_adam",
    "poly_lambda",
    "Augmentation",
    "augment_points",
    "ELASTIC_INDOOR",
    "DistillItem",
    "DistillBatch",
    "network_inputs",
    "prepare_distill_batch",
    "cosine_loss",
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
