"""The pseudo-label step's superpoint grouping on Ray workers (``grouper="distributed"``).

:class:`DistributedSuperpointGrouping` has the interface of
:class:`~logosp.grouping.SuperpointGrouping` (``add`` per scene, ``group`` once), so the
training layer hands it its per-scene blocks without knowing of Ray: each block goes into
Ray's object store as it is pooled (small scenes are put together, up to ``chunk_rows`` rows
an object), and :class:`~logosp.distributed.DistributedGFTGrouper` groups the stored objects on
its workers. The process making the pseudo-labels never holds the S x D table; it keeps the
object references, at most one chunk being filled, and the S labels.
"""

from __future__ import annotations

import numbers

import numpy as np

from logosp.distributed.gft import DistributedGFTGrouper
from logosp.exceptions import ConfigError, InputError
from logosp.grouping import auto_n_patterns
from logosp.grouping.superpoint_table import check_superpoint_block

__all__ = ["DistributedSuperpointGrouping", "make_distributed_grouper"]


def make_distributed_grouper(g, n_samples: int, **workers) -> DistributedGFTGrouper:
    """The :class:`DistributedGFTGrouper` of the sparse path's settings.

    The same parameters as :func:`logosp.grouping.make_grouper` gives
    ``GFTGrouper(affinity="knn")`` for ``"sparse"``: ``g.n_classes``, ``n_groups``,
    ``n_neighbors``, ``gamma``, ``dtype``, ``n_init``, ``random_state``, and ``g.n_patterns``
    patterns or, when None, :func:`~logosp.grouping.auto_n_patterns` of ``n_samples`` rows
    (the sparse path's rule), amplitude-weighted (the sparse path's ``"auto"`` for an int).

    Parameters
    ----------
    g : GrouperConfig
        ``g.solver`` is the in-process sparse path's eigensolver and is not read (the
        workers run the same Chebyshev-filtered Lanczos on their row blocks,
        ``DistributedGFTGrouper(solver="chebyshev")``); ``g.max_graph_size`` must be None.
    n_samples : int
        Superpoints to group.
    **workers
        Keyword arguments of :class:`DistributedGFTGrouper` (``num_workers``,
        ``num_cpus_per_worker``, ``memory_per_worker``, ``address``, ``keep_workers``...).

    Raises
    ------
    ConfigError
        ``g.max_graph_size`` is set: the distributed grouper groups every superpoint.
    """
    if g.max_graph_size is not None:
        raise ConfigError(
            f"grouper.max_graph_size={g.max_graph_size}: the distributed grouper groups every "
            "superpoint and has no graph subsample; set grouper.max_graph_size=null "
            "(--set grouper.max_graph_size=null) or use --grouper sparse")
    n_patterns = g.n_patterns or auto_n_patterns(g.n_groups, int(n_samples))
    return DistributedGFTGrouper(
        n_classes=g.n_classes, n_groups=g.n_groups, n_neighbors=g.n_neighbors, gamma=g.gamma,
        n_patterns=int(n_patterns), pattern_weighting="amplitude", dtype=g.dtype,
        n_init=g.n_init, random_state=g.random_state, **workers)


