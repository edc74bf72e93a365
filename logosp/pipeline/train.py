"""Training, in this process or on Ray: the pipeline picks the driver by worker count, and
the superpoint grouping of the segmentation rounds by grouping method."""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

from logosp.distributed import train as ray_train
from logosp.distributed.grouping import DistributedSuperpointGrouping
from logosp.exceptions import ConfigError
from logosp.grouping.superpoint_table import GROUPING_METHODS
from logosp.training import driver
from logosp.training.spec import TrainSpec

__all__ = ["GROUPERS", "fit", "with_grouping"]

#: Grouping methods of the pipeline: the in-process ones (:data:`~logosp.grouping.GROUPING_METHODS`:
#: sparse, dense, kmeans) and ``distributed``, the sparse path with its rows on Ray workers.
GROUPERS = GROUPING_METHODS + ("distributed",)


def with_grouping(spec: TrainSpec, *, grouper_workers: int = 2) -> TrainSpec:
    """``spec`` with the superpoint grouping its ``grouper`` needs.

    For ``"distributed"`` (and no ``spec.grouping`` given):
    :class:`~logosp.distributed.DistributedSuperpointGrouping` on ``grouper_workers`` Ray
    actors, which puts each scene's pooled superpoint features in Ray's object store as they
    are computed and groups them there. Other methods are returned unchanged (grouped in
    process).

    Raises
    ------
    ConfigError
        ``grouper_workers`` is not an int >= 1.
    """
    if isinstance(grouper_workers, bool) or not isinstance(grouper_workers, int) \
            or grouper_workers < 1:
        raise ConfigError(f"grouper_workers: expected an int >= 1, got {grouper_workers!r}")
    if spec.grouper == "distributed" and spec.grouping is None:
        grouping = (DistributedSuperpointGrouping if grouper_workers == 2 else
                    functools.partial(DistributedSuperpointGrouping, num_workers=grouper_workers))
        return dataclasses.replace(spec, grouping=grouping)
    return spec


def fit(spec: TrainSpec, *, num_workers: int = 0, resume: bool = False, use_gpu: bool = False,
        log: Callable = print, show_progress: bool = True, log_epochs: bool = False,
        max_failures: int = 3) -> dict:
    """Run (or resume) the training plan: ``num_workers=0`` in this process
    (:func:`logosp.training.driver.fit`), ``>= 1`` on a Ray Train worker group of that size
    (:func:`logosp.distributed.train.fit`, restarting a phase whose worker died up to
    ``max_failures`` times). The segmentation rounds group with :func:`with_grouping`'s
    grouping (``grouper="distributed"``: on Ray workers, whichever driver trains). Returns
    what they return; ``log_epochs`` adds a log line per epoch."""
    spec = with_grouping(spec)
    if num_workers >= 1:
        return ray_train.fit(spec, num_workers=num_workers, resume=resume, use_gpu=use_gpu,
                             log=log, show_progress=show_progress, log_epochs=log_epochs,
                             max_failures=max_failures)
    return driver.fit(spec, resume=resume, log=log, show_progress=show_progress,
                      log_epochs=log_epochs)
