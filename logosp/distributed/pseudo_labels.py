"""The pseudo-label step's per-scene work as Ray tasks (``TrainSpec.scene_map``).

With ``grouper="distributed"`` (:func:`logosp.pipeline.train.with_grouping`) the process
making a round's pseudo-labels runs no network: each scene's network, superpoint growing
and pooling is one Ray task (:class:`~logosp.training.pseudo_labels.SceneTask`, which loads
the network from the checkpoint's path itself) that writes its pooled block to the scene
store under the grouping's key and returns the small per-scene results (kept superpoint
ids, counts, the points' superpoint ids, the initial-superpoint rows). The points'
superpoint ids come back rather than going to the store: the step writes every point's
label into ``pseudo_r{r}.npz`` in this process anyway, so they cost it no more than the
file it writes.
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

from logosp.data.store import SceneStore
from logosp.distributed.predict import task_memory
from logosp.distributed.scenes import map_scenes
from logosp.exceptions import LogospError
from logosp.utils.threads import limit_torch_threads

__all__ = ["map_scene_tasks"]


class _WorkerThreads:
    """``fn`` run with torch on the task's CPUs (``OMP_NUM_THREADS`` from
    :func:`~logosp.utils.threads.worker_env`; ``LOGOSP_TORCH_THREADS`` of the driver wins)."""

    def __init__(self, fn: Callable):
        self.fn = fn

    def __call__(self, name: str):
        limit_torch_threads()
        return self.fn(name)


def map_scene_tasks(fn: Callable, names: Sequence[str], *, desc: str, store,
                    num_workers="auto", num_cpus_per_task: float = 1.0,
                    log: Callable = print) -> list:
    """``[fn(n) for n in names]``, each call a Ray task: a ``TrainSpec.scene_map``.

    The tasks start with :func:`~logosp.utils.threads.worker_env` (torch on
    ``floor(num_cpus_per_task)`` threads, waiting passively) and declare the memory of the
    network on their scene (:func:`logosp.distributed.predict.task_memory`). A task whose
    worker died is retried (its store write is atomic and a rerun writes the same bytes).
    One line is logged for the whole stage, as the pipeline's per-scene stages log theirs.

    Parameters
    ----------
    fn : callable
        Picklable function of a scene name
        (:class:`~logosp.training.pseudo_labels.SceneTask`).
    names : sequence of str
        Scenes of ``store``.
    desc : str
        The stage, in the log line and the progress bar (e.g. ``"pseudo-labels r0"``).
    store : str or SceneStore
        The scenes' store (for their sizes).
    num_workers : int or "auto", default="auto"
        Tasks in flight (:func:`~logosp.distributed.scenes.map_scenes`).
    num_cpus_per_task : float, default=1.0
    log : callable, default=print

    Returns
    -------
    list
        ``fn(n)`` of every name, in ``names`` order whatever order the tasks ended in.

    Raises
    ------
    LogospError
        Some scene failed (every scene's superpoints are grouped together, so the round
        cannot go on without it): naming each failed scene and its error.
    """
    names = list(names)
    store = store if isinstance(store, SceneStore) else SceneStore(store, create=False)
    sizes = {n: int(store.info(n)["n_points"]) for n in names}
    t = time.time()
    results = map_scenes(_WorkerThreads(fn), names, num_workers=num_workers, desc=desc,
                         num_cpus_per_task=num_cpus_per_task,
                         memory_per_task=lambda n: task_memory(sizes[n]))
    failed = [(r.item, r.error) for r in results if not r.ok]
    log(f"{desc}: {len(names)} scenes: {len(names) - len(failed)} done, {len(failed)} failed "
        f"({time.time() - t:.1f} s, Ray tasks)")
    if failed:
        shown = "; ".join(f"{n}: {e}" for n, e in failed[:3])
        raise LogospError(f"{desc}: {len(failed)} of {len(names)} scene(s) failed ({shown}"
                          f"{' ...' if len(failed) > 3 else ''}); every training scene's "
                          "superpoints are grouped together, so the round stops here")
    return [r.value for r in results]
