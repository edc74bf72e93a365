"""The whole LogoSP training schedule, resumable: distillation, then segmentation rounds.

This module gathers the training plan's public names; each lives in the module that does
its one job: :mod:`~logosp.training.spec` (what a run is, its hash and checks),
:mod:`~logosp.training.schedule` (phases and epochs), :mod:`~logosp.training.pseudo_labels`
(each round's labels), :mod:`~logosp.training.phase` (one phase, resumable),
:mod:`~logosp.training.driver` (all phases in order, in process) and
:mod:`logosp.models.network` (the network factory).
"""

from logosp.models.network import make_network
from logosp.training.phase import load_distill_items, load_segment_items, run_phase
from logosp.training.pseudo_labels import (load_pseudo_labels, make_pseudo_labels,
                                           pseudo_label_path)
from logosp.training.schedule import phase_epochs, plan, round_schedule
from logosp.training.spec import TrainSpec, build_model, check_spec, training_hash

__all__ = [
    "TrainSpec",
    "plan",
    "round_schedule",
    "phase_epochs",
    "build_model",
    "make_network",
    "load_distill_items",
    "load_segment_items",
    "run_phase",
    "make_pseudo_labels",
    "pseudo_label_path",
    "load_pseudo_labels",
    "training_hash",
    "check_spec",
]
