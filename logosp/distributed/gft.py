"""The sparse GFT grouper with its rows on Ray workers: :class:`DistributedGFTGrouper`.

The algorithm is :func:`logosp.grouping.block_gft.fit_blocks` over
:class:`~logosp.grouping.row_block.RowBlock` objects; this module only places one block in each
of ``num_workers`` Ray actors and moves payloads between them through Ray's object store
(:class:`RayExecutor`): a ``*_send`` call on every actor returns one object per actor
(``num_returns``), and each receiving actor gets the objects addressed to it as arguments, so
rows, queries, edges and halo rows go worker to worker without passing through the driver.
The driver receives only the small reductions of ``fit_blocks`` and, at the end, the labels.
"""

from __future__ import annotations

import logging
import numbers
import os
import time
import warnings

import numpy as np
from sklearn.base import BaseEstimator, ClusterMixin, TransformerMixin
from sklearn.utils.validation import check_is_fitted

from logosp.exceptions import ConfigError, InputError, LogospError
from logosp.grouping.gft import (
    GrouperParameterError,
    Interval,
    Options,
    validate_parameters,
)
from logosp.grouping.row_block import peak_rss_gib
from logosp.utils import check_random_state

__all__ = ["DistributedGFTGrouper", "RayExecutor", "WorkerLostError"]

log = logging.getLogger(__name__)


class WorkerLostError(LogospError, RuntimeError):
    """A Ray worker holding row blocks died during a fit (nothing was labelled)."""


class _BlockActor:
    """A Ray actor holding one :class:`~logosp.grouping.row_block.RowBlock`."""

    def __init__(self, threads: int):
        # read by torch, faiss (OpenMP) and BLAS when they are first imported (lazily: an
        # actor that only checks shards never loads torch)
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(threads)
        # A Ray worker has imported numpy (and with it OpenBLAS, sized to the machine)
        # before this runs, so the variables above come too late for it: two workers of
        # one CPU each ran two BLAS threads each on two cores (benchmarks/README.md).
        from threadpoolctl import threadpool_limits

        self._limits = threadpool_limits(limits=threads)
        self.block = None

    def reset(self, index, n_blocks, dtype):
        """A fresh, empty block (the previous fit's rows freed); peak RSS counted anew."""
        import gc

        from logosp.grouping.row_block import RowBlock, reset_peak_rss

        self.block = None
        gc.collect()
        reset_peak_rss()
        if index is not None:
            self.block = RowBlock(index, n_blocks, dtype)
        return os.getpid()

    @staticmethod
    def _resolve(x):
        import ray

        return ray.get(x) if isinstance(x, ray.ObjectRef) else x

    def describe(self, sources):
        return self.block.describe([(i, self._resolve(d)) for i, d in sources])

    def load(self, sources, n_features):
        return self.block.load([(i, o, self._resolve(d), self._resolve(w))
                                for i, o, d, w in sources], n_features)

    def call(self, method, *args):
        return getattr(self.block, method)(*args)

    def send(self, method, *args):
        out = getattr(self.block, method)(*args)
        return out[0] if len(out) == 1 else tuple(out)

    def recv(self, method, args, *payloads):
        return getattr(self.block, method)(*args, list(payloads))

    def recv_send(self, method, args, send, send_args, *payloads):
        getattr(self.block, method)(*args, list(payloads))
        out = getattr(self.block, send)(*send_args)
        return out[0] if len(out) == 1 else tuple(out)


def _unwrap(exc):
    """The user-facing error inside a Ray task error (our own errors re-raised as they are)."""
    import ray

    if isinstance(exc, (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError)):
        return WorkerLostError(
            f"a grouping worker died during the fit ({type(exc).__name__}); no labels were "
            "produced: rerun the fit (max_retries restarts it automatically) or give the "
            "workers more memory")
    cause = getattr(exc, "cause", None)
    if isinstance(exc, ray.exceptions.RayTaskError) and cause is not None:
        if isinstance(cause, (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError)):
            return _unwrap(cause)
        if isinstance(cause, (LogospError, ValueError, OSError, MemoryError)):
            return cause
    return exc


