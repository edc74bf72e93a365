"""The pseudo-label step's superpoint grouping on Ray workers (``grouper="distributed"``).

:class:`DistributedSuperpointGrouping` has the interface of
:class:`~logosp.grouping.SuperpointGrouping` (``add`` per scene, ``group`` once), so the
training layer hands it its per-scene blocks without knowing of Ray. In the pipeline
(:func:`logosp.pipeline.train.with_grouping` gives it the run's store and scenes) each block
is written to the scene store as a per-scene array as it is pooled (by the scene's Ray task
itself, :attr:`~DistributedSuperpointGrouping.block_store`, and deleted once the labels are
in); :meth:`group` makes the
S x D table a dask array over those shards (:meth:`~logosp.data.store.SceneStore.dask_array`)
that :class:`~logosp.distributed.DistributedGFTGrouper` computes with Dask on Ray, so each
chunk is read by a Ray task and kept in the object store of the node that ran it: this
process never holds the table and puts no feature block in Ray's object store. Without a
store, the blocks are put in the object store from this process.

With ``grouper.max_graph_size`` the graph is built on the single process's subsample
(:func:`graph_subsample`, the rows ``GFTGrouper`` draws): Ray tasks pick those rows out of the
chunks and assemble them in the subsample's order, the workers fit on them, and every row is
labelled by the cosine argmax to the class centroids, as ``GFTGrouper`` labels the rows
outside its graph, by one Ray task per chunk.
"""

from __future__ import annotations

import numbers
from typing import Optional, Sequence

import numpy as np

from logosp.distributed.gft import DistributedGFTGrouper
from logosp.exceptions import ConfigError, InputError
from logosp.grouping import auto_n_patterns
from logosp.grouping.steps import checked_init, subsample_rows
from logosp.grouping.superpoint_table import check_superpoint_block
from logosp.utils.random import derive_seed

__all__ = ["DistributedSuperpointGrouping", "graph_subsample", "make_distributed_grouper"]


def graph_subsample(n_rows: int, max_graph_size: Optional[int], random_state: int) -> np.ndarray:
    """The rows the single-process ``GFTGrouper(max_graph_size=..., random_state=...)`` builds
    its graph on, in its order.

    ``GFTGrouper`` draws :func:`~logosp.grouping.steps.subsample_rows` from the stream
    ``np.random.default_rng(derive_seed(random_state, "subsample"))``; this is the same draw
    from the same stream, so both groupers build their graph on the same rows
    (``tests/test_grouper_auto.py`` compares it with ``GFTGrouper.graph_indices_``).

    Parameters
    ----------
    n_rows : int
        Rows of the table.
    max_graph_size : int or None
        ``grouper.max_graph_size``; None: every row.
    random_state : int
        ``grouper.random_state``.

    Returns
    -------
    rows : ndarray of shape (min(n_rows, max_graph_size),), int64
    """
    rng = np.random.default_rng(derive_seed(int(random_state), "subsample"))
    return subsample_rows(n_rows, max_graph_size, rng)


def make_distributed_grouper(g, n_samples: int, **workers) -> DistributedGFTGrouper:
    """The :class:`DistributedGFTGrouper` of the sparse path's settings.

    The same parameters as :func:`logosp.grouping.make_grouper` gives
    ``GFTGrouper(affinity="knn")`` for ``"sparse"``: ``g.n_classes``, ``n_groups``,
    ``n_neighbors``, ``gamma``, ``dtype``, ``n_init``, ``random_state``, and ``g.n_patterns``
    patterns or, when None, :func:`~logosp.grouping.auto_n_patterns` of the ``n_samples``
    graph rows (the sparse path's rule), amplitude-weighted (the sparse path's ``"auto"``
    for an int).

    Parameters
    ----------
    g : GrouperConfig
        ``g.solver`` is the in-process sparse path's eigensolver and is not read (the
        workers run the same Chebyshev-filtered Lanczos on their row blocks,
        ``DistributedGFTGrouper(solver="chebyshev")``); ``g.max_graph_size`` is applied by
        :class:`DistributedSuperpointGrouping`, which fits this grouper on the subsample.
    n_samples : int
        Rows the graph is built on (the subsample's when ``g.max_graph_size`` is set).
    **workers
        Keyword arguments of :class:`DistributedGFTGrouper` (``num_workers``,
        ``num_cpus_per_worker``, ``memory_per_worker``, ``address``, ``keep_workers``...).
    """
    n_patterns = g.n_patterns or auto_n_patterns(g.n_groups, int(n_samples))
    return DistributedGFTGrouper(
        n_classes=g.n_classes, n_groups=g.n_groups, n_neighbors=g.n_neighbors, gamma=g.gamma,
        n_patterns=int(n_patterns), pattern_weighting="amplitude", dtype=g.dtype,
        n_init=g.n_init, random_state=g.random_state, **workers)


