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

import contextlib
import logging
import os
import re

__all__ = ["quiet_ray", "RAY_LOGGING_ENV", "worker_logging_setup", "ray_init_kwargs",
           "cli_output_kept"]

#: Set in the driver before Ray starts (Ray Train passes its ``RAY_TRAIN_*`` settings on to
#: its controller and workers).
RAY_LOGGING_ENV = {
    "RAY_DEDUP_LOGS": "1",
    # The preemption watcher is for spot instances; its actor logs a core-worker error
    # about restartable constructor arguments on every phase.
    "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0",
    # print() in a Train worker stays a plain stdout line (the patch also logs it, which
    # shows every line twice on the console).
    "RAY_TRAIN_ENABLE_PRINT_PATCH": "0",
}

#: Loggers whose warnings repeat every second and ask nothing of the user.
_NOISY = ("ray.train.v2._internal.execution.controller",
          "ray.train.v2._internal.callbacks",
          "ray.train.v2._internal.execution.worker_group")


def worker_logging_setup() -> None:
    """Levels for one process (the driver, or a Ray worker through its setup hook)."""
    import ray

    logging.getLogger("ray").setLevel(logging.WARNING)
    for name in _NOISY:
        logging.getLogger(name).setLevel(logging.ERROR)
    # Ray Train's per-report INFO line comes from a logger named by its file's path (so
    # Train's own log-level setting misses it); it repeats every epoch.
    context = os.path.join(os.path.dirname(ray.__file__), "train", "v2", "_internal",
                           "execution", "context.py")
    logging.getLogger(context).setLevel(logging.WARNING)


def ray_init_kwargs(address: str | None = None) -> dict:
    """Keyword arguments of ``ray.init`` that give the job's processes these levels.

    The object-store variables of :data:`logosp.utils.fs.ENV_VARS` set here are passed to
    the workers too (an ``s3://`` job started with ``python jobs/...`` on a running cluster).

    ``address`` (a ``host:port`` GCS address, as ``ray job submit`` gives its driver) is
    also passed to the job's workers as ``RAY_ADDRESS``: Ray Train's detached
    placement-group cleaner finds its cluster through that variable, and on a machine
    running several Ray instances dies with a traceback in the log without it.
    """
    import json

    import ray

    from logosp.utils.fs import ENV_VARS

    env = {"worker_process_setup_hook": "logosp.distributed.logging.worker_logging_setup"}
    job = json.loads(os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR", "{}") or "{}")
    job_env = (job.get("runtime_env") or {}).get("env_vars") or {}
    if address and re.fullmatch(r"[\w.\-]+:\d+", address):
        if "RAY_ADDRESS" not in job_env:  # the submitter's own setting wins
            env["env_vars"] = {"RAY_ADDRESS": address}
    # The driver's object-store endpoint and credentials reach its workers, which on a
    # running cluster do not inherit the driver's environment.
    store_env = {k: os.environ[k] for k in ENV_VARS if k in os.environ and k not in job_env}
    if store_env:
        env["env_vars"] = {**env.get("env_vars", {}), **store_env}
    return {"logging_level": logging.WARNING,
            "logging_config": ray.LoggingConfig(encoding="TEXT", log_level="WARNING"),
            "runtime_env": env}


def quiet_ray() -> None:
    """Configure Ray's logging for a job (call before the first ``ray.init``)."""
    for key, value in RAY_LOGGING_ENV.items():
        os.environ.setdefault(key, value)
    worker_logging_setup()


@contextlib.contextmanager
def cli_output_kept():
    """Around the driver's ``ray.init``: where the command line prints logosp's records
    (:func:`logosp.utils.log.configure_logging` installed its handler), take back the root
    handler and root level that Ray's ``LoggingConfig`` sets in the driver. Left there, that
    handler printed every logosp warning a second time, in Ray's format. Workers keep Ray's
    setup (their records have no other handler); a library caller's root logger is left as
    Ray makes it."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        yield
    finally:
        cli = any(getattr(h, "_logosp_cli", False) for h in logging.getLogger("logosp").handlers)
        if cli:
            for h in list(root.handlers):
                if h not in handlers:
                    root.removeHandler(h)
            root.setLevel(level)
