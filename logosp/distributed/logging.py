"""Ray's logging configured for a job log a person reads.

A dataset job's output is the driver's stdout (``ray job logs``). Left alone, Ray adds its
own INFO lines from every worker, and Ray Train V2's detached ``PlacementGroupCleaner`` actor
warns once a second ("Failed to query Ray Train Controller actor state") whenever the State
API is slow to answer on a busy head, which on a small cluster is most of a training phase.
:func:`quiet_ray` sets the levels before Ray starts: the driver's and the workers' Ray
loggers at WARNING, the loggers of Ray Train's controller internals at ERROR (their
warnings repeat and need no action from the user), and deduplicated worker output. It
removes no text from the log: it configures what is logged.
"""

from __future__ import annotations

import logging
import os

__all__ = ["quiet_ray", "RAY_LOGGING_ENV", "worker_logging_setup"]

#: Environment for the job's Ray workers (set before ``ray.init``; Ray passes its own
#: ``RAY_*`` settings on to the workers it starts for the job).
RAY_LOGGING_ENV = {
    "RAY_DEDUP_LOGS": "1",
    # Ray Train V2 structured-log files stay; their copies on stdout go.
    "RAY_TRAIN_ENABLE_PRINT_PATCH": "0",
}

#: Loggers whose warnings repeat every second and ask nothing of the user.
_NOISY = ("ray.train.v2._internal.execution.controller",
          "ray.train.v2._internal.callbacks",
          "ray.train.v2._internal.execution.worker_group")


def worker_logging_setup() -> None:
    """Levels for one process (the driver, or a Ray worker through its setup hook)."""
    logging.getLogger("ray").setLevel(logging.WARNING)
    for name in _NOISY:
        logging.getLogger(name).setLevel(logging.ERROR)


def quiet_ray() -> None:
    """Configure Ray's logging for a job (call before the first ``ray.init``)."""
    for key, value in RAY_LOGGING_ENV.items():
        os.environ.setdefault(key, value)
    worker_logging_setup()