def _merged_chunks(sizes: Sequence[int], chunk_rows: int) -> tuple:
    """Rows per chunk when consecutive blocks are gathered until a chunk has at least
    ``chunk_rows`` rows (a block with more is a chunk of its own)."""
    out, acc = [], 0
    for n in sizes:
        acc += int(n)
        if acc >= chunk_rows:
            out.append(acc)
            acc = 0
    if acc:
        out.append(acc)
    return tuple(out)


class DistributedSuperpointGrouping:
    """Superpoint blocks to the scene store (or Ray's object store), grouped on Ray workers.

    The ``TrainSpec.grouping`` of ``grouper="distributed"``
    (:func:`logosp.pipeline.train.with_grouping` passes it with the run's ``store``,
    ``names`` and ``key``): :meth:`add` writes each scene's pooled superpoint features to
    the store as array ``key`` of that scene; :meth:`group` fits a
    :class:`DistributedGFTGrouper` with the sparse path's settings
    (:func:`make_distributed_grouper`) on the dask array of those shards, consecutive scenes
    gathered into chunks of about ``chunk_rows`` rows, every chunk computed by a Ray task.
    Without ``store``, :meth:`add` puts the blocks (gathered to ``chunk_rows`` rows) in
    Ray's object store from this process. The labels agree with
    ``GFTGrouper(affinity="knn")`` (``--grouper sparse``) up to the distributed grouper's
    tolerance (ARI >= 0.95 on the pipeline's stores in the tests), and are the same with or
    without a store.

    Parameters
    ----------
    method : {"distributed"}
        The ``TrainSpec.grouper`` it is made for.
    g : GrouperConfig
        Grouper settings (checked here, before any work). ``g.max_graph_size``: the graph
        is built on :func:`graph_subsample`'s rows, as ``--grouper sparse`` builds it.
    num_workers : int, default=2
        Ray actors holding row blocks (:class:`DistributedGFTGrouper` ``num_workers``).
    num_cpus_per_worker : float, default=1
    memory_per_worker : int, optional
        Bytes reserved per actor.
    address : str, optional
        Ray cluster to join when not connected yet (default ``$RAY_ADDRESS``, else a local
        instance).
    chunk_rows : int, default=65536
        Rows gathered in one chunk (one object in Ray's object store, one shard of the
        grouper; 96 MiB of 384-d float32); a scene with more is a chunk of its own.
    store : str or SceneStore, optional
        The scene store the blocks are written to (every Ray node must see it, as the
        pipeline's stages do); None: blocks go to Ray's object store from this process.
    names : sequence of str, optional
        With ``store``: the scene of each :meth:`add` call, in order.
    key : str, default="grouping_rows"
        With ``store``: the per-scene array the blocks are written as (one per run: a new
        fit of the same run overwrites it); :meth:`group` deletes it from every scene of
        ``names`` once it has the labels (a killed fit leaves it for the next to overwrite).
    keep_workers : bool, default=False
        Keep the actors for this process's next fit (:class:`DistributedGFTGrouper`
        ``keep_workers``); False ends them after :meth:`group`, so that between segmentation
        rounds their CPUs go back to training.

    Attributes
    ----------
    n_rows : int
        Rows added so far.
    n_objects : int
        Chunks the table was grouped from (after :meth:`group`; without a store, the
        objects put so far).
    grouper_ : DistributedGFTGrouper
        The fitted grouper, after :meth:`group`.
    block_store : (str, str) or None
        Where per-scene tasks may write their blocks themselves (:meth:`add_written`).
    supports_warm_start : bool
        True: :meth:`group` takes ``init_eigenvectors`` (the workers' filtered Lanczos
        starts from it, as ``--grouper sparse``'s does) and, with ``g.warm_start`` or an
        ``init_eigenvectors``, sets :attr:`eigenvectors`.
    eigenvectors : ndarray of shape (n_rows, k), float32, or None
        After :meth:`group` with ``g.warm_start`` (or an ``init_eigenvectors``): the
        patterns on all ``n_rows`` rows (zero on rows outside a subsampled graph), for the
        next round's warm start; gathered from the workers only then.

    """

    supports_warm_start = True

    def __init__(self, method: str = "distributed", g=None, *, num_workers: int = 2,
                 num_cpus_per_worker: float = 1, memory_per_worker=None, address=None,
                 chunk_rows: int = 65536, store=None, names: Optional[Sequence[str]] = None,
                 key: str = "grouping_rows", keep_workers: bool = False):
        if method != "distributed":
            raise ConfigError(f"grouper: DistributedSuperpointGrouping runs 'distributed', got "
                              f"{method!r}")
        if g is None:
            raise ConfigError("g: the grouper settings (logosp.config.GrouperConfig) are "
                              "required")
        if isinstance(chunk_rows, bool) or not isinstance(chunk_rows, numbers.Integral) \
                or chunk_rows < 1:
            raise ConfigError(f"chunk_rows: expected an int >= 1, got {chunk_rows!r}")
        if (store is None) != (names is None):
            raise ConfigError("store, names: give both (the blocks are written to the store "
                              "as each named scene's array) or neither")
        if not isinstance(key, str) or not key.isidentifier():
            raise ConfigError(f"key: expected an identifier (a store array name), got {key!r}")
        # every setting checked before any work (GrouperParameterError is a ConfigError)
        make_distributed_grouper(g, 1, num_workers=num_workers,
                                 num_cpus_per_worker=num_cpus_per_worker,
                                 memory_per_worker=memory_per_worker, address=address)._validate()
        self.method = method
        self.g = g
        self.chunk_rows = int(chunk_rows)
        self._workers = dict(num_workers=num_workers, num_cpus_per_worker=num_cpus_per_worker,
                             memory_per_worker=memory_per_worker, address=address,
                             keep_workers=bool(keep_workers))
        self._store_path = store
        self._store_obj = None  # opened at the first add: no work before it
        self._names = None if names is None else [str(n) for n in names]
        self.key = key
        self.n_rows = 0
        self.n_objects = 0
        self.eigenvectors = None
        self._added = 0
        self._written: list = []  # (scene, rows) of the blocks in the store, in order
        self._refs: list = []
        self._sizes: list = []
        self._pending: list = []
        self._pending_rows = 0
        self._width = None

    def add(self, features: np.ndarray) -> None:
        """Take one scene's superpoint features: written to the store as the scene's array
        ``key`` (with a store), else put in Ray's object store with the blocks before it
        while they have fewer than ``chunk_rows`` rows.

        Parameters
        ----------
        features : ndarray of shape (m, D), float32, unit rows
            May have no rows (a scene whose superpoints have no feature).

        Raises
        ------
        InputError
            A block of another width than the blocks before, or more blocks than ``names``.
        """
        features = check_superpoint_block(features)
        if self._names is not None and self._added >= len(self._names):
            raise InputError(f"add: {self._added + 1} blocks for the {len(self._names)} scenes "
                             "named; add one block per scene of names, in order")
        name = None if self._names is None else self._names[self._added]
        self._added += 1
        if features.shape[0] == 0:
            return
        if self._width is None:
            self._width = features.shape[1]
        elif features.shape[1] != self._width:
            raise InputError(f"features: {features.shape[1]} columns, but the blocks before "
                             f"have {self._width}; every scene's features must be as wide")
        self.n_rows += int(features.shape[0])
        if name is not None:
            self._store().write_array(name, self.key, features,
                                      meta={"rows": int(features.shape[0])})
            self._written.append((name, int(features.shape[0])))
            return
        self._pending.append(features)
        self._pending_rows += features.shape[0]
        if self._pending_rows >= self.chunk_rows:
            self._flush()

    @property
    def block_store(self) -> Optional[tuple]:
        """``(store path, key)`` where the scenes' blocks go (None without a store): a
        per-scene task may write its scene's block there itself, as :meth:`add` would
        (``write_array(scene, key, block, meta={"rows": m})``), and report it with
        :meth:`add_written`."""
        if self._names is None:
            return None
        s = self._store_path
        return (str(s.path) if hasattr(s, "path") else str(s)), self.key

    def add_written(self, rows: int, width: int) -> None:
        """Take the next scene's block, already written to :attr:`block_store` by a task
        (none when ``rows`` is 0): as :meth:`add` of that block, its rows never passing
        through this process.

        Parameters
        ----------
        rows : int
            The block's rows.
        width : int
            Its columns.

        Raises
        ------
        InputError
            No store, a block of another width than the blocks before, or more blocks than
            ``names``.
        """
        if self._names is None:
            raise InputError("add_written: this grouping has no store; give its blocks to add")
        if self._added >= len(self._names):
            raise InputError(f"add_written: {self._added + 1} blocks for the "
                             f"{len(self._names)} scenes named; one block per scene of "
                             "names, in order")
        name = self._names[self._added]
        self._added += 1
        if rows == 0:
            return
        if self._width is None:
            self._width = int(width)
        elif int(width) != self._width:
            raise InputError(f"features: {width} columns, but the blocks before have "
                             f"{self._width}; every scene's features must be as wide")
        self.n_rows += int(rows)
        self._written.append((name, int(rows)))

    def _delete_blocks(self) -> None:
        """Remove the store arrays of the blocks (every scene of ``names``: also those a
        killed fit of this key left for scenes without rows now), once the fit has its
        labels, so that a finished run leaves none."""
        if self._names is None:
            return
        store = self._store()
        for name in self._names:
            store.delete_array(name, self.key)
        self._written = []

    def _store(self):
        from logosp.data.store import SceneStore

        if self._store_obj is None:
            s = self._store_path
            self._store_obj = s if isinstance(s, SceneStore) else SceneStore(s, create=False)
        return self._store_obj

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
        self._sizes.append(int(block.shape[0]))
        self.n_objects += 1

    def _table(self) -> tuple:
        """The S x D table and the rows of each of its chunks: the dask array of the store's
        shards (chunks of about ``chunk_rows`` rows), or the objects put from this process."""
        if self._store_path is None:
            self._flush()
            # handed over: Ray frees the objects once the fit is done with them
            refs, sizes, self._refs, self._sizes = self._refs, self._sizes, [], []
            return refs, sizes
        arr, _ = self._store().dask_array(self.key, [n for n, _ in self._written])
        chunks = _merged_chunks([m for _, m in self._written], self.chunk_rows)
        self.n_objects = len(chunks)
        return arr.rechunk({0: chunks, 1: -1}), chunks

    def group(self, init_eigenvectors=None):
        """Group every row added, in order, on Ray workers.

        Parameters
        ----------
        init_eigenvectors : ndarray of shape (n_rows, k), optional
            Warm start of the workers' eigensolver (``DistributedGFTGrouper.fit``'s
            argument, checked as ``GFTGrouper.fit`` checks it): the previous round's
            patterns carried over to these rows. With ``max_graph_size`` only the graph
            rows are used, as ``GFTGrouper`` uses them.

        Returns
        -------
        labels : ndarray of shape (n_rows,), int64
        centroids : ndarray of shape (n_classes, D), float32, unit rows
        info : dict
            ``method``, ``n_patterns``, ``captured_energy``, ``timings``, the eigensolver's
            ``solver``, ``n_iter`` and ``solver_info`` (as the in-process paths; with
            ``init_eigenvectors``, ``warm_start``) and ``num_workers``, ``n_objects``,
            ``knn_recall``, ``worker_rows`` and ``worker_peak_rss_gib`` (per worker),
            ``driver_peak_rss_gib``; with ``max_graph_size``, ``n_graph_rows``.

        Raises
        ------
        InputError
            No row was added, fewer graph rows than classes, or an ``init_eigenvectors``
            of another shape than (n_rows, k) or not finite.
        """
        if self.n_rows == 0:
            raise InputError("no superpoint has a feature: check that the features stage ran "
                             "and that frames see the points")
        g = self.g
        init = _check_init(init_eigenvectors, self.n_rows)
        table, sizes = self._table()
        gidx = graph_subsample(self.n_rows, g.max_graph_size, g.random_state)
        if gidx.size < g.n_classes:
            raise InputError(f"max_graph_size: {gidx.size} graph rows are fewer than "
                             f"n_classes={g.n_classes}")
        est = make_distributed_grouper(g, gidx.size, **self._workers)
        # the patterns are gathered from the workers only for a next round's warm start
        est.set_params(keep_eigenvectors=bool(g.warm_start) or init is not None)
        if gidx.size == self.n_rows:
            labels = np.asarray(est.fit_predict(table, init_eigenvectors=init), np.int64)
        else:
            labels = _fit_subsample(est, table, sizes, gidx,
                                    None if init is None else init[gidx])
        self.eigenvectors = None
        if est.eigenvectors_ is not None:
            U = np.zeros((self.n_rows, est.eigenvectors_.shape[1]), np.float32)
            U[gidx] = est.eigenvectors_
            self.eigenvectors = U
        del table
        self._delete_blocks()  # the labels are in: the per-run arrays are done with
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
                "driver_peak_rss_gib": round(float(est.driver_peak_rss_gib_), 3),
                "solver": est.solver_, "n_iter": int(est.n_iter_),
                "solver_info": dict(est.eigensolver_)}
        if init is not None:
            info["warm_start"] = True
        if gidx.size < self.n_rows:
            info["n_graph_rows"] = int(gidx.size)
        return labels, np.asarray(est.cluster_centers_, np.float32), info


