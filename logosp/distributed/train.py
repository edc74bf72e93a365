"""Run the LogoSP training plan on a Ray Train worker group (the Ray glue only).

Each phase of :func:`logosp.training.schedule.plan` (distillation, then one segmentation
phase per round) runs as one ``TorchTrainer`` fit with ``num_workers`` DDP workers (gloo on
CPU, nccl on CUDA); between rounds the pseudo-labels are made once, as a Ray task, not on
every worker. The plan's loop and resume logic are :func:`logosp.training.driver.run_plan`;
the in-process driver (no Ray) is :func:`logosp.training.driver.fit`.

The workers and the pseudo-label task start with :func:`logosp.utils.threads.worker_env`
(the passive OpenMP wait, ``OMP_NUM_THREADS`` = their CPUs): a Train worker imports torch
before any logosp code runs, too late for ``import logosp`` to set the wait policy.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from logosp.exceptions import LogospError
from logosp.training import driver
from logosp.training.phase import run_phase
from logosp.training.logs import epoch_line
from logosp.training.pseudo_labels import make_pseudo_labels
from logosp.training.schedule import phase_epochs
from logosp.training.spec import TrainSpec, check_spec
from logosp.utils.fs import as_path, is_uri
from logosp.utils.threads import limit_torch_threads, worker_env

__all__ = ["fit", "make_pseudo_labels_on_ray", "train_loop_per_worker"]


def train_loop_per_worker(config: dict) -> None:
    """Ray Train worker: run one phase on this rank's shard of the training scenes."""
    import ray.train
    import ray.train.torch

    limit_torch_threads()  # the worker's CPUs (OMP_NUM_THREADS from worker_env)
    ctx = ray.train.get_context()
    world, rank = ctx.get_world_size(), ctx.get_world_rank()
    spec, phase, r = config["spec"], config["phase"], config["round"]
    epochs = phase_epochs(spec, phase, r)

    def report(rec):
        if rank == 0 and config.get("log_epochs"):
            # A plain stdout line: Ray forwards it to the driver's (the job's) log.
            print(epoch_line(rec, epochs), flush=True)
        ray.train.report({k: v for k, v in rec.items() if isinstance(v, (int, float, str))})

    run_phase(spec, phase, r, rank=rank, world=world, wrap=ray.train.torch.prepare_model,
              report=report, show_progress=config.get("show_progress", True))


def _storage(run_dir) -> dict:
    """Ray Train's ``storage_path`` (and ``storage_filesystem``): ``run_dir/ray_train``, in the
    run's bucket when ``run_dir`` is a URI, through the file system :mod:`logosp.utils.fs`
    made from the standard variables (so a custom endpoint is used by Ray Train too)."""
    if is_uri(run_dir):
        p = as_path(run_dir) / "ray_train"
        return {"storage_path": p.key, "storage_filesystem": p.fs}
    return {"storage_path": str(Path(run_dir).resolve() / "ray_train")}


def _trainer(loop: Callable, loop_config: dict, name: str, run_dir, num_workers: int,
             use_gpu: bool, cpus_per_worker: float = 1.0, max_failures: int = 3):
    """The ``TorchTrainer`` of one phase: ``num_workers`` workers of ``cpus_per_worker`` CPUs
    each (one GPU each with ``use_gpu``), started with
    :func:`~logosp.utils.threads.worker_env`."""
    from ray.train import FailureConfig, LoggingConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    return TorchTrainer(
        loop,
        train_loop_config=loop_config,
        # GPU workers keep Ray's default request (one GPU, no CPU: no contention for the
        # few CPUs of a GPU node); torch still runs floor(cpus_per_worker) threads there.
        scaling_config=ScalingConfig(num_workers=num_workers, use_gpu=use_gpu,
                                     resources_per_worker=None if use_gpu else {"CPU": cpus_per_worker}),
        torch_config=TorchConfig(backend="nccl" if use_gpu else "gloo"),
        # A worker that dies (killed, node lost) restarts the group, which resumes from the
        # epoch checkpoint rank 0 writes in run_dir: the same result as an uninterrupted run.
        run_config=RunConfig(name=name, **_storage(run_dir),
                             failure_config=FailureConfig(max_failures=max_failures),
                             worker_runtime_env={"env_vars": worker_env(cpus_per_worker)},
                             # Ray Train's own console lines (resource requests, worker
                             # group start, every report) at ERROR: the epoch lines say what
                             # happened; its log files in the Ray session keep the rest.
                             logging_config=LoggingConfig(log_level="ERROR")),
    )


