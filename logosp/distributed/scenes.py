"""Map a per-scene function over many scenes as Ray tasks, with backpressure.

The algorithms know nothing of Ray; this module is the only place (with ``jobs/`` and the
CLI) that submits tasks. ``map_scenes`` keeps at most ``num_workers`` tasks in flight, so
"2 workers" means two scenes processed at once whatever the cluster size, reports each
failing item by name without stopping the others, and shows a progress bar.

``num_workers="auto"`` sizes the tasks in flight from the cluster instead
(:func:`tasks_in_flight`): twice the tasks its CPUs (and GPUs, for GPU tasks) fit at once,
counted again as tasks finish. The tasks beyond what fits wait in Ray's queue, where an
autoscaler sees them as demand and adds nodes, which the next count includes. Each task
declares its CPUs, GPUs and memory (per scene, from its size where the stage knows it), so
Ray places a large scene where it fits.
"""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Optional

from logosp.utils.progress import progress, write_progress

__all__ = ["task_device", "TaskResult", "init_ray", "map_scenes", "tasks_in_flight"]

#: Tasks in flight per task the cluster fits at once, with ``num_workers="auto"``: the
#: excess is queued demand (what Ray's autoscaler scales on) and the next task ready when
#: one finishes.
AUTO_QUEUE = 2
#: Seconds between two counts of the cluster's resources with ``num_workers="auto"``.
_RECOUNT_S = 5.0


@dataclass
class TaskResult:
    """Outcome of one item: ``value`` when ``ok``, else ``error`` (one line) and ``details``
    (the remote traceback)."""

    item: Any
    ok: bool
    value: Any = None
    error: str = ""
    details: str = ""


def init_ray(address: Optional[str] = None, num_cpus: Optional[int] = None) -> None:
    """Connect to Ray once: to ``address`` (or ``$RAY_ADDRESS``), else start a local
    instance with ``num_cpus`` CPUs. A no-op when Ray is already initialised."""
    import ray

    from logosp.distributed.logging import cli_output_kept, quiet_ray, ray_init_kwargs

    if ray.is_initialized():
        return
    quiet_ray()
    address = address or os.environ.get("RAY_ADDRESS")
    # Worker output reaches the driver (per-epoch lines), at WARNING for Ray's own loggers.
    kwargs = {"ignore_reinit_error": True, "log_to_driver": True, **ray_init_kwargs(address)}
    if not address:
        kwargs["include_dashboard"] = False
    with cli_output_kept():
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=num_cpus, **kwargs)


def task_device(device: Optional[str] = "auto", *, use_ray: bool = True) -> str:
    """``device`` with ``auto`` resolved where per-scene tasks will run: on the Ray cluster's
    workers when ``use_ray`` (the driver may be a head node without a GPU: the cluster's GPU
    count decides), else in this process (:func:`logosp.utils.device.resolve_device`)."""
    from logosp.utils.device import resolve_device

    cuda = None
    if use_ray and str(device).strip().lower() == "auto":
        import ray

        init_ray()  # map_scenes connects the same way: this only connects earlier
        cuda = ray.cluster_resources().get("GPU", 0) > 0
    return resolve_device(device, cuda_available=cuda)


def _call(fn, item):
    try:
        return True, fn(item), "", ""
    except Exception as exc:  # reported per item; the other scenes go on
        msg = f"{type(exc).__name__}: {exc}".splitlines()[0] if str(exc) else type(exc).__name__
        return False, None, msg, traceback.format_exc()


def tasks_in_flight(num_cpus: float = 1.0, num_gpus: float = 0.0) -> int:
    """Tasks to keep in flight with ``num_workers="auto"``: :data:`AUTO_QUEUE` times the
    tasks of ``num_cpus`` CPUs (and ``num_gpus`` GPUs) the cluster fits at once now, at
    least :data:`AUTO_QUEUE` (a cluster scaled to zero workers gets demand to scale on).

    Parameters
    ----------
    num_cpus, num_gpus : float
        One task's request.

    Returns
    -------
    int
    """
    import ray

    init_ray()
    have = ray.cluster_resources()
    fits = [have.get("CPU", 0.0) / num_cpus] if num_cpus > 0 else []
    if num_gpus > 0:
        fits.append(have.get("GPU", 0.0) / num_gpus)
    # Zero-resource tasks: as many as there are nodes' worth of CPUs, else one.
    n = int(min(fits)) if fits else int(have.get("CPU", 1.0))
    return AUTO_QUEUE * max(n, 1)


