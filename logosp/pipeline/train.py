"""Training, in this process or on Ray: the pipeline picks the driver by worker count."""

from __future__ import annotations

from typing import Callable

from logosp.distributed import train as ray_train
from logosp.training import driver
from logosp.training.spec import TrainSpec

__all__ = ["fit"]


def fit(spec: TrainSpec, *, num_workers: int = 0, resume: bool = False, use_gpu: bool = False,
        log: Callable = print, show_progress: bool = True, log_epochs: bool = False) -> dict:
    """Run (or resume) the training plan: ``num_workers=0`` in this process
    (:func:`logosp.training.driver.fit`), ``>= 1`` on a Ray Train worker group of that size
    (:func:`logosp.distributed.train.fit`). Returns what they return; ``log_epochs`` adds a
    log line per epoch."""
    if num_workers >= 1:
        return ray_train.fit(spec, num_workers=num_workers, resume=resume, use_gpu=use_gpu,
                             log=log, show_progress=show_progress, log_epochs=log_epochs)
    return driver.fit(spec, resume=resume, log=log, show_progress=show_progress,
                      log_epochs=log_epochs)