def _check_init(init, n_rows: int):
    """``group``'s ``init_eigenvectors`` as float64, checked as ``GFTGrouper.fit`` checks it
    (on every row, before a subsampled graph's rows are taken), or None."""
    return checked_init(init, n_rows)


def _fit_subsample(est: DistributedGFTGrouper, table, sizes: Sequence[int],
                   gidx: np.ndarray, init=None) -> np.ndarray:
    """Fit ``est`` on rows ``gidx`` of ``table`` (in that order) and label every row by the
    cosine argmax to its centroids, the rows staying on the cluster.

    Ray tasks pick each chunk's graph rows (where the chunk is), then assemble them into
    ``est.num_workers`` shards in ``gidx``'s order (only the subsample moves: at most
    ``max_graph_size`` rows); after the fit one task per chunk labels its rows
    (``est.predict``: ``GFTGrouper``'s labelling of every row, its graph's included). The
    driver receives the labels alone.

    Parameters
    ----------
    est : DistributedGFTGrouper
        Not fitted yet.
    table : dask array of shape (S, D), or list of ray.ObjectRef
        The chunks, in row order.
    sizes : sequence of int
        Rows of each chunk (none empty).
    gidx : ndarray of shape (m,), int64
        :func:`graph_subsample`'s rows.
    init : ndarray of shape (m, k), optional
        The warm start's rows of ``gidx`` (``est.fit``'s ``init_eigenvectors``).

    Returns
    -------
    labels : ndarray of shape (S,), int64
    """
    import ray

    from logosp.distributed.gft import _dask_shards
    from logosp.distributed.scenes import init_ray

    init_ray(est.address)
    chunks = _dask_shards(table) if hasattr(table, "__dask_graph__") else list(table)
    # no CPU reserved: the pieces are small next to the fit, and the grouping's actors
    # may hold every CPU of the cluster while these run
    take, assemble, predict = (ray.remote(num_cpus=0)(f)
                               for f in (_take_rows, _assemble_rows, _predict_rows))
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    owner = np.searchsorted(offsets, gidx, side="right") - 1  # the chunk of each graph row
    # per chunk its graph rows, in gidx's order; each graph row's place in its chunk's pick
    picks, place = {}, np.empty(gidx.size, np.int64)
    for c in np.unique(owner):
        at = np.flatnonzero(owner == c)
        place[at] = np.arange(at.size)
        picks[int(c)] = take.remote(chunks[c], gidx[at] - offsets[c])
    shards = []
    for part in np.array_split(np.arange(gidx.size), est.num_workers):
        if part.size:
            used = np.unique(owner[part])
            shards.append(assemble.remote(np.searchsorted(used, owner[part]), place[part],
                                          *[picks[int(c)] for c in used]))
    del picks
    est.fit(shards, init_eigenvectors=init)
    del shards
    fitted = ray.put(est)  # the centroids, once for all the chunks' tasks
    return np.concatenate(ray.get([predict.remote(fitted, c) for c in chunks]))


def _take_rows(chunk: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Rows ``rows`` of one chunk (a Ray task, where the chunk is)."""
    return np.ascontiguousarray(chunk[rows])


def _assemble_rows(which: np.ndarray, place: np.ndarray, *picks: np.ndarray) -> np.ndarray:
    """One shard of the subsample: row ``i`` is row ``place[i]`` of ``picks[which[i]]``."""
    out = np.empty((which.size, picks[0].shape[1]), picks[0].dtype)
    for i, p in enumerate(picks):
        at = which == i
        out[at] = p[place[at]]
    return out


def _predict_rows(est: DistributedGFTGrouper, chunk: np.ndarray) -> np.ndarray:
    """The class of each row of one chunk (a Ray task, where the chunk is)."""
    return np.asarray(est.predict(chunk), np.int64)