def map_scenes(fn: Callable[[Any], Any], items: Iterable[Any], *, num_workers=1,
               desc: str = "", use_ray: bool = True, num_cpus_per_task: float = 1.0,
               max_retries: int = 3, num_gpus_per_task: float = 0.0,
               memory_per_task=None, progress_dir=None) -> list:
    """Run ``fn(item)`` for every item and collect :class:`TaskResult`\\ s in input order.

    Parameters
    ----------
    fn : callable
        A picklable function of one item (a scene name, a path, ...). Its exceptions are
        caught per item.
    items : iterable
        The work items; ``str(item)`` names an item in messages.
    num_workers : int or "auto", default=1
        Tasks in flight at once (Ray), i.e. scenes processed concurrently; ``"auto"``:
        :func:`tasks_in_flight`, counted again every few seconds as tasks finish.
    desc : str
        Progress-bar label.
    use_ray : bool, default=True
        False runs in this process, one item after another (no Ray needed).
    num_cpus_per_task : float, default=1.0
        Ray CPU request per task.
    max_retries : int, default=3
        Ray retries of a task whose worker process died (killed, node lost; Ray's own
        default). Safe because every per-scene write is atomic and a rerun of a scene gives
        the same bytes. Exceptions raised by ``fn`` are not retried: they are reported.
    num_gpus_per_task : float, default=0.0
        Ray GPU request per task (e.g. 0.5 runs two encoder tasks per GPU).
    memory_per_task : int or callable, optional
        Ray memory request of a task in bytes, or a function of the item giving it (a
        scene's own size). Ray places a task on a node with that much memory unreserved;
        a request above every node's memory is lowered to the largest node's, so that a
        scene larger than estimated still runs somewhere.
    progress_dir : str or PathLike, optional
        A folder (the store) whose ``progress.json`` stage marker
        (:func:`~logosp.utils.progress.write_progress`) names ``desc`` as the stage, the
        items done (``scenes_done`` of ``scenes``) and those started (``running``); written
        by this driver whenever an item starts or ends.

    Returns
    -------
    results : list of TaskResult
    """
    items = list(items)
    auto = num_workers == "auto"
    if not auto and (isinstance(num_workers, bool) or not isinstance(num_workers, int)
                     or num_workers < 1):
        raise ValueError(f"num_workers: must be >= 1 or 'auto', got {num_workers!r}")
    results: list = [None] * len(items)
    bar = progress(total=len(items), desc=desc or "scenes", unit="scene")

    def mark(n_done: int, running) -> None:
        if progress_dir is not None:
            write_progress(progress_dir, desc or "scenes", scenes_done=n_done,
                           scenes=len(items), running=[str(x) for x in running])

    if not use_ray or not items:
        for i, item in enumerate(items):
            mark(i, [item])
            ok, value, err, det = _call(fn, item)
            results[i] = TaskResult(item, ok, value, err, det)
            bar.update(1)
        mark(len(items), [])
        bar.close()
        return results

    import ray

    init_ray()
    from logosp.utils.threads import worker_env

    # torch in a task: the passive OpenMP wait and as many threads as its CPUs, set before
    # its worker process starts (a reused worker may have loaded torch already).
    remote = ray.remote(num_cpus=num_cpus_per_task, num_gpus=num_gpus_per_task,
                        max_retries=max_retries,
                        runtime_env={"env_vars": worker_env(num_cpus_per_task)})(_call)
    memory = _memory_request(memory_per_task)
    fn_ref = ray.put(fn)
    pending = {}
    next_i, limit, counted = 0, num_workers, 0.0
    while next_i < len(items) or pending:
        if auto and time.monotonic() - counted > _RECOUNT_S:
            limit, counted = tasks_in_flight(num_cpus_per_task, num_gpus_per_task), time.monotonic()
        while next_i < len(items) and len(pending) < limit:
            task = remote if memory is None else remote.options(memory=memory(items[next_i]))
            pending[task.remote(fn_ref, items[next_i])] = next_i
            next_i += 1
            mark(next_i - len(pending), [items[j] for j in sorted(pending.values())])
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            i = pending.pop(ref)
            try:
                ok, value, err, det = ray.get(ref)
            except Exception as exc:  # worker died, object lost, ...
                ok, value, err, det = False, None, f"{type(exc).__name__}: {exc}".splitlines()[0], ""
            results[i] = TaskResult(items[i], ok, value, err, det)
            bar.update(1)
        mark(next_i - len(pending), [items[j] for j in sorted(pending.values())])
    bar.close()
    return results


def _memory_request(memory_per_task) -> Optional[Callable]:
    """``item -> bytes`` of ``memory_per_task`` (None: no request), capped at the largest
    alive node's memory so that no task is infeasible."""
    if memory_per_task is None:
        return None
    import ray

    largest = max((n["Resources"].get("memory", 0.0) for n in ray.nodes() if n.get("Alive")),
                  default=0.0)
    of = memory_per_task if callable(memory_per_task) else (lambda _item: memory_per_task)

    def request(item) -> int:
        want = int(of(item))
        # A cluster scaled to zero workers reports no memory yet: ask for what is wanted.
        return min(want, int(largest)) if largest else want

    return request