class DistributedSuperpointGrouping:
    """Superpoint blocks into Ray's object store as they come, grouped on Ray workers.

    The ``TrainSpec.grouping`` of ``grouper="distributed"``
    (:func:`logosp.pipeline.train.fit` passes it): :meth:`add` puts each scene's pooled
    superpoint features in Ray's object store at once (scenes with fewer than
    ``chunk_rows`` rows are put together, so an object holds up to about ``chunk_rows``
    rows); :meth:`group` fits a :class:`DistributedGFTGrouper` with the sparse path's
    settings (:func:`make_distributed_grouper`) on the stored objects, which its workers
    fetch from the store themselves. The labels agree with
    ``GFTGrouper(affinity="knn")`` (``--grouper sparse``) up to the distributed grouper's
    tolerance (ARI >= 0.95 on the pipeline's stores in the tests).

    Parameters
    ----------
    method : {"distributed"}
        The ``TrainSpec.grouper`` it is made for.
    g : GrouperConfig
        Grouper settings; ``max_graph_size`` must be None (checked here, before any work).
    num_workers : int, default=2
        Ray actors holding row blocks (:class:`DistributedGFTGrouper` ``num_workers``).
    num_cpus_per_worker : float, default=1
    memory_per_worker : int, optional
        Bytes reserved per actor.
    address : str, optional
        Ray cluster to join when not connected yet (default ``$RAY_ADDRESS``, else a local
        instance).
    chunk_rows : int, default=65536
        Rows gathered before one ``ray.put`` (the most this process holds at once: 96 MiB
        of 384-d float32); a scene with more is put on its own.

    Attributes
    ----------
    n_rows : int
        Rows added so far.
    n_objects : int
        Objects put in the store so far.
    grouper_ : DistributedGFTGrouper
        The fitted grouper, after :meth:`group`.

    Notes
    -----
    The workers are ended after each :meth:`group` (``keep_workers=False``): between
    segmentation rounds their CPUs go back to training.
    """

    def __init__(self, method: str = "distributed", g=None, *, num_workers: int = 2,
                 num_cpus_per_worker: float = 1, memory_per_worker=None, address=None,
                 chunk_rows: int = 65536):
        if method != "distributed":
            raise ConfigError(f"grouper: DistributedSuperpointGrouping runs 'distributed', got "
                              f"{method!r}")
        if g is None:
            raise ConfigError("g: the grouper settings (logosp.config.GrouperConfig) are "
                              "required")
        if isinstance(chunk_rows, bool) or not isinstance(chunk_rows, numbers.Integral) \
                or chunk_rows < 1:
            raise ConfigError(f"chunk_rows: expected an int >= 1, got {chunk_rows!r}")
        # every setting checked before any work (GrouperParameterError is a ConfigError)
        make_distributed_grouper(g, 1, num_workers=num_workers,
                                 num_cpus_per_worker=num_cpus_per_worker,
                                 memory_per_worker=memory_per_worker, address=address)._validate()
        self.method = method
        self.g = g
        self.chunk_rows = int(chunk_rows)
        self._workers = dict(num_workers=num_workers, num_cpus_per_worker=num_cpus_per_worker,
                             memory_per_worker=memory_per_worker, address=address,
                             keep_workers=False)
        self.n_rows = 0
        self.n_objects = 0
        self._refs: list = []
        self._pending: list = []
        self._pending_rows = 0
        self._width = None

    def add(self, features: np.ndarray) -> None:
        """Put one scene's superpoint features in Ray's object store (with the blocks before
        it while they have fewer than ``chunk_rows`` rows).

        Parameters
        ----------
        features : ndarray of shape (m, D), float32, unit rows
            May have no rows (a scene whose superpoints have no feature).
        """
        features = check_superpoint_block(features)
        if features.shape[0] == 0:
            return
        if self._width is None:
            self._width = features.shape[1]
        elif features.shape[1] != self._width:
            raise InputError(f"features: {features.shape[1]} columns, but the blocks before "
                             f"have {self._width}; every scene's features must be as wide")
        self._pending.append(features)
        self._pending_rows += features.shape[0]
        self.n_rows += int(features.shape[0])
        if self._pending_rows >= self.chunk_rows:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        import ray

        from logosp.distributed.scenes import init_ray

        init_ray(self._workers["address"])
        block = (self._pending[0] if len(self._pending) == 1
                 else np.concatenate(self._pending))
        self._pending, self._pending_rows = [], 0
        self._refs.append(ray.put(block))
        self.n_objects += 1

    def group(self):
        """Group every row added, in order, on Ray workers.

        Returns
        -------
        labels : ndarray of shape (n_rows,), int64
        centroids : ndarray of shape (n_classes, D), float32, unit rows
        info : dict
            ``method``, ``n_patterns``, ``captured_energy``, ``timings`` (as the in-process
            paths) and ``num_workers``, ``n_objects``, ``knn_recall``, ``worker_rows`` and
            ``worker_peak_rss_gib`` (per worker), ``driver_peak_rss_gib``.

        Raises
        ------
        InputError
            No row was added.
        """
        self._flush()
        if self.n_rows == 0:
            raise InputError("no superpoint has a feature: check that the features stage ran "
                             "and that frames see the points")
        est = make_distributed_grouper(self.g, self.n_rows, **self._workers)
        refs, self._refs = self._refs, []  # the store frees the objects once the fit is done
        labels = np.asarray(est.fit_predict(refs), np.int64)
        del refs
        self.grouper_ = est
        recall = est.knn_recall_
        info = {"method": self.method, "n_patterns": int(est.n_patterns_),
                "captured_energy": float(est.captured_energy_),
                "timings": {k: round(float(v), 3) for k, v in est.timings_.items()},
                "num_workers": int(est.num_workers), "n_objects": self.n_objects,
                "knn_recall": None if recall is None else round(float(recall), 4),
                "worker_rows": [int(s["rows"]) for s in est.worker_stats_],
                "worker_peak_rss_gib": [round(float(s["peak_rss_gib"]), 3)
                                        for s in est.worker_stats_],
                "driver_peak_rss_gib": round(float(est.driver_peak_rss_gib_), 3)}
        return labels, np.asarray(est.cluster_centers_, np.float32), info