_POOL: dict = {}  # (Ray job, num_cpus, memory) -> idle actors, reused by the next fit


class RayExecutor:
    """The executor interface of :class:`~logosp.grouping.block_eigen.LocalExecutor` over Ray
    actors, one block each.

    Parameters
    ----------
    n_blocks : int
        Actors to start.
    dtype : str
        Precision of the blocks.
    num_cpus : float, default=1
        CPUs reserved per actor (also its torch / faiss / BLAS threads, at least 1).
    memory : int, optional
        Bytes of memory reserved per actor (Ray's ``memory`` resource).
    start_timeout : float, default=120
        Seconds to wait for the actors to start (too few free CPUs: a clear error).
    reuse : bool, default=True
        Take idle actors left by an earlier executor of this driver (same resources) and leave
        them, emptied, for the next one (:meth:`release`): a segmentation round's fit then
        starts no processes.
    """

    def __init__(self, n_blocks: int, dtype: str = "float64", *, num_cpus: float = 1.0,
                 memory: int | None = None, start_timeout: float = 120.0, reuse: bool = True):
        import ray

        opts = {"num_cpus": num_cpus, "max_restarts": 0, "max_task_retries": 0}
        if memory:
            opts["memory"] = int(memory)
        self._key = (ray.get_runtime_context().get_job_id(), float(num_cpus), memory)
        self._reuse = reuse
        idle = _POOL.get(self._key, []) if reuse else []
        take, _POOL[self._key] = idle[:n_blocks], idle[n_blocks:]
        cls = ray.remote(**opts)(_BlockActor)
        threads = max(1, int(num_cpus))
        self.actors = take + [cls.remote(threads) for _ in range(n_blocks - len(take))]
        self._pending: list = []
        try:
            self.pids = ray.get([a.reset.remote(i, n_blocks, dtype)
                                 for i, a in enumerate(self.actors)], timeout=start_timeout)
        except ray.exceptions.RayActorError:  # an idle actor died meanwhile: start afresh
            self.shutdown()
            self.__init__(n_blocks, dtype, num_cpus=num_cpus, memory=memory,
                          start_timeout=start_timeout, reuse=False)
            return
        except ray.exceptions.GetTimeoutError:
            self.shutdown()
            raise ConfigError(
                f"num_workers={n_blocks}: could not start {n_blocks} workers of num_cpus="
                f"{num_cpus} within {start_timeout:.0f} s (the cluster has "
                f"{ray.cluster_resources().get('CPU', 0):g} CPUs, "
                f"{ray.available_resources().get('CPU', 0):g} free); lower num_workers or "
                "num_cpus_per_worker") from None

    @property
    def n_blocks(self) -> int:
        return len(self.actors)

    def _get(self, refs):
        import ray

        try:
            return ray.get(refs)
        except Exception as exc:  # re-raised as the user-facing error
            raise _unwrap(exc) from None

    def call(self, method: str, *args, wait: bool = True) -> list:
        import ray

        # one store object per large argument, not one per actor
        args = tuple(ray.put(a) if isinstance(a, np.ndarray) and a.nbytes > 1 << 16 else a
                     for a in args)
        refs = [a.call.remote(method, *args) for a in self.actors]
        if not wait:
            self._pending.extend(refs)
            return refs
        return self._get(self._flush(refs))

    def _flush(self, refs: list) -> list:
        """``refs`` after the calls submitted with ``wait=False`` (each actor runs its calls
        in submission order, so these finished before ``refs``; their errors surface here)."""
        pending, self._pending = self._pending, []
        if pending:
            self._get(pending)
        return refs

    def call_each(self, method: str, args_list) -> list:
        if method in ("describe", "load"):
            return self._get([getattr(a, method).remote(*args)
                              for a, args in zip(self.actors, args_list)])
        return self._get([a.call.remote(method, *args)
                          for a, args in zip(self.actors, args_list)])

    def route(self, send: str, send_args: tuple, recv: str, recv_args: tuple,
              send_each=None, wait: bool = True) -> list:
        W = self.n_blocks
        out = []
        for i, a in enumerate(self.actors):
            refs = a.send.options(num_returns=W).remote(
                send, *send_args, *(send_each[i] if send_each else ()))
            out.append([refs] if W == 1 else refs)
        # each receiver gets the objects addressed to it straight from the senders' stores
        refs = [a.recv.remote(recv, recv_args, *[out[i][j] for i in range(W)])
                for j, a in enumerate(self.actors)]
        if not wait:
            # the driver does not wait between chained exchanges (a filter's products):
            # the actors run them back to back as the halo objects arrive
            self._pending.extend(refs)
            return refs
        return self._get(self._flush(refs))

    def route_chain(self, send: str, send_args: tuple, steps: list) -> list:
        W = self.n_blocks

        def split(refs):
            return [refs] if W == 1 else refs

        out = [split(a.send.options(num_returns=W).remote(send, *send_args))
               for a in self.actors]
        for s, (recv, recv_args) in enumerate(steps):
            ins = [[out[i][j] for i in range(W)] for j in range(W)]
            if s == len(steps) - 1:
                out = [a.recv.remote(recv, recv_args, *ins[j])
                       for j, a in enumerate(self.actors)]
            else:
                # one task per actor and step: the exchange's receive and the next send
                out = [split(a.recv_send.options(num_returns=W).remote(
                    recv, recv_args, send, send_args, *ins[j]))
                    for j, a in enumerate(self.actors)]
        return self._get(self._flush(out))

    def release(self) -> None:
        """Empty the actors and keep them for the next executor (``reuse``), else end them."""
        import ray

        if not self._reuse:
            return self.shutdown()
        try:
            ray.get([a.reset.remote(None, 0, "float64") for a in self.actors], timeout=60)
        except Exception:  # one is gone or stuck: end them all
            return self.shutdown()
        _POOL.setdefault(self._key, []).extend(self.actors)
        self.actors = []

    def shutdown(self) -> None:
        """End the actors."""
        import ray

        for a in getattr(self, "actors", []):
            try:
                ray.kill(a, no_restart=True)
            except Exception:  # already gone
                pass
        self.actors = []


