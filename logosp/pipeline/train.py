"""Training, in this process or on Ray: the pipeline picks the driver by worker count, and
the superpoint grouping of the segmentation rounds by grouping method (``auto``: by the run's
use of Ray and its superpoint count, :func:`choose_grouper`)."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from typing import Callable, Optional

from logosp.distributed import train as ray_train
from logosp.distributed.grouping import DistributedSuperpointGrouping
from logosp.distributed.pseudo_labels import map_scene_tasks
from logosp.exceptions import ConfigError
from logosp.grouping.superpoint_table import GROUPING_METHODS
from logosp.training import driver
from logosp.training.spec import TrainSpec

__all__ = ["AUTO_DISTRIBUTED_ROWS", "GROUPERS", "choose_grouper", "estimated_superpoints",
           "fit", "with_grouping"]

#: Grouping methods of the pipeline: the in-process ones (:data:`~logosp.grouping.GROUPING_METHODS`:
#: sparse, dense, kmeans), ``distributed``, the sparse path with its rows on Ray workers, and
#: ``auto``, one of ``sparse`` and ``distributed`` chosen by :func:`choose_grouper` (the jobs'
#: default).
GROUPERS = GROUPING_METHODS + ("distributed", "auto")

#: Graph rows from which ``auto`` groups on Ray workers: the crossover of
#: ``benchmarks/grouper_auto.py``'s cost model (``benchmarks/README.md``, "--grouper auto":
#: about 183,000 rows on this project's machine, rounded up), where the distributed grouper
#: on 2 workers, each on a node like the driver's, fits faster than the single process;
#: below it, starting the actors and Ray's round trips cost more than the second node saves.
AUTO_DISTRIBUTED_ROWS = 200_000


def estimated_superpoints(cfg, n_scenes: int) -> Optional[int]:
    """The most superpoints a segmentation round of ``n_scenes`` training scenes groups,
    known before any scene is read: the largest per-scene count of the rounds
    (:func:`~logosp.training.schedule.round_schedule`; growing only merges, so at most
    ``superpoints.n_superpoints``) times the scenes; None when growing is off and
    ``superpoints.n_superpoints`` is null (the count is the superpoint stage's)."""
    from logosp.training.schedule import round_schedule

    cap = cfg.superpoints.n_superpoints
    if cfg.growing.grow:
        per_scene = max(m for m, _ in round_schedule(cfg))
        per_scene = per_scene if cap is None else min(per_scene, cap)
    elif cap is None:
        return None
    else:
        per_scene = cap
    return int(per_scene) * int(n_scenes)


def choose_grouper(grouper: str, *, uses_ray: bool, n_superpoints: Optional[int],
                   max_graph_size: Optional[int] = None) -> tuple:
    """The grouping method a run uses, and why.

    ``grouper`` other than ``"auto"`` is returned as it is. ``"auto"`` is ``"distributed"``
    when the run uses Ray (``JobSpec.uses_cluster``) and its graph, ``n_superpoints`` rows or
    ``max_graph_size`` when fewer, has at least :data:`AUTO_DISTRIBUTED_ROWS` rows; else
    ``"sparse"``.

    Parameters
    ----------
    grouper : str
        One of :data:`GROUPERS`.
    uses_ray : bool
        Some stage of the run is on Ray workers anyway.
    n_superpoints : int or None
        Superpoints of the largest round (:func:`estimated_superpoints`); None: unknown.
    max_graph_size : int, optional
        ``grouper.max_graph_size``.

    Returns
    -------
    grouper : str
        Not ``"auto"``.
    reason : str
        Empty unless ``grouper`` was ``"auto"``.
    """
    if grouper != "auto":
        return grouper, ""
    if not uses_ray:
        return "sparse", "no Ray in this run (--workers 0 --train-workers 0)"
    if n_superpoints is None:
        return "sparse", ("superpoint count unknown before the superpoints stage "
                          "(growing.grow=false, superpoints.n_superpoints=null)")
    rows = n_superpoints if max_graph_size is None else min(n_superpoints, max_graph_size)
    what = (f"a graph of up to {rows:,} superpoints" if max_graph_size is None
            or n_superpoints <= max_graph_size else
            f"a graph of {rows:,} of up to {n_superpoints:,} superpoints "
            "(grouper.max_graph_size)")
    if rows >= AUTO_DISTRIBUTED_ROWS:
        return "distributed", (f"Ray is used and {what} is at least the "
                               f"{AUTO_DISTRIBUTED_ROWS:,} from which Ray workers pay")
    return "sparse", (f"{what}, fewer than the {AUTO_DISTRIBUTED_ROWS:,} from which Ray "
                      "workers pay")


def with_grouping(spec: TrainSpec, *, grouper_workers: int = 2,
                  scene_workers: int | str = "auto") -> TrainSpec:
    """``spec`` with the superpoint grouping its ``grouper`` needs.

    For ``"distributed"`` (and no ``spec.grouping`` given):
    :class:`~logosp.distributed.DistributedSuperpointGrouping` on ``grouper_workers`` Ray
    actors, which groups on the workers the dask array of the scenes' pooled superpoint
    features in ``spec.store`` (array ``grouping_<hash of spec.run_dir>``, one per run:
    a rerun of a killed run overwrites it, the grouping deletes it once it has the labels);
    and, unless ``spec.scene_map`` is given or ``scene_workers`` is 0, each scene's
    network, growing and pooling as a Ray task that writes its block there itself
    (:func:`~logosp.distributed.pseudo_labels.map_scene_tasks`, ``scene_workers`` tasks in
    flight). Other methods are returned unchanged (grouped in process, the scenes one after
    another in process).

    Parameters
    ----------
    spec : TrainSpec
    grouper_workers : int, default=2
        The distributed grouping's Ray actors.
    scene_workers : int or "auto", default="auto"
        The pseudo-label step's per-scene tasks in flight, as the job's ``--workers``: an
        int >= 1, ``"auto"`` (sized by the cluster) or 0 (the scenes one after another in
        this process, their blocks handed to the grouping from here).

    Raises
    ------
    ConfigError
        ``grouper_workers`` is not an int >= 1, ``scene_workers`` not an int >= 0 or
        ``"auto"``, or ``spec.grouper`` is ``"auto"`` (the job resolves it first:
        :func:`choose_grouper`).
    """
    if isinstance(grouper_workers, bool) or not isinstance(grouper_workers, int) \
            or grouper_workers < 1:
        raise ConfigError(f"grouper_workers: expected an int >= 1, got {grouper_workers!r}")
    if scene_workers != "auto" and (isinstance(scene_workers, bool)
                                    or not isinstance(scene_workers, int) or scene_workers < 0):
        raise ConfigError(f"scene_workers: expected an int >= 0 or 'auto', got "
                          f"{scene_workers!r}")
    if spec.grouper == "auto":
        raise ConfigError("grouper: 'auto' is chosen by the job before training "
                          "(logosp.pipeline.train.choose_grouper); give sparse, dense, kmeans "
                          "or distributed")
    if spec.grouper == "distributed" and spec.grouping is None:
        key = "grouping_" + hashlib.sha256(str(spec.run_dir).encode()).hexdigest()[:12]
        grouping = functools.partial(DistributedSuperpointGrouping, num_workers=grouper_workers,
                                     store=str(spec.store), names=tuple(spec.names), key=key)
        scene_map = spec.scene_map
        if scene_map is None and scene_workers != 0:
            scene_map = functools.partial(map_scene_tasks, store=str(spec.store),
                                          num_workers=scene_workers)
        return dataclasses.replace(spec, grouping=grouping, scene_map=scene_map)
    return spec


def fit(spec: TrainSpec, *, num_workers: int = 0, resume: bool = False, use_gpu: bool = False,
        log: Callable = print, show_progress: bool = True, log_epochs: bool = False,
        max_failures: int = 3, cpus_per_worker: float = 1.0) -> dict:
    """Run (or resume) the training plan: ``num_workers=0`` in this process
    (:func:`logosp.training.driver.fit`), ``>= 1`` on a Ray Train worker group of that size
    (:func:`logosp.distributed.train.fit`, restarting a phase whose worker died up to
    ``max_failures`` times; each worker reserves ``cpus_per_worker`` CPUs and runs that many
    torch threads). The segmentation rounds group with :func:`with_grouping`'s
    grouping (``grouper="distributed"``: on Ray workers, whichever driver trains). Returns
    what they return; ``log_epochs`` adds a log line per epoch."""
    spec = with_grouping(spec)
    if num_workers >= 1:
        return ray_train.fit(spec, num_workers=num_workers, resume=resume, use_gpu=use_gpu,
                             log=log, show_progress=show_progress, log_epochs=log_epochs,
                             max_failures=max_failures, cpus_per_worker=cpus_per_worker)
    return driver.fit(spec, resume=resume, log=log, show_progress=show_progress,
                      log_epochs=log_epochs)
