"""One call as a Ray task: the job's work off the driver.

A job submitted to a cluster runs its driver on the head, which on KubeRay has a couple of
CPUs and schedules no tasks (``num-cpus: 0``). Whatever the driver computes itself
(evaluating a split, writing the view pages) waits for those CPUs while the workers idle.
:func:`call_as_task` runs such a call as one task on a worker with the resources it
declares, and gives back its value, or its error as the driver would have raised it.
:func:`split_memory` is the memory such a task declares for a split of a store: what its
largest scene needs, as the per-scene tasks declare theirs.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

from logosp.exceptions import LogospError

__all__ = ["READ_MEMORY_PER_POINT", "call_as_task", "split_memory"]

#: Bytes per point of a task that only reads a scene's arrays (evaluation from the predict
#: stage's labels): the points (float64 and float32 copies), colours, labels and int64
#: predictions, about 100 B, with room for the per-scene masks and sorts.
READ_MEMORY_PER_POINT = 1 << 10


def split_memory(store, names: Sequence[str], *, network: bool = True) -> int:
    """Ray memory request, in bytes, of one task that goes through the scenes ``names`` of
    ``store`` one at a time: what its largest scene needs.

    Parameters
    ----------
    store : SceneStore
    names : sequence of str
    network : bool, default=True
        The task runs the network on each scene (view pages, evaluation that predicts):
        :func:`logosp.distributed.predict.task_memory`. False: it reads stored arrays only
        (:data:`READ_MEMORY_PER_POINT` per point above the same process base).
    """
    from logosp.distributed.predict import TASK_MEMORY_BASE, task_memory

    largest = max((int(store.info(n)["n_points"]) for n in names), default=0)
    if network:
        return task_memory(largest)
    return TASK_MEMORY_BASE + READ_MEMORY_PER_POINT * largest


def _run(fn: Callable, args: tuple, kwargs: dict) -> tuple:
    """In the task: ``("ok", value)``, or ``("error", class, message)`` of a
    :class:`~logosp.exceptions.LogospError` (bad input the driver reports in one line)."""
    try:
        return "ok", fn(*args, **kwargs)
    except LogospError as exc:
        return "error", type(exc), str(exc)


def call_as_task(fn: Callable, /, *args, num_cpus: float = 1.0, num_gpus: float = 0.0,
                 memory: Optional[int] = None, **kwargs) -> Any:
    """``fn(*args, **kwargs)`` in one Ray task, waited for.

    Parameters
    ----------
    fn : callable
        Picklable (a module-level function, or a ``functools.partial`` of one); its
        arguments travel through Ray's object store.
    num_cpus, num_gpus : float
        The task's request.
    memory : int, optional
        Memory request in bytes.

    Returns
    -------
    Whatever ``fn`` returns.

    Raises
    ------
    LogospError
        The same class and message as ``fn`` raised in the task. Other exceptions are
        Ray's (``RayTaskError`` with the remote traceback).
    """
    import ray

    from logosp.distributed.scenes import init_ray

    init_ray()
    opts = {"num_cpus": num_cpus, "num_gpus": num_gpus, "max_retries": 1}
    if memory is not None:
        opts["memory"] = int(memory)
    out = ray.get(ray.remote(**opts)(_run).remote(fn, args, kwargs))
    if out[0] == "error":
        raise out[1](out[2])
    return out[1]
