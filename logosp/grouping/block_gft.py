"""The sparse GFT grouper over row blocks: every S-row array stays in the blocks.

:func:`fit_blocks` runs the stages of ``GFTGrouper(affinity="knn")`` on an executor of
:class:`~logosp.grouping.row_block.RowBlock` objects (in this process:
:class:`~logosp.grouping.block_eigen.LocalExecutor`; over Ray actors:
:mod:`logosp.distributed.gft`). The caller holds only what does not grow with S beyond the
final labels: PCA statistics (d x d), a bounded sample for the quantizer (<= 55 rows per cell)
and for the K-means seeding (<= ``kmeans_sample`` rows of the n_groups-wide embedding), the
cell centroids, the eigensolver's small projected matrices and reductions (at most
1.5 n_patterns square), the n_patterns x d frequency features and the centroids.

Stages:

1. **load** -- each block reads its shards (memory-mapped ``.npy`` or arrays) and checks them.
2. **placement** -- PCA from summed d x d statistics (of a hash sample of about
   100,000 rows beyond that many); a coarse quantizer (the IVF cells,
   ``round(2 sqrt(S))``) trained on a sample; cells assigned to blocks by a K-means of the
   cell centroids weighted by their counts and then balanced (each block within 2 % of S / W);
   every row moved to the block owning its cell. Neighbours are similar features, so most
   kNN edges stay inside a block (``cut_edge_share``).
3. **knn** -- each block indexes its own rows (IVF with the shared cells, or exact); each row
   is searched in its own block and, for IVF, in the blocks owning the other cells its search
   probes (the same candidates a single IVF index over all rows would visit; exact search asks
   every block); candidates merged, re-ranked in full dimension, top k kept. recall@k against
   exact search over all blocks on a hash-sampled set of rows.
4. **affinity** -- ``max(W, W^T)`` with reversed edges sent to the owner of their row; halo
   lists; degrees; ``M = D^{-1/2} W D^{-1/2}``; connected components (local components joined
   through cut edges by a union-find over the components only).
5. **eigensolver** -- :func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`
   (``solver="chebyshev"``, falling back to the subspace iteration when no filter cutoff
   works; from a warm start's rows, moved to their owners first, when given:
   :class:`WarmStart`) or :func:`~logosp.grouping.block_eigen.chebyshev_eigenpairs`
   (``solver="subspace"``). When the caller's blocks can read their shards again
   (``Checkpoint.reread``, as :class:`~logosp.distributed.gft.DistributedGFTGrouper`
   sets it), no block holds its features during it (they are the largest array and the
   eigensolver never reads them) and each reads them again from the shards, bit for bit,
   in stage **reread** after it; the graph is let go of at its end.
6. **patterns** -- frequency features ``U^T F`` as per-block partial sums; the pattern
   K-means (n_patterns rows) as in GFTGrouper; group embedding ``V`` per block.
7. **kmeans_embedding** -- scikit-learn K-means (k-means++, ``n_init`` restarts) on a
   hash-sampled subset of V's rows, then Lloyd iterations over all rows (per-block centroid
   partial sums) until no label changes; the embedding then let go of.
8. **label** -- class centroids from per-block partial sums; cosine argmax per block.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from logosp.exceptions import ConvergenceWarning, InputError
from logosp.grouping.block_eigen import (Executor, _sum, block_canonical_sign,
                                         chebyshev_eigenpairs, filtered_lanczos_eigenpairs)
from logosp.grouping.kmeans import kmeans
from logosp.grouping.knn_graph import _PCA_ROWS, knn_settings, pca_from_sums
from logosp.grouping.row_block import PLACED, RELOADED, Basis, RowBlock
from logosp.grouping.steps import (
    auto_n_patterns,
    between_component_basis,
    check_n_patterns,
    cosine_argmax,
    group_patterns,
    report_components,
    select_patterns,
    unit_centroids,
)
from logosp.utils import derive_seed

__all__ = ["Checkpoint", "WarmStart", "balance_cells", "check_shard_weight", "cosine_predict",
           "fit_blocks"]

log = logging.getLogger(__name__)


def balance_cells(centroids: np.ndarray, counts: np.ndarray, n_blocks: int, *,
                  random_state: int = 0, slack: float = 0.02) -> np.ndarray:
    """Assign quantizer cells to ``n_blocks`` blocks: nearby cells together, loads balanced.

    A K-means of the cell centroids (weighted by their row counts) into ``n_blocks`` groups,
    then greedy moves of the cells cheapest to move (smallest increase of squared distance to
    their group's centre) out of any block above ``(1 + slack) * S / n_blocks``.

    Returns
    -------
    owner : ndarray of shape (n_cells,), int64
    """
    n_cells = centroids.shape[0]
    if n_blocks == 1:
        return np.zeros(n_cells, dtype=np.int64)
    from sklearn.cluster import KMeans

    counts = np.asarray(counts, dtype=np.int64)
    nz = counts > 0
    C = centroids.astype(np.float64)
    k = min(n_blocks, int(nz.sum()))
    km = KMeans(k, n_init=4, random_state=random_state).fit(C[nz], sample_weight=counts[nz])
    G = km.cluster_centers_
    if k < n_blocks:  # fewer non-empty cells than blocks: the rest stay empty
        G = np.concatenate([G, np.repeat(G[:1], n_blocks - k, axis=0)])
    D = ((C[:, None, :] - G[None, :, :]) ** 2).sum(-1)
    owner = D.argmin(1)
    owner[nz] = km.labels_
    cap = int(math.ceil(counts.sum() / n_blocks * (1.0 + slack)))
    load = np.bincount(owner, weights=counts, minlength=n_blocks)
    for _ in range(n_cells):
        over = int(load.argmax())
        if load[over] <= cap:
            break
        cells = np.flatnonzero((owner == over) & nz)
        cost = D[cells] - D[cells, over][:, None]
        room = cap - load
        cost[:, over] = np.inf
        cost[counts[cells][:, None] > room[None, :]] = np.inf
        if not np.isfinite(cost).any():
            break
        i, g = np.unravel_index(np.argmin(cost), cost.shape)
        c = cells[i]
        owner[c] = g
        load[over] -= counts[c]
        load[g] += counts[c]
    return owner.astype(np.int64)


def cosine_predict(X, centers: np.ndarray, n_features: int, owner: str,
                   similarities: bool = False) -> np.ndarray:
    """Labels (int64, cosine argmax) or cosine similarities (float32) of the rows of an
    in-memory ``X`` to unit ``centers``, ``X`` checked as GFTGrouper checks it."""
    from logosp.grouping._validation import check_features

    F = check_features(X, name="X", dtype=np.float32, n_features=n_features, owner=owner)
    C = np.asarray(centers, dtype=np.float32)
    if similarities:
        return (F @ C.T).astype(np.float32)
    return cosine_argmax(F, C)


def check_shard_weight(weight, n_rows: int, name: str) -> np.ndarray:
    """One shard's sample weights checked as GFTGrouper checks ``sample_weight``."""
    from logosp.grouping._validation import check_sample_weight

    return check_sample_weight(weight, n_rows, name=name)


def _contiguous_map(mass: np.ndarray) -> np.ndarray:
    """Cluster numbers -> 0..m-1 over the non-empty ones, in order (as a LabelEncoder)."""
    present = mass > 0
    mapping = np.full(mass.size, -1, dtype=np.int64)
    mapping[present] = np.arange(int(present.sum()))
    return mapping


class WarmStart(NamedTuple):
    """A warm start of :func:`fit_blocks`'s eigensolver: approximate eigenvectors of the
    graph (S x ``n_columns``, e.g. the previous round's patterns carried over to these rows),
    given to the blocks in parts of consecutive input rows; each block reads its parts (in
    the process that holds it: the executor's ``call_each`` of
    :meth:`RowBlock.init_load`) and the rows then go to the blocks that own them.

    Attributes
    ----------
    parts : list of lists
        Per block, ``(row_offset, rows, data)`` tuples: ``data`` holds input rows
        ``row_offset:row_offset + rows``, float64 (an array, or what the executor resolves
        to one: a Ray ObjectRef on :class:`~logosp.distributed.gft.RayExecutor`). Every
        input row in exactly one part.
    n_columns : int
        Columns ``k`` of the block.
    """

    parts: list
    n_columns: int

    def ranges(self, S: int) -> np.ndarray:
        """``(block, start, stop)`` of every part (int64, sorted by start), checked to
        cover the ``S`` input rows once."""
        r = sorted((int(o), int(o) + int(m), b) for b, ps in enumerate(self.parts)
                   for o, m, _ in ps)
        out = np.array([(b, a, z) for a, z, b in r], dtype=np.int64).reshape(-1, 3)
        stops = np.concatenate([[0], out[:, 2]])
        if out.shape[0] == 0 or (out[:, 1] != stops[:-1]).any() or stops[-1] != S:
            raise InputError(
                f"init_eigenvectors: the parts must cover the {S} input rows once, in "
                "consecutive ranges; give one row per row of X")
        return out


#: Own rows per block and kNN exchange (the query runs of stage 3).
_KNN_RUN_ROWS = 131072
#: Loaded rows per block and placement exchange (stage 2).
_PLACE_RUN_ROWS = 131072


#: The ``stacklevel`` of a warning raised in :func:`fit_blocks` itself: the line of
#: ``DistributedGFTGrouper.fit`` that runs an attempt (``fit_blocks`` <- ``_fit_once`` <-
#: ``fit``). Its stage functions, one frame deeper, add one to point at the same line.
_CALLER_LEVEL = 3


class Checkpoint:
    """What a :func:`fit_blocks` call keeps after each completed stage of :data:`STAGES`,
    to resume there after a lost worker instead of starting over.

    Attributes
    ----------
    done : int
        Index in :data:`STAGES` of the last stage completed (-1: none).
    values : dict
        The driver's results of the stages completed (row counts, cells, components, the
        eigenvalues, pattern groups, ...).
    rows : list or None
        Per block, the executor's handle of its state after the placement
        (``ex.snapshot()``): its rows' numbers and weights, not their features
        (:data:`~logosp.grouping.row_block.RELOADED`: a restored block gets them again from
        the shards by route when a stage reads them); None for an executor without
        snapshots (in-process blocks).
    blocks : list or None
        Per block, its state after the last stage completed, rows left out.
    reread : bool
        Set by a caller whose blocks can read their shards again
        (:class:`~logosp.distributed.gft.DistributedGFTGrouper`): the blocks then let go
        of their features from the graph stage to the end of the eigensolver.
    timings : dict of str to float
        Seconds per stage over every attempt.
    resumes : int
        Times a fit resumed from this checkpoint.
    """

    #: The stages a fit resumes after, in order (``"knn"`` includes the recall check).
    STAGES = ("placement", "knn", "affinity", "eigensolver", "kmeans_embedding")

    def __init__(self):
        self.done = -1
        self.values: dict = {}
        self.info: dict = {}
        self.rows = self.blocks = None
        self.reread = False
        self.timings: dict = {}
        self.resumes = 0
        self._pending = None

    @property
    def stage(self) -> str | None:
        """The last stage completed, or None."""
        return None if self.done < 0 else self.STAGES[self.done]

    def level(self, stage: str) -> int:
        return self.STAGES.index(stage)

    def snap(self, ex) -> None:
        """The blocks' state, taken at the end of a stage before its callback runs."""
        snapshot = getattr(ex, "snapshot", None)
        self._pending = None if snapshot is None else snapshot(
            exclude=RELOADED if self.rows is None else RELOADED + PLACED)

    def commit(self, run: _Run, stage: str, **values) -> None:
        """``stage`` completed: the driver's ``values`` and the blocks' state taken by
        :meth:`snap` become the point to resume from (the previous one is let go)."""
        self.values.update(values)
        self.info = dict(run.info)
        if self._pending is not None:
            if self.rows is None:
                self.rows = self._pending
            else:
                if self.blocks is not None:
                    _let_go(run.ex, self.blocks)
                self.blocks = self._pending
        self._pending = None
        self.done = self.level(stage)

    def forget(self, ex) -> None:
        """Nothing to resume from (its blocks' checkpoints lost): the next attempt starts
        at the beginning; the timings and resume count stay."""
        for snap in (self.rows, self.blocks, self._pending):
            if snap is not None:
                _let_go(ex, snap)
        self.done = -1
        self.values, self.info = {}, {}
        self.rows = self.blocks = self._pending = None


def _let_go(ex, snapshot) -> None:
    """Tell an executor with snapshots that ``snapshot`` is no longer needed (its files
    can go: :meth:`~logosp.distributed.gft.RayExecutor.let_go`)."""
    let_go = getattr(ex, "let_go", None)
    if let_go is not None:
        let_go(snapshot)


@dataclass
class _Run:
    """What the stages of one :func:`fit_blocks` call share.

    Attributes
    ----------
    ex : executor
        Over the row blocks.
    callback : callable or None
        ``callback(stage, info)`` of :func:`fit_blocks`.
    timings : dict of str to float
        Seconds per stage, summed over repeats (and over the attempts of a resumed fit).
    info : dict
        The result's entries the stages add (placement runs, block rows, kNN exchange
        counts, graph statistics, eigensolver and Lloyd counts, per-block statistics),
        in the order they are made.
    ck : Checkpoint or None
        Where the completed stages are kept.
    log_level : int
        Of each stage's line on the ``logosp.grouping.block_gft`` logger (INFO when the
        estimator is ``verbose``).
    """

    ex: Executor
    callback: object = None
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    ck: Checkpoint | None = None
    log_level: int = logging.DEBUG
    _t: float = field(default_factory=time.perf_counter)

    def resume(self, ck: Checkpoint) -> None:
        """Share ``ck``'s timings; after a completed stage, start from its state."""
        self.ck = ck
        self.timings = ck.timings
        if ck.done >= 0:
            self.info = dict(ck.info)
            ck.resumes += 1
            log.info("DistributedGFT: resuming after stage %s", ck.stage)

    def begin(self, name: str) -> None:
        """Stage ``name`` starts (the executor names it in a lost worker's error)."""
        self.ex.stage = name

    def stage(self, name: str, snapshot: bool = False, **extra) -> None:
        """End stage ``name``: add its seconds to ``timings``, log them, keep the blocks'
        state (``snapshot``: a stage :meth:`Checkpoint.commit` follows), call back."""
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + now - self._t
        log.log(self.log_level, "DistributedGFT: %s %.2fs", name, now - self._t)
        if snapshot and self.ck is not None:
            self.ck.snap(self.ex)
        self._t = time.perf_counter()
        if self.callback is not None:
            self.callback(name, extra)


def fit_blocks(ex: Executor, sources: list, *, n_features: int, n_classes: int, n_groups: int,
               n_neighbors: int, gamma: float, n_patterns, pattern_weighting: str,
               index: str = "auto", reduce_dim="auto", n_candidates: int | None = None,
               nprobe: int = 8, exact_max: int = 50_000, n_init: int = 10, tol: float = 1e-6,
               max_iter: int | None = None, random_state: int = 0,
               kmeans_sample: int = 100_000, kmeans_max_iter: int = 100,
               recall_sample: int = 500, solver: str = "chebyshev", callback=None,
               checkpoint: Checkpoint | None = None, warm_start: WarmStart | None = None,
               keep_eigenvectors: bool = False, verbose: bool = False) -> dict:
    """Fit the sparse GFT grouper on row blocks.

    Parameters
    ----------
    ex : executor
        Over ``n_blocks`` fresh :class:`~logosp.grouping.row_block.RowBlock` objects.
    sources : list of lists
        Per block: ``(shard_number, row_offset, data, weight)`` tuples
        (see :meth:`RowBlock.load`).
    n_features : int
        Width of every shard.
    n_classes, n_groups, n_neighbors, gamma, pattern_weighting, index, reduce_dim, n_init,
    tol, max_iter
        As :class:`~logosp.grouping.GFTGrouper` (``gamma`` a number, ``n_patterns`` an int
        or ``"auto"`` (:func:`~logosp.grouping.auto_n_patterns` of the rows),
        ``pattern_weighting`` ``"mean"`` or ``"amplitude"``, ``index`` ``"auto"``, ``"exact"``,
        ``"flat"`` (= exact) or ``"ivf"``).
    n_candidates, nprobe, exact_max
        As :func:`~logosp.grouping.build_knn_index`.
    random_state : int
        Base seed (K-means gets it as is, as GFTGrouper).
    kmeans_sample : int, default=100000
        Rows (about) of the embedding the K-means seeding is fitted on.
    kmeans_max_iter : int, default=100
        Lloyd iterations over all rows after the seeding.
    recall_sample : int, default=500
        Rows (about) of the recall@k check (0: none; as
        :class:`~logosp.distributed.DistributedGFTGrouper`).
    solver : {"chebyshev", "subspace"}, default="chebyshev"
        ``"chebyshev"``: Lanczos behind a Chebyshev filter
        (:func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`, the method of
        ``GFTGrouper(solver="chebyshev")``; ``tol`` is its relative tolerance), falling back
        to the subspace iteration if no cutoff works. ``"subspace"``: Chebyshev-filtered
        subspace iteration (:func:`~logosp.grouping.block_eigen.chebyshev_eigenpairs`;
        ``tol`` the residual norm), which moves every basis column at every product.
    callback : callable, optional
        ``callback(stage, info)`` after each stage (``stage="eigensolver_iteration"`` after
        each outer eigensolver iteration: ``info`` has ``iteration`` and ``residual``, the
        largest of the wanted pairs; the filtered Lanczos adds ``converged``, how many of
        them pass its test).
    checkpoint : Checkpoint, optional
        Where the fit keeps its state after each completed stage of
        :data:`Checkpoint.STAGES` (the blocks' part kept by the executor, when it can:
        ``ex.snapshot()``). Given again after a lost worker, with the blocks
        restored from it (``ex.restore``), the fit resumes after the last stage completed.
    warm_start : WarmStart, optional
        Approximate eigenvectors to start the filtered Lanczos from (``solver="chebyshev"``;
        the subspace iteration, and the fallback to it, start from their random block), as
        ``GFTGrouper(solver="chebyshev").fit(..., init_eigenvectors=...)`` starts its
        filter: its rows go to the blocks that own them at the start of stage 5, and
        :func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs` takes its start
        vector and cutoff from them. The result does not depend on it beyond ``tol``.
    keep_eigenvectors : bool, default=False
        Gather the patterns (S x n_patterns) in input row order into the result's
        ``eigenvectors`` (None otherwise): the next round's warm start.
    verbose : bool, default=False
        Each stage's seconds logged at INFO (DEBUG otherwise) on ``logosp.grouping.block_gft``.

    Returns
    -------
    dict
        ``labels``, ``graph_labels`` (int64 (S,)), ``cluster_centers``, ``eigenvalues``,
        ``pattern_groups``, ``n_patterns``, ``captured_energy``, ``n_components``,
        ``timings``, ``knn_recall``, ``cut_edge_share``, ``eigensolver`` (iterations,
        products, residuals), ``blocks`` (per-block rows, peak RSS, bytes sent per stage),
        ``knn_method``, ``eigenvectors``.
    """
    run = _Run(ex, callback, log_level=logging.INFO if verbose else logging.DEBUG)
    if solver not in ("chebyshev", "subspace"):  # before any stage's work
        raise InputError(f"solver: expected 'chebyshev' or 'subspace', got {solver!r}")
    ck = checkpoint if checkpoint is not None else Checkpoint()
    run.resume(ck)
    # the stage this attempt resumes after (None: from the start, also after a resume
    # whose checkpoints were lost, Checkpoint.forget)
    resumed_at = ck.done if ck.resumes and ck.done >= 0 else None
    v = ck.values  # what the driver keeps between stages (restored with the blocks)
    d = int(n_features)
    if ck.done < ck.level("placement"):
        run.begin("load")
        loaded, S, n_patterns = _load(run, sources, n_features, n_classes=n_classes,
                                      n_neighbors=n_neighbors, n_groups=n_groups,
                                      n_patterns=n_patterns)
        method, reduce_dim, n_candidates = _knn_settings(
            index, reduce_dim, n_candidates, S=S, d=d, n_neighbors=n_neighbors,
            exact_max=exact_max)
        run.begin("placement")
        centroids, cell_owner, sizes = _placement(run, loaded, S, d, method, reduce_dim,
                                                  random_state)
        ck.commit(run, "placement", S=S, n_patterns=n_patterns, method=method,
                  centroids=centroids, cell_owner=cell_owner, sizes=sizes,
                  n_candidates=n_candidates)
    S, n_patterns, method = v["S"], v["n_patterns"], v["method"]
    if ck.done < ck.level("knn"):
        run.begin("knn")
        if resumed_at is not None:  # restored blocks without their rows: the search reads them
            _route_features(run.ex, sources, "restore")
            ex.call(RowBlock.search_rows_again)
        _knn(run, v["centroids"], v["cell_owner"], v["sizes"], method=method,
             n_neighbors=n_neighbors, n_candidates=v["n_candidates"], nprobe=nprobe,
             checkpoint=not recall_sample)
        run.begin("knn_recall")
        recall = _knn_recall(run, S, recall_sample, random_state) if recall_sample else None
        ck.commit(run, "knn", recall=recall)
    if ck.done < ck.level("affinity"):
        run.begin("affinity")
        if ck.reread:
            # the features out of the workers' memory from here to the reread: neither the
            # graph nor the eigensolver reads them (held, they were the affinity stage's
            # peak, benchmarks/README.md); read again from the shards after the eigensolver
            ex.call(RowBlock.drop_features)
        n_comp, sums = _affinity(run, gamma, n_classes=n_classes, n_patterns=n_patterns)
        ck.commit(run, "affinity", n_comp=n_comp, sums=sums)
    n_comp, sums = v["n_comp"], v["sums"]
    if ck.done < ck.level("eigensolver"):
        run.begin("eigensolver")
        n_solve, n_avail = _pair_counts(S, n_comp, n_patterns)
        lam, einfo = _solve_pairs(run, n_solve, n_avail, solver=solver, tol=tol,
                                  max_iter=max_iter, random_state=random_state,
                                  warm_start=warm_start, S=S)
        if n_comp > 1:
            lam = _add_between_components(ex, lam, sums, n_comp, n_solve, n_patterns)
        # the graph is done with: out of the workers' memory for the K-means stages, and
        # out of this stage's checkpoint (a resumed fit goes on after the eigensolver)
        ex.call(RowBlock.drop_graph)
        _record_eigensolver(run, einfo)
        ck.commit(run, "eigensolver", lam=lam)
    if ck.done < ck.level("kmeans_embedding"):
        if ck.reread:
            run.begin("reread")
            _reread_features(run, sources)
        run.begin("patterns")
        U = _gather_rows(ex, Basis.U, S) if keep_eigenvectors else None
        trivial_energy, fnorm2 = _trivial_stats(ex, sums, S)
        P, e, captured = _pattern_features(run, fnorm2 - trivial_energy, n_groups=n_groups,
                                           S=S, n_comp=n_comp)
        run.begin("kmeans_patterns")
        groups = _group_patterns(run, P, e, n_groups=n_groups, n_init=n_init,
                                 random_state=random_state,
                                 pattern_weighting=pattern_weighting)
        run.begin("kmeans_embedding")
        centers = _seed_centers(ex, S, n_classes=n_classes, n_init=n_init,
                                random_state=random_state, kmeans_sample=kmeans_sample)
        _lloyd(run, centers, S, kmeans_max_iter)
        ck.commit(run, "kmeans_embedding", groups=groups, n_found=int(e.size),
                  captured=captured, eigenvectors=U)
    run.begin("label")
    if resumed_at == ck.level("kmeans_embedding"):  # the labels read the features
        _route_features(run.ex, sources, "restore")
    labels, graph_labels, centers_f = _label(run, n_classes, S)
    return _result(run, labels=labels, graph_labels=graph_labels, centers=centers_f,
                   eigenvalues=v["lam"], groups=v["groups"], n_patterns=v["n_found"],
                   captured=v["captured"], n_comp=n_comp, recall=v["recall"],
                   method=method, S=S, eigenvectors=v["eigenvectors"])


def _load(run: _Run, sources: list, n_features: int, *, n_classes: int, n_neighbors: int,
          n_groups: int, n_patterns) -> tuple[list, int, int]:
    """Stage 1: every block reads its shards; the sizes checked against the parameters.

    Returns
    -------
    loaded : list of (int, object)
        Per block, the rows it read first (see :meth:`RowBlock.load`).
    S : int
        Rows in all.
    n_patterns : int
        ``"auto"`` resolved by :func:`~logosp.grouping.auto_n_patterns` now that S is known.
    """
    loaded = run.ex.call_each(RowBlock.load, [(s, n_features) for s in sources])
    S = int(sum(r for r, _ in loaded))
    if S < n_classes:
        raise InputError(
            f"X: has {S} samples, fewer than n_classes={n_classes}; give at least "
            "n_classes superpoints or lower n_classes")
    if n_neighbors >= S:
        raise InputError(
            f"n_neighbors={n_neighbors} must be smaller than the number of graph rows ({S})")
    if n_patterns == "auto":  # GFTGrouper's rule, now that S is known
        n_patterns = auto_n_patterns(n_groups, S)
    check_n_patterns(n_patterns, S)
    run.stage("load")
    return loaded, S, n_patterns


def _knn_settings(index: str, reduce_dim, n_candidates, *, S: int, d: int,
                  n_neighbors: int, exact_max: int) -> tuple[str, int | None, int]:
    """The kNN search of :func:`~logosp.grouping.build_knn_index` for S rows of width d
    (:func:`~logosp.grouping.knn_graph.knn_settings`): ``(method ("exact" or "ivf"), PCA
    width or None, candidates per row)``; ``"flat"`` is the blocks' exact search."""
    method, reduce_dim, n_candidates = knn_settings(
        index, reduce_dim, n_candidates, n_rows=S, n_features=d, n_neighbors=n_neighbors,
        exact_max=exact_max)
    return ("exact" if method == "flat" else method), reduce_dim, n_candidates


def _placement(run: _Run, loaded: list, S: int, d: int, method: str, reduce_dim,
               random_state: int) -> tuple[np.ndarray | None, np.ndarray, list]:
    """Stage 2: the search projection, the quantizer cells and every row moved to the block
    owning its cell.

    Returns
    -------
    centroids : ndarray of shape (n_cells, width), float32, or None
        The cells (None: one block and exact search, no cells).
    cell_owner : ndarray of shape (n_cells,) or (1,), int64
        Block of each cell.
    sizes : list of int
        Rows per block after the move.
    """
    ex = run.ex
    width = _set_projection(ex, d, reduce_dim, S, random_state)
    if method == "ivf" or ex.n_blocks > 1:
        centroids = _train_cells(ex, S, method, random_state)
        counts = _sum(ex.call(RowBlock.cell_counts, centroids))
        cell_owner = balance_cells(centroids, counts, ex.n_blocks,
                                   random_state=derive_seed(random_state, "placement"))
    else:
        ex.call(RowBlock.cell_counts, np.zeros((1, width), np.float32))
        centroids, cell_owner = None, np.zeros(1, dtype=np.int64)
    # the row numbers first (each block allocates its rows once), then the rows in runs of
    # at most _PLACE_RUN_ROWS loaded rows per block (see RowBlock.place_send)
    sizes = ex.route(RowBlock.place_ids_send, (cell_owner,), RowBlock.place_ids_recv, ())
    n_runs = max(1, math.ceil(max(r for r, _ in loaded) / _PLACE_RUN_ROWS))
    for b in range(n_runs):
        ex.route(RowBlock.place_send, ((b, n_runs),), RowBlock.place_recv, ())
    run.info["placement_runs"] = int(n_runs)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    ex.call(RowBlock.set_offsets, offsets)
    run.info["block_rows"] = [int(s) for s in sizes]
    run.stage("placement", snapshot=True, block_rows=run.info["block_rows"])
    return centroids, cell_owner, sizes


def _set_projection(ex: Executor, d: int, reduce_dim, S: int, random_state: int) -> int:
    """The blocks' search projection (PCA to ``reduce_dim`` from the summed d x d
    statistics, or none); returns the searched width.

    Beyond ``_PCA_ROWS`` rows the statistics are those of a hash sample of about that many
    rows, as the single process estimates its PCA on a sample of that size: the leading
    directions are found as well, and the blocks' d x d products over every row were a
    third of the placement's time at 1M x 384 (benchmarks/README.md)."""
    if reduce_dim is None:
        ex.call(RowBlock.set_projection, None, None)
        return d
    fraction = min(1.0, _PCA_ROWS / max(S, 1))
    parts = ex.call(RowBlock.pca_stats, fraction, derive_seed(random_state, "pca"))
    mean, comps = pca_from_sums(sum(p[0] for p in parts), _sum([p[1] for p in parts]),
                                _sum([p[2] for p in parts]), int(reduce_dim))
    del parts
    ex.call(RowBlock.set_projection, mean, comps)
    return comps.shape[1]


def _train_cells(ex: Executor, S: int, method: str, random_state: int) -> np.ndarray:
    """The coarse quantizer's cells (``round(2 sqrt(S))``, clipped), trained by faiss on a
    sample of the projected rows (<= 55 per cell); returns their centroids, float32."""
    import faiss

    nlist = min(int(np.clip(round(2 * math.sqrt(S)), 16, 4096)), S)
    if method != "ivf":  # cells only place rows: keep >= 40 training rows per cell
        nlist = max(min(nlist, S // 40), min(ex.n_blocks, S))
    frac = min(1.0, 55.0 * nlist / S)
    samp = ex.call(RowBlock.sample_search_rows, frac, derive_seed(random_state, "quantizer"))
    ids = np.concatenate([s[0] for s in samp])
    Zs = np.concatenate([s[1] for s in samp if s[1] is not None])
    Zs = Zs[np.argsort(ids, kind="stable")]
    del samp
    if Zs.shape[0] < nlist:
        nlist = max(1, Zs.shape[0])
    quant = faiss.IndexFlatL2(Zs.shape[1])
    ivf = faiss.IndexIVFFlat(quant, Zs.shape[1], nlist, faiss.METRIC_L2)
    ivf.cp.seed = derive_seed(random_state, "cells") % (2**31 - 1)
    ivf.train(np.ascontiguousarray(Zs))
    return quant.reconstruct_n(0, nlist)


def _knn(run: _Run, centroids, cell_owner: np.ndarray, sizes: list, *, method: str,
         n_neighbors: int, n_candidates: int, nprobe: int, checkpoint: bool) -> None:
    """Stage 3: each block's index, then every row's search (in its own block and in those
    owning the cells it probes), in runs of rows; ``checkpoint``: the blocks' state kept
    at its end (no recall check follows, which needs the indexes)."""
    ex = run.ex
    ex.call(RowBlock.knn_build, centroids, method, n_neighbors, n_candidates, nprobe, cell_owner)
    # queries in runs of at most _KNN_RUN_ROWS rows per block: the full-dimension query rows
    # sent for re-ranking, and the answers, stay bounded (all at once, the payloads were a
    # quarter of a worker's peak memory at a million rows; benchmarks/README.md)
    n_runs = max(1, math.ceil(max(sizes) / _KNN_RUN_ROWS))
    asked = remote_rows = 0
    for b in range(n_runs):
        asked += sum(ex.route(RowBlock.knn_send, (False, None, (b, n_runs)),
                              RowBlock.knn_answer, (False,)))
        remote_rows += sum(ex.route(RowBlock.knn_reply, (), RowBlock.knn_merge, ()))
    run.info["knn_remote_queries"] = int(asked)
    run.info["knn_rows_asked_elsewhere"] = int(remote_rows)
    run.info["knn_runs"] = int(n_runs)
    run.stage("knn", snapshot=checkpoint)


def _knn_recall(run: _Run, S: int, recall_sample: int, random_state: int) -> float:
    """recall@k of the kNN lists against exact search over all blocks, on a hash-sampled
    set of about ``recall_sample`` rows."""
    ex = run.ex
    rows = ex.call(RowBlock.recall_rows, min(1.0, recall_sample / S),
                   derive_seed(random_state, "recall"))
    ex.route(RowBlock.knn_send, (True,), RowBlock.knn_answer, (True,),
             send_each=[(r,) for r in rows])
    hits = ex.route(RowBlock.knn_reply, (), RowBlock.knn_merge, ())
    total = sum(h[1] for h in hits)
    recall = float(sum(h[0] for h in hits) / total) if total else 1.0
    run.stage("knn_recall", snapshot=True, recall=recall)
    return recall


def _affinity(run: _Run, gamma: float, *, n_classes: int,
              n_patterns: int) -> tuple[int, np.ndarray]:
    """Stage 4: ``max(W, W^T)``, halos, degrees, ``M = D^{-1/2} W D^{-1/2}`` and the
    connected components (reported as :func:`~logosp.grouping.steps.describe_components`
    says: a warning only when they crowd out the classes or patterns asked for).

    Returns
    -------
    n_components : int
    sums : ndarray of shape (2, n_components), float64
        Per component (:meth:`RowBlock.set_components`): row 0 the squared norm of its
        null vector ``v = d^{1/2}`` (1 for isolated rows), row 1 its summed degrees.
    """
    ex = run.ex
    gstats = ex.route(RowBlock.graph_send, (float(gamma),), RowBlock.graph_recv, ())
    nnz = sum(g["nnz"] for g in gstats)
    cut = sum(g["cut_nnz"] for g in gstats)
    run.info["graph_nnz"] = int(nnz)
    run.info["cut_edge_share"] = float(cut / nnz) if nnz else 0.0
    run.info["halo_rows"] = [int(g["halo"]) for g in gstats]
    ex.route(RowBlock.halo_request_send, (), RowBlock.halo_request_recv, ())
    ex.call(RowBlock.degrees)
    ex.route(RowBlock.degree_halo_send, (), RowBlock.normalize_recv, ())
    n_local = ex.call(RowBlock.components_local)
    pairs = ex.route(RowBlock.component_halo_send, (), RowBlock.components_recv, ())
    n_comp, mappings = _join_components(n_local, pairs)
    sums = _sum(ex.call_each(RowBlock.set_components, [(m, n_comp) for m in mappings]))
    ex.call(RowBlock.set_null_space, np.sqrt(sums[0]))
    report_components(n_comp, n_classes, n_patterns, logger=log, owner="DistributedGFT",
                      stacklevel=_CALLER_LEVEL + 1)
    run.stage("affinity", snapshot=True, cut_edge_share=run.info["cut_edge_share"])
    return n_comp, sums


def _pair_counts(S: int, n_comp: int, n_patterns: int) -> tuple[int, int]:
    """The spectrum's counts: ``(nontrivial pairs to solve for, nontrivial pairs the graph
    has)``. The ``n_comp - 1`` between-component patterns count towards ``n_patterns``, so
    the first may be <= 0 when they alone fill it."""
    n_solve = n_patterns - (n_comp - 1)
    n_avail = S - n_comp
    if n_solve > n_avail:
        raise InputError(
            f"n: asked for {n_solve} nontrivial eigenpairs, the graph has {n_avail} "
            f"({S} nodes, {n_comp} components)")
    return n_solve, n_avail


def _load_warm_start(ex: Executor, warm_start: WarmStart, S: int) -> None:
    """The warm block's rows into the blocks that own them, as ``Basis.INIT``: each block
    reads its parts, asks the readers of its rows for them and receives them (two
    exchanges, each row moved once)."""
    ranges = warm_start.ranges(S)
    ex.call_each(RowBlock.init_load, [([(o, d) for o, _, d in ps],) for ps in warm_start.parts])
    ex.route(RowBlock.init_request_send, (ranges,), RowBlock.init_request_recv, ())
    ex.route(RowBlock.init_reply_send, (), RowBlock.init_reply_recv,
             (Basis.INIT, int(warm_start.n_columns)))


def _gather_rows(ex: Executor, name: Basis, S: int) -> np.ndarray:
    """Basis block ``name`` of every block, in input row order (S x k, the blocks' dtype)."""
    parts = ex.call(RowBlock.basis_rows, name)
    k = parts[0][1].shape[1]
    out = np.empty((S, k), dtype=parts[0][1].dtype)
    for orig, rows in parts:
        out[orig] = rows
    return out


def _solve_pairs(run: _Run, n_solve: int, n_avail: int, *, solver: str, tol: float,
                 max_iter: int | None, random_state: int, warm_start: WarmStart | None = None,
                 S: int = 0) -> tuple[np.ndarray, dict]:
    """Stage 5: the ``n_solve`` lowest nontrivial eigenpairs into the blocks' ``"U"``
    (the filtered Lanczos from ``warm_start`` when given).

    Returns
    -------
    eigenvalues : ndarray of shape (max(n_solve, 0),), float64
        Laplacian eigenvalues ``1 - mu``, ascending.
    info : dict
        The eigensolver's iterations, products, residuals and ``solver`` (after any
        fallback; after a fallback, ``lanczos_failed``: the failed filtered Lanczos's own
        counts, warm-start keys included).
    """
    ex, callback = run.ex, run.callback
    if n_solve <= 0:
        ex.call(RowBlock.random_block, Basis.U, 0, 0)
        return np.zeros(0), {"iterations": 0, "products": 0, "residuals": np.zeros(0),
                             "solver": solver}
    seed = derive_seed(random_state, "eigensolver")
    progress = None if callback is None else (
        lambda it, res, *conv: callback("eigensolver_iteration", {
            "iteration": it, "residual": float(res.max()),
            **({"converged": int(conv[0])} if conv else {})}))
    mu, failed = None, None
    # (a graph of barely more rows than pairs is solved whole by the subspace iteration)
    if solver == "chebyshev" and n_solve + 2 <= n_avail:
        warm = None
        if warm_start is not None:
            _load_warm_start(ex, warm_start, S)
            warm = Basis.INIT
        mu, einfo = filtered_lanczos_eigenpairs(ex, n_solve, n_avail=n_avail, tol=tol,
                                                max_iter=max_iter, seed=seed,
                                                callback=progress, warm=warm)
        if mu is None:
            warnings.warn(
                f"filtered Lanczos found no working cutoff in {einfo['attempts']} "
                "attempts; falling back to the Chebyshev subspace iteration",
                ConvergenceWarning, stacklevel=_CALLER_LEVEL + 1)
            failed = einfo
    if mu is None:
        # (the Lanczos method's tol is relative, the subspace iteration's a residual
        # norm: the fallback keeps its own default iterations)
        mu, einfo = chebyshev_eigenpairs(
            ex, n_solve, n_avail=n_avail, tol=tol, max_iter=None if solver ==
            "chebyshev" else max_iter, seed=seed, callback=progress)
        einfo["solver"] = "subspace"
        if failed is not None:  # what the failed filtered Lanczos cost, kept apart
            einfo["lanczos_failed"] = {k: v for k, v in failed.items() if k != "residuals"}
    else:
        einfo["solver"] = "chebyshev"
    return 1.0 - mu, einfo


def _add_between_components(ex: Executor, lam: np.ndarray, sums: np.ndarray, n_comp: int,
                            n_solve: int, n_patterns: int) -> np.ndarray:
    """The ``n_comp - 1`` between-component patterns (orthonormal combinations of the
    component null vectors, orthogonal to the global constant one) put before ``Basis.U``
    (as many as ``n_patterns`` leaves room for); returns the eigenvalues with their zeros
    in front."""
    n_contrast = n_comp - 1
    # ||d_c^{1/2}|| per component: the square roots of its summed degrees
    Q = between_component_basis(np.sqrt(np.maximum(sums[1], 0.0)))
    ex.call(RowBlock.between_components, Basis.C, Q)
    block_canonical_sign(ex, Basis.C)
    if n_solve < 0:
        ex.call(RowBlock.transform, Basis.C, np.eye(n_contrast)[:, :n_patterns])
    ex.call(RowBlock.hstack, Basis.U, Basis.C, Basis.U)
    return np.concatenate([np.zeros(min(n_contrast, n_patterns)), lam])


def _trivial_stats(ex: Executor, sums: np.ndarray, S: int) -> tuple[float, float]:
    """``(energy ||g^T F||^2 of the removed global constant pattern g, ||F||_F^2)``."""
    g_parts = ex.call(RowBlock.trivial_stats)
    gF, colsum = _sum([g[0] for g in g_parts]), _sum([g[1] for g in g_parts])
    fnorm2 = float(sum(g[2] for g in g_parts))
    nd = math.sqrt(float(sums[1].sum()))
    gF = gF / nd if nd > 0 else colsum / math.sqrt(S)
    return float(gF @ gF), fnorm2


def _reread_features(run: _Run, loaded: list) -> None:
    """Stage ``reread``: every block's placed features read again from the fit's shards,
    bit for bit, after the eigensolver let them go (:func:`_route_features`)."""
    n_runs = _route_features(run.ex, loaded)
    if n_runs:
        run.info["reread_runs"] = n_runs
    run.stage("reread")


def _route_features(ex: Executor, loaded: list, stage: str = "reread") -> int:
    """The placed features of every block that has none (let go of for the graph and the
    eigensolver, or restored after a lost worker) read again from the fit's shards, bit
    for bit.

    Each shard that holds rows of those blocks is read by the block that loaded it, and
    those rows go to the blocks placement gave them (:meth:`RowBlock.reread_send`, in runs
    of at most ``_PLACE_RUN_ROWS`` rows per block, as the placement's): the data cross the
    network once, and the reading is spread over every worker.

    Parameters
    ----------
    loaded : list of lists
        Per block, the ``(shard_number, row_offset, data, weight)`` it loaded
        (:func:`fit_blocks`'s ``sources``).
    stage : str
        What the bytes read and sent are counted as (``"restore"``: for restored blocks).

    Returns
    -------
    int
        Runs of the exchange (0: every block had its features).
    """
    need = [w for w, lacks in enumerate(ex.call(RowBlock.needs_features)) if lacks]
    if not need:
        return 0
    counts = ex.call_each(RowBlock.reread_open,
                          [([(i, o, d) for i, o, d, _ in part], need, stage)
                           for part in loaded])
    n_runs = max(1, math.ceil(max(counts) / _PLACE_RUN_ROWS))
    for b in range(n_runs):
        ex.route(RowBlock.reread_send, ((b, n_runs),), RowBlock.reread_recv, ())
    return int(n_runs)


def _record_eigensolver(run: _Run, einfo: dict) -> None:
    """The eigensolver's counts into ``info["eigensolver"]`` (residuals as their maximum),
    and the end of stage 5."""
    run.info["eigensolver"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                               for k, v in einfo.items() if k != "residuals"}
    run.info["eigensolver"]["max_residual"] = (float(np.max(einfo["residuals"]))
                                               if len(einfo["residuals"]) else 0.0)
    run.stage("eigensolver", snapshot=True, **run.info["eigensolver"])


def _pattern_features(run: _Run, total: float, *, n_groups: int, S: int,
                      n_comp: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Stage 6: the frequency features ``P = U^T F`` from the blocks' partial sums.

    Parameters
    ----------
    total : float
        Nontrivial energy ``||F||_F^2 - ||g^T F||^2``.

    Returns
    -------
    P : ndarray of shape (n_patterns, n_features)
    energies : ndarray of shape (n_patterns,), float64
        ``||u_i^T F||^2`` per pattern.
    captured : float
        Share of ``total`` the patterns hold.
    """
    P = _sum(run.ex.call(RowBlock.project_features, Basis.U))
    e = np.einsum("ij,ij->i", P, P, dtype=np.float64)
    _, captured = select_patterns(e, n_groups=n_groups, n_rows=S, n_components=n_comp,
                                  total=total)
    run.stage("patterns")
    return P, e, captured


def _group_patterns(run: _Run, P: np.ndarray, e: np.ndarray, *, n_groups: int, n_init: int,
                    random_state: int, pattern_weighting: str) -> np.ndarray:
    """The pattern K-means (as GFTGrouper) and the group embedding ``V`` made in each
    block (each group's patterns averaged, scaled by ``sqrt(e)`` for ``"amplitude"``);
    returns the group of each pattern, int64 (n_patterns,)."""
    groups = group_patterns(P, n_groups, n_init=n_init, random_state=random_state)
    run.stage("kmeans_patterns")
    run.ex.call(RowBlock.make_embedding, Basis.U, groups, e, n_groups, pattern_weighting)
    return groups


def _seed_centers(ex: Executor, S: int, *, n_classes: int, n_init: int, random_state: int,
                  kmeans_sample: int) -> np.ndarray:
    """Stage 7a: scikit-learn K-means (k-means++, ``n_init`` restarts) on a hash-sampled
    subset of about ``kmeans_sample`` embedding rows; returns the centres, float64
    (n_classes, n_groups)."""
    samp = ex.call(RowBlock.sample_embedding, min(1.0, kmeans_sample / S),
                   derive_seed(random_state, "kmeans_sample"))
    ids = np.concatenate([s[0] for s in samp])
    order = np.argsort(ids, kind="stable")
    Vs = np.concatenate([s[1] for s in samp])[order]
    # a block that received no rows never saw the weights (None): it adds no rows either
    ws = None
    if any(s[2] is not None for s in samp):
        ws = np.concatenate([s[2] if s[2] is not None else np.zeros(0) for s in samp])[order]
    del samp
    if Vs.shape[0] < n_classes:
        raise InputError(
            f"kmeans_sample={kmeans_sample}: the sample holds {Vs.shape[0]} rows, fewer than "
            f"n_classes={n_classes}; raise kmeans_sample")
    lab, centers = kmeans(Vs, n_classes, n_init=n_init, sample_weight=ws,
                          random_state=random_state, max_fit_samples=None)
    return centers[first_member_order(lab, n_classes)].astype(np.float64)


def first_member_order(labels: np.ndarray, n_clusters: int) -> np.ndarray:
    """The clusters in the order of their first member (``labels`` in input row order),
    those without a member last in their own order: an order of the classes that does not
    depend on how the rows were blocked.

    K-means restarts that reach the same partition number its clusters differently and tie
    on inertia up to round-off; which of them wins then follows the last bits of the
    blocks' sums (measured: the same partition, ARI 1.0, numbered differently on 2, 4 and
    8 workers at 100,000 rows). Numbering by first member makes the labels the same too.

    Parameters
    ----------
    labels : ndarray of shape (n,), int
        Cluster of each row, in ``[0, n_clusters)``.
    n_clusters : int

    Returns
    -------
    ndarray of shape (n_clusters,), int64
        ``order[j]``: the cluster that becomes cluster ``j``.
    """
    labels = np.asarray(labels, dtype=np.int64)
    first = np.full(n_clusters, labels.size, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(labels.size, dtype=np.int64))
    return np.argsort(first, kind="stable")


def _lloyd(run: _Run, centers: np.ndarray, S: int, kmeans_max_iter: int) -> None:
    """Stage 7b: Lloyd iterations over all rows (per-block centroid partial sums) until no
    label changes (after at least two) or ``kmeans_max_iter``; the blocks' K-means labels
    then renumbered contiguously over the non-empty clusters."""
    ex = run.ex
    lloyd = 0
    changed = S
    while lloyd < kmeans_max_iter:
        parts = ex.call(RowBlock.lloyd, centers)
        lloyd += 1
        sums_k = _sum([p[0] for p in parts])
        mass = _sum([p[1] for p in parts])
        changed = sum(p[3] for p in parts)
        new = np.where(mass[:, None] > 0, sums_k / np.where(mass > 0, mass, 1.0)[:, None],
                       centers)
        centers = new
        if changed == 0 and lloyd > 1:
            break
    mapping = _contiguous_map(mass)
    ex.call(RowBlock.relabel, mapping)
    run.info["lloyd_iterations"] = lloyd
    run.info["lloyd_changed_last"] = int(changed)
    run.stage("kmeans_embedding", snapshot=True, lloyd_iterations=lloyd)


def _label(run: _Run, n_classes: int, S: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stage 8: unit class centroids from per-block partial sums, then the cosine argmax in
    each block.

    Returns
    -------
    labels, graph_labels : ndarray of shape (S,), int64
        Cosine-argmax classes, and the K-means classes they came from, in input row order.
    centers : ndarray of shape (n_classes, n_features), float32
        Unit centroids (zero for an empty class).
    """
    ex = run.ex
    parts = ex.call(RowBlock.class_sums, n_classes)
    csum = _sum([p[0] for p in parts])
    cmass = _sum([p[1] for p in parts])
    centers_f = unit_centroids(csum, cmass, stacklevel=_CALLER_LEVEL + 1)
    ex.call(RowBlock.assign, centers_f)
    labels = np.empty(S, dtype=np.int64)
    graph_labels = np.empty(S, dtype=np.int64)
    for orig, lab, km in ex.call(RowBlock.results):
        labels[orig] = lab
        graph_labels[orig] = km
    run.stage("label")
    return labels, graph_labels, centers_f


def _result(run: _Run, *, labels, graph_labels, centers, eigenvalues, groups,
            n_patterns: int, captured: float, n_comp: int, recall, method: str,
            S: int, eigenvectors=None) -> dict:
    """The dict :func:`fit_blocks` returns, with the blocks' final statistics."""
    run.info["blocks"] = run.ex.call(RowBlock.stats)
    return {"labels": labels, "graph_labels": graph_labels, "cluster_centers": centers,
            "eigenvalues": np.asarray(eigenvalues, dtype=np.float64), "pattern_groups": groups,
            "n_patterns": n_patterns, "captured_energy": captured,
            "n_components": int(n_comp), "timings": run.timings, "knn_recall": recall,
            "knn_method": method, "n_samples": S, "eigenvectors": eigenvectors, **run.info}


def _join_components(n_local: list, pairs: list):
    """Global components from each block's local ones and the cut-edge pairs between them,
    numbered by their smallest input row (as scipy's connected_components on the whole graph).

    Returns (n_components, per-block arrays local component -> global component).
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    base = np.concatenate([[0], np.cumsum(n_local)]).astype(np.int64)
    N = int(base[-1])
    firsts = np.concatenate([p[0] for p in pairs]) if N else np.zeros(0, np.int64)
    src, dst = [], []
    for b, (_, pr) in enumerate(pairs):
        if pr.shape[0]:
            src.append(base[b] + pr[:, 0])
            dst.append(base[pr[:, 1]] + pr[:, 2])
    if src:
        src, dst = np.concatenate(src), np.concatenate(dst)
    else:
        src = dst = np.zeros(0, np.int64)
    G = sp.csr_matrix((np.ones(src.size), (src, dst)), shape=(N, N))
    nc, lab = connected_components(G, directed=False)
    first = np.full(nc, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(first, lab, firsts)
    rank = np.empty(nc, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(nc)
    glob = rank[lab]
    return int(nc), [glob[base[b]:base[b + 1]] for b in range(len(n_local))]
