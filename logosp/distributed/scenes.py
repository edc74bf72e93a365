"""Map a per-scene function over many scenes as Ray tasks, with backpressure.

The algorithms know nothing of Ray; this module is the only place (with ``jobs/`` and the
CLI) that submits tasks. ``map_scenes`` keeps at most ``num_workers`` tasks in flight, so
"2 workers" means two scenes processed at once whatever the cluster size, reports each
failing item by name without stopping the others, and shows a progress bar.
"""

from __future__ import annotations

import os
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Optional

from logosp.utils.progress import progress

__all__ = ["task_device", "TaskResult", "init_ray", "map_scenes"]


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

    from logosp.distributed.logging import quiet_ray, ray_init_kwargs

    if ray.is_initialized():
        return
    quiet_ray()
    address = address or os.environ.get("RAY_ADDRESS")
    # Worker output reaches the driver (per-epoch lines), at WARNING for Ray's own loggers.
    kwargs = {"ignore_reinit_error": True, "log_to_driver": True, **ray_init_kwargs(address)}
    if not address:
        kwargs["include_dashboard"] = False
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


def map_scenes(fn: Callable[[Any], Any], items: Iterable[Any], *, num_workers: int = 1,
               desc: str = "", use_ray: bool = True, num_cpus_per_task: float = 1.0,
               max_retries: int = 3, num_gpus_per_task: float = 0.0) -> list:
    """Run ``fn(item)`` for every item and collect :class:`TaskResult`\\ s in input order.

    Parameters
    ----------
    fn : callable
        A picklable function of one item (a scene name, a path, ...). Its exceptions are
        caught per item.
    items : iterable
        The work items; ``str(item)`` names an item in messages.
    num_workers : int, default=1
        Tasks in flight at once (Ray), i.e. scenes processed concurrently.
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

    Returns
    -------
    results : list of TaskResult
    """
    items = list(items)
    if num_workers < 1:
        raise ValueError(f"num_workers: must be >= 1, got {num_workers}")
    results: list = [None] * len(items)
    bar = progress(total=len(items), desc=desc or "scenes", unit="scene")
    if not use_ray or not items:
        for i, item in enumerate(items):
            ok, value, err, det = _call(fn, item)
            results[i] = TaskResult(item, ok, value, err, det)
            bar.update(1)
        bar.close()
        return results

    import ray

    init_ray()
    remote = ray.remote(num_cpus=num_cpus_per_task, num_gpus=num_gpus_per_task,
                        max_retries=max_retries)(_call)
    fn_ref = ray.put(fn)
    pending = {}
    next_i = 0
    while next_i < len(items) or pending:
        while next_i < len(items) and len(pending) < num_workers:
            pending[remote.remote(fn_ref, items[next_i])] = next_i
            next_i += 1
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            i = pending.pop(ref)
            try:
                ok, value, err, det = ray.get(ref)
            except Exception as exc:  # worker died, object lost, ...
                ok, value, err, det = False, None, f"{type(exc).__name__}: {exc}".splitlines()[0], ""
            results[i] = TaskResult(items[i], ok, value, err, det)
            bar.update(1)
    bar.close()
    return results