def _run_ray_phase(spec: TrainSpec, phase: str, r: int, num_workers: int, use_gpu: bool,
                   show_progress: bool, max_failures: int = 3,
                   log_epochs: bool = False, cpus_per_worker: float = 1.0) -> None:
    trainer = _trainer(train_loop_per_worker,
                       {"spec": spec, "phase": phase, "round": r,
                        "show_progress": show_progress, "log_epochs": log_epochs},
                       f"{phase}-r{r}-{int(time.time())}", spec.run_dir, num_workers, use_gpu,
                       cpus_per_worker, max_failures)
    try:
        trainer.fit()
    except Exception as exc:  # TrainingFailedError wraps the worker's exception
        cause = exc
        while getattr(cause, "__cause__", None) is not None:
            cause = cause.__cause__
        if isinstance(cause, LogospError):
            raise cause
        raise LogospError(f"training phase {phase} (round {r}) failed on the Ray Train "
                          f"workers: {type(cause).__name__}: {cause}") from exc


def _pseudo_labels_task(spec: TrainSpec, r: int) -> dict:
    limit_torch_threads()  # the task's CPUs (OMP_NUM_THREADS from worker_env)
    return make_pseudo_labels(spec, r)


def make_pseudo_labels_on_ray(spec: TrainSpec, r: int, *, max_retries: int = 3,
                              num_cpus: float = 1.0) -> dict:
    """:func:`~logosp.training.pseudo_labels.make_pseudo_labels` of round ``r`` as one Ray task
    (``num_cpus`` CPUs and as many torch threads, retried ``max_retries`` times); returns its
    info.

    With ``spec.grouping`` set to :class:`~logosp.distributed.DistributedSuperpointGrouping`
    (``grouper="distributed"``) the task starts one Ray task per scene
    (``spec.scene_map``, :func:`~logosp.distributed.pseudo_labels.map_scene_tasks`: network,
    growing and pooling, each writing its scene's block to the store) and then the grouping
    actors; Ray lends the task's CPU back while it waits on them.
    """
    import ray

    from logosp.distributed.scenes import init_ray

    init_ray()
    task = ray.remote(num_cpus=num_cpus, max_retries=max_retries,
                      runtime_env={"env_vars": worker_env(num_cpus)})(_pseudo_labels_task)
    return ray.get(task.remote(spec, r))


def fit(spec: TrainSpec, *, num_workers: int = 0, resume: bool = False, use_gpu: bool = False,
        log: Callable = print, show_progress: bool = True, max_failures: int = 3,
        log_epochs: bool = False, cpus_per_worker: float = 1.0) -> dict:
    """Run (or resume) the whole training plan on a Ray Train worker group.

    Parameters
    ----------
    spec, resume, log, show_progress
        As :func:`logosp.training.driver.fit`.
    num_workers : int, default=0
        >= 1: each phase on a Ray Train worker group of this size, pseudo-labels as a Ray
        task. 0 runs in this process without Ray (:func:`logosp.training.driver.fit`; kept
        so that existing callers keep working).
    use_gpu : bool, default=False
    max_failures : int, default=3
        Ray Train restarts of a phase whose worker died (``FailureConfig``); each restart
        resumes from the last epoch checkpoint. The pseudo-label task is retried as often.
    log_epochs : bool, default=False
        One line per epoch (printed by rank 0, forwarded to the driver's log by Ray).
    cpus_per_worker : float, default=1.0
        CPUs each Ray Train worker (and the pseudo-label task) reserves; torch runs
        ``floor(cpus_per_worker)`` threads there, waiting passively
        (:func:`~logosp.utils.threads.worker_env`; ``LOGOSP_TORCH_THREADS`` set here wins).

    Returns
    -------
    dict
        What :func:`logosp.training.driver.fit` returns.
    """
    if num_workers < 1:
        return driver.fit(spec, resume=resume, log=log, show_progress=show_progress,
                          log_epochs=log_epochs)
    check_spec(spec)
    from logosp.distributed.scenes import init_ray

    init_ray()
    return driver.run_plan(
        spec, resume=resume, log=log,
        make_labels=lambda s, r: make_pseudo_labels_on_ray(s, r, max_retries=max_failures,
                                                           num_cpus=cpus_per_worker),
        run=lambda s, phase, r: _run_ray_phase(s, phase, r, num_workers, use_gpu, show_progress,
                                               max_failures, log_epochs, cpus_per_worker))