def _shard_list(shards):
    import ray

    if isinstance(shards, (np.ndarray, str, os.PathLike, ray.ObjectRef)):
        shards = [shards]
    if not isinstance(shards, (list, tuple)):
        try:
            shards = list(shards)
        except TypeError:
            raise InputError(
                f"shards: expected a list of .npy paths, arrays or Ray ObjectRefs, got "
                f"{type(shards).__name__}") from None
    if len(shards) == 0:
        raise InputError("shards: the list is empty; give at least one shard of features")
    return list(shards)


def _assign(sizes: list[int], n_workers: int) -> list[list[int]]:
    """Shards to workers, largest first to the least loaded (input order kept per worker)."""
    load = [0] * n_workers
    out: list[list[int]] = [[] for _ in range(n_workers)]
    for i in sorted(range(len(sizes)), key=lambda i: -sizes[i]):
        w = int(np.argmin(load))
        out[w].append(i)
        load[w] += sizes[i]
    return [sorted(o) for o in out]


class DistributedGFTGrouper(ClusterMixin, TransformerMixin, BaseEstimator):
    """The sparse GFT grouper (``GFTGrouper(affinity="knn")``) with its rows on Ray workers.

    Every array with one row per superpoint (features, kNN lists, graph rows, eigensolver
    basis, embedding, labels during the fit) lives in ``num_workers`` Ray actors, one row block
    each; the driver holds only reductions (d x d PCA statistics, b x b Gram matrices,
    n_patterns x d frequency features, centroids), bounded samples (quantizer training, K-means
    seeding) and the final labels. See :mod:`logosp.grouping.block_gft` for the stages and
    :mod:`logosp.grouping.block_eigen` for the eigensolver.

    Parameters
    ----------
    n_classes, n_groups, n_neighbors, gamma, n_patterns, pattern_weighting, index, reduce_dim,
    dtype, n_init, tol, max_iter, random_state, verbose
        As :class:`~logosp.grouping.GFTGrouper` with ``affinity="knn"``. ``index``: ``"auto"``
        (exact up to ``exact_max`` rows, IVF beyond), ``"exact"``, ``"flat"`` (exact) or
        ``"ivf"``. ``n_patterns``: an int or ``"auto"`` (:func:`~logosp.grouping.auto_n_patterns` of
        the rows, as ``GFTGrouper``).
        ``tol`` and ``max_iter``: see ``solver``.
    solver : {"chebyshev", "subspace"}, default="chebyshev"
        ``"chebyshev"``: Lanczos behind a Chebyshev filter, the method of
        ``GFTGrouper(solver="chebyshev")``, its basis in the workers' row blocks
        (:func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`); ``tol`` is its
        relative tolerance (as ``GFTGrouper``'s), ``max_iter`` its restarts per cutoff.
        ``"subspace"``: Chebyshev-filtered subspace iteration
        (:func:`~logosp.grouping.block_eigen.chebyshev_eigenpairs`), every basis column moved
        at every product; ``tol`` the residual norm of each wanted pair, ``max_iter`` its
        outer iterations (default 100).
    num_workers : int, default=2
        Ray actors (row blocks).
    num_cpus_per_worker : float, default=1
        CPUs reserved per actor (and its threads).
    memory_per_worker : int, optional
        Bytes reserved per actor (Ray's ``memory`` resource; the scheduler's bound).
    address : str, optional
        Ray cluster to join; default ``$RAY_ADDRESS``, else a local instance is started.
    nprobe, n_candidates, exact_max
        kNN search settings (:func:`~logosp.grouping.build_knn_index`).
    kmeans_sample : int, default=100000
        Embedding rows (about) the K-means seeding is fitted on, on the driver.
    recall_sample : int, default=2000
        Rows (about) whose neighbour lists are checked against exact search (0: skip).
    max_retries : int, default=1
        Fresh fits after a worker dies (with new workers); then :class:`WorkerLostError`.
    keep_workers : bool, default=True
        Leave the (emptied) actors running for the next fit in this driver instead of
        starting new ones each time.
    callback : callable, optional
        ``callback(stage, info)`` on the driver after each stage and each eigensolver
        iteration; ``info["worker_pids"]`` lists the workers' process ids.

    Attributes
    ----------
    labels_ : ndarray of shape (n_samples,), int64
        In the order of the shards' rows.
    cluster_centers_ : ndarray of shape (n_classes, n_features), float32
    eigenvalues_ : ndarray of shape (n_patterns_,), float64
    pattern_groups_ : ndarray of shape (n_patterns_,), int64
    n_patterns_ : int
    captured_energy_ : float
    graph_labels_ : ndarray of shape (n_samples,), int64
        K-means classes before the cosine relabelling.
    n_graph_components_ : int
    solver_ : str
        ``"chebyshev"`` or ``"subspace"``: the solver that produced the patterns (the
        subspace iteration also when the filtered Lanczos found no working cutoff).
    knn_method_ : str
    knn_recall_ : float or None
        recall@n_neighbors of the kNN lists against exact search on a sample.
    cut_edge_share_ : float
        Share of graph entries whose column lives on another worker.
    eigensolver_ : dict
        ``solver``, ``iterations`` (restarts, or outer iterations of the subspace
        iteration), ``products`` (in vectors for the filtered Lanczos, in blocks for the
        subspace iteration), ``max_residual`` (``||M u - mu u||``); the filtered Lanczos
        adds ``lanczos_steps``, ``cutoff``, ``degree`` and ``attempts``, the subspace
        iteration ``block``.
    worker_stats_ : list of dict
        Per worker: pid, rows, peak RSS (GiB), bytes sent per stage.
    driver_peak_rss_gib_ : float
        Peak RSS of the driver process after the fit.
    fit_attempts_ : int
    timings_ : dict of str to float
    n_features_in_ : int

    Examples
    --------
    >>> from logosp.distributed import DistributedGFTGrouper  # doctest: +SKIP
    >>> g = DistributedGFTGrouper(n_classes=20, n_groups=50, num_workers=2).fit(paths)  # doctest: +SKIP
    """

    _parameter_constraints: dict = {
        "n_classes": [Interval(numbers.Integral, 1, None, closed="left")],
        "n_groups": [Interval(numbers.Integral, 1, None, closed="left")],
        "n_neighbors": [Interval(numbers.Integral, 1, None, closed="left")],
        "gamma": [Interval(numbers.Real, 0, None, closed="neither"), Options({"auto"})],
        "n_patterns": [Interval(numbers.Integral, 1, None, closed="left"),
                       Options({"auto"})],
        "pattern_weighting": [Options({"auto", "mean", "amplitude"})],
        "index": [Options({"auto", "exact", "flat", "ivf"})],
        "reduce_dim": [None, Interval(numbers.Integral, 1, None, closed="left"),
                       Options({"auto"})],
        "dtype": [Options({"float64", "float32"})],
        "n_init": [Interval(numbers.Integral, 1, None, closed="left")],
        "tol": [Interval(numbers.Real, 0, None, closed="left")],
        "solver": [Options({"chebyshev", "subspace"})],
        "max_iter": [None, Interval(numbers.Integral, 1, None, closed="left")],
        "random_state": [None, Interval(numbers.Integral, 0, 2**32 - 1, closed="both"),
                         np.random.Generator],
        "verbose": ["verbose"],
        "num_workers": [Interval(numbers.Integral, 1, None, closed="left")],
        "num_cpus_per_worker": [Interval(numbers.Real, 0, None, closed="neither")],
        "memory_per_worker": [None, Interval(numbers.Integral, 1, None, closed="left")],
        "address": [None, str],
        "nprobe": [Interval(numbers.Integral, 1, None, closed="left")],
        "n_candidates": [None, Interval(numbers.Integral, 1, None, closed="left")],
        "exact_max": [Interval(numbers.Integral, 0, None, closed="left")],
        "kmeans_sample": [Interval(numbers.Integral, 1, None, closed="left")],
        "recall_sample": [Interval(numbers.Integral, 0, None, closed="left")],
        "max_retries": [Interval(numbers.Integral, 0, None, closed="left")],
        "keep_workers": ["boolean"],
        "callback": [None, callable],
    }

    def __init__(self, n_classes=20, n_groups=50, *, n_neighbors=10, gamma=1 / 384,
                 n_patterns="auto", pattern_weighting="auto", index="auto", reduce_dim="auto",
                 dtype="float64", n_init=10, tol=1e-6, solver="chebyshev", max_iter=None,
                 random_state=0,
                 verbose=False, num_workers=2, num_cpus_per_worker=1, memory_per_worker=None,
                 address=None, nprobe=8, n_candidates=None, exact_max=50_000,
                 kmeans_sample=100_000, recall_sample=2000, max_retries=1, keep_workers=True, callback=None):
        self.n_classes = n_classes
        self.n_groups = n_groups
        self.n_neighbors = n_neighbors
        self.gamma = gamma
        self.n_patterns = n_patterns
        self.pattern_weighting = pattern_weighting
        self.index = index
        self.reduce_dim = reduce_dim
        self.dtype = dtype
        self.n_init = n_init
        self.tol = tol
        self.solver = solver
        self.max_iter = max_iter
        self.random_state = random_state
        self.verbose = verbose
        self.num_workers = num_workers
        self.num_cpus_per_worker = num_cpus_per_worker
        self.memory_per_worker = memory_per_worker
        self.address = address
        self.nprobe = nprobe
        self.n_candidates = n_candidates
        self.exact_max = exact_max
        self.kmeans_sample = kmeans_sample
        self.recall_sample = recall_sample
        self.max_retries = max_retries
        self.keep_workers = keep_workers
        self.callback = callback

    def _validate(self):
        # GFTGrouper's own checks and error type: both groupers reject a bad parameter
        # alike (scikit-learn's wording, a ValueError and a TypeError)
        validate_parameters(self._parameter_constraints, self.get_params(deep=False),
                            type(self).__name__, GrouperParameterError)
        n_patterns = self.n_patterns  # "auto": resolved once the workers know S
        if n_patterns != "auto" and self.n_groups > n_patterns:
            raise GrouperParameterError(
                f"n_groups={self.n_groups} is larger than n_patterns={n_patterns}: K-means "
                "cannot make more groups than there are patterns; lower n_groups or raise "
                "n_patterns")
        weighting = "amplitude" if self.pattern_weighting == "auto" else self.pattern_weighting
        return (n_patterns if n_patterns == "auto" else int(n_patterns)), weighting

    # ------------------------------------------------------------------------------ fitting
    def fit(self, shards, y=None, sample_weight=None):
        """Group the rows of all shards.

        Parameters
        ----------
        shards : list of str, os.PathLike, ndarray or ray.ObjectRef
            Feature blocks of shape (rows_i, n_features), float16/32/64: ``.npy`` paths (read
            memory-mapped by the workers; the path must be visible to them), arrays (put in the
            object store once) or ObjectRefs of arrays already there. A single array or path
            is one shard. Rows are normalised on the workers.
        y : ignored
        sample_weight : list of array-like, optional
            Per shard, one weight per row (superpoint sizes).

        Returns
        -------
        self
        """
        import ray

        from logosp.distributed.scenes import init_ray
        from logosp.grouping.block_gft import fit_blocks

        n_patterns, weighting = self._validate()
        t0 = time.perf_counter()
        shards = _shard_list(shards)
        if sample_weight is not None:
            if len(sample_weight) != len(shards):
                raise InputError(
                    f"sample_weight: {len(sample_weight)} arrays for {len(shards)} shards; give "
                    "one weight array per shard")
        if isinstance(self.random_state, numbers.Integral):
            seed = int(self.random_state)
        else:
            seed = int(check_random_state(self.random_state).integers(2**31 - 1))
        init_ray(self.address)
        refs = [ray.put(np.asarray(s)) if not isinstance(s, (str, os.PathLike, ray.ObjectRef))
                else s for s in shards]
        attempts = 0
        while True:
            attempts += 1
            ts = time.perf_counter()
            ex = RayExecutor(self.num_workers, self.dtype, num_cpus=self.num_cpus_per_worker,
                             memory=self.memory_per_worker, reuse=self.keep_workers)
            try:
                start_s = time.perf_counter() - ts
                res = self._fit_once(ex, refs, sample_weight, n_patterns, weighting, seed,
                                     fit_blocks)
                ex.release()
                break
            except WorkerLostError as exc:
                ex.shutdown()
                if attempts > self.max_retries:
                    raise WorkerLostError(
                        f"{exc} (after {attempts} attempt(s), max_retries={self.max_retries})"
                    ) from None
                warnings.warn(f"{exc}; retrying with fresh workers (attempt {attempts + 1})",
                              RuntimeWarning, stacklevel=2)
            except BaseException:
                ex.release()  # bad input: the workers are fine, keep them
                raise
        self.labels_ = res["labels"]
        self.graph_labels_ = res["graph_labels"]
        self.cluster_centers_ = res["cluster_centers"]
        self.eigenvalues_ = res["eigenvalues"]
        self.pattern_groups_ = res["pattern_groups"]
        self.n_patterns_ = res["n_patterns"]
        self.captured_energy_ = res["captured_energy"]
        self.n_graph_components_ = res["n_components"]
        self.solver_ = res["eigensolver"]["solver"]
        self.knn_method_ = res["knn_method"]
        self.knn_recall_ = res["knn_recall"]
        self.cut_edge_share_ = res["cut_edge_share"]
        self.eigensolver_ = res["eigensolver"]
        self.n_iter_ = res["eigensolver"]["iterations"]
        self.placement_ = res["block_rows"]
        self.knn_stats_ = {"remote_queries": res["knn_remote_queries"],
                           "rows_asked_elsewhere": res["knn_rows_asked_elsewhere"]}
        self.graph_nnz_ = res["graph_nnz"]
        self.halo_rows_ = res["halo_rows"]
        self.lloyd_iterations_ = res["lloyd_iterations"]
        self.worker_stats_ = res["blocks"]
        self.fit_attempts_ = attempts
        self.timings_ = {"start_workers": start_s, "validate": res["validate_s"],
                         **res["timings"]}
        self.timings_["total"] = time.perf_counter() - t0
        self.n_features_in_ = res["n_features"]
        self.driver_peak_rss_gib_ = peak_rss_gib()
        return self

    def _fit_once(self, ex, refs, sample_weight, n_patterns, weighting, seed, fit_blocks):
        t = time.perf_counter()
        W = ex.n_blocks
        # shapes first (headers only), to check the shards the way GFTGrouper checks X
        spread = [[(i, refs[i]) for i in range(w, len(refs), W)] for w in range(W)]
        shapes = {}
        for part in ex.call_each("describe", [(s,) for s in spread]):
            for i, shape, _ in part:
                shapes[i] = shape
        d = shapes[0][1]
        for i in range(len(refs)):
            rows, width = shapes[i]
            if rows == 0:
                raise InputError(
                    f"shards[{i}]: has 0 sample(s), at least 1 are needed; drop empty shards "
                    "(e.g. scenes without superpoints) before grouping")
            if width != d:
                raise InputError(
                    f"shards[{i}] has {width} features, but shards[0] has {d}; every shard "
                    "must have the same number of features")
        sizes = [shapes[i][0] for i in range(len(refs))]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        weights = [None] * len(refs)
        if sample_weight is not None:
            import ray

            from logosp.grouping.block_gft import check_shard_weight

            weights = [ray.put(check_shard_weight(w, sizes[i], f"sample_weight[{i}]"))
                       for i, w in enumerate(sample_weight)]
        sources = [[(i, int(offsets[i]), refs[i], weights[i]) for i in part]
                   for part in _assign(sizes, W)]
        gamma = 1.0 / d if self.gamma == "auto" else float(self.gamma)
        pids = list(ex.pids)
        cb = None
        if self.callback is not None:
            def cb(stage, info):
                self.callback(stage, {**info, "worker_pids": pids})
        if self.verbose:
            logging.getLogger("logosp.grouping.block_gft").setLevel(logging.INFO)
        validate_s = time.perf_counter() - t
        res = fit_blocks(
            ex, sources, n_features=d, n_classes=self.n_classes, n_groups=self.n_groups,
            n_neighbors=self.n_neighbors, gamma=gamma, n_patterns=n_patterns,
            pattern_weighting=weighting, index=self.index, reduce_dim=self.reduce_dim,
            n_candidates=self.n_candidates, nprobe=self.nprobe, exact_max=self.exact_max,
            n_init=self.n_init, tol=self.tol, solver=self.solver, max_iter=self.max_iter,
            random_state=seed,
            kmeans_sample=self.kmeans_sample, recall_sample=self.recall_sample, callback=cb)
        res["validate_s"] = validate_s
        res["n_features"] = d
        return res

    def fit_predict(self, shards, y=None, sample_weight=None):
        """Fit and return ``labels_``."""
        return self.fit(shards, sample_weight=sample_weight).labels_

    # ---------------------------------------------------------------------------- inference
    def predict(self, X):
        """Class of each row of an in-memory ``X``: cosine argmax to ``cluster_centers_``.

        Returns
        -------
        labels : ndarray of shape (n_samples,), int64
        """
        from logosp.grouping.block_gft import cosine_predict

        check_is_fitted(self)
        return cosine_predict(X, self.cluster_centers_, self.n_features_in_, type(self).__name__)

    def transform(self, X):
        """Cosine similarity of each row to each class centroid, float32 (n_samples, n_classes)."""
        from logosp.grouping.block_gft import cosine_predict

        check_is_fitted(self)
        return cosine_predict(X, self.cluster_centers_, self.n_features_in_, type(self).__name__,
                              similarities=True)

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        return tags
