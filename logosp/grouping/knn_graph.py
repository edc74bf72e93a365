"""k-nearest-neighbour search and the kNN-sparsified affinity graph.

Search backends (``index=``):

- ``"exact"``: torch blocked matrix products plus ``topk``; exact, quadratic in the number of
  rows, and faster than faiss's flat index, whose wheel runs a generic BLAS kernel
  (benchmarks/README.md, "kNN backends"). Searching every row, it computes each pair's
  distance once (tiles of the symmetric distance matrix, :meth:`KnnIndex.exact_tiles`).
- ``"flat"``: faiss ``IndexFlatL2`` (exact).
- ``"ivf"``: faiss IVF (approximate; ``nlist`` cells, ``nprobe`` visited; rows stored in
  float16, :func:`ivf_index`).
- ``"hnsw"``: faiss ``IndexHNSWFlat`` (approximate; ``hnsw_m`` links, ``ef_search``).
- ``"auto"``: ``"exact"`` up to ``exact_max`` rows, ``"ivf"`` beyond.

Approximate backends search a PCA-reduced copy of the rows (``reduce_dim``) for
``n_candidates`` candidates per row, which are then re-ranked by their exact distance in the
full dimension. The search is organised as a :class:`KnnIndex` whose ``search_rows(rows)``
answers one block of rows (the exact backend: ``exact_tiles(i)`` one row of tiles, combined
by :class:`ExactMerge`); the in-process :func:`knn_search` and the Ray-sharded
:func:`logosp.distributed.knn.sharded_knn_search` run the same blocks through the same code,
so their results are identical.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import warnings

import numpy as np
import scipy.sparse as sp

from logosp.exceptions import InputError
from logosp.grouping._validation import read_rows
from logosp.utils import check_random_state

__all__ = [
    "ExactMerge",
    "KnnIndex",
    "build_knn_graph",
    "build_knn_index",
    "knn_settings",
    "pca_from_sums",
    "knn_graph",
    "knn_recall",
    "knn_search",
]

_METHODS = ("auto", "exact", "flat", "ivf", "hnsw")


def _faiss():
    try:
        import faiss
    except ImportError as exc:  # pragma: no cover - faiss is a declared dependency
        raise ImportError("index='flat'|'ivf'|'hnsw' needs faiss: pip install faiss-cpu") from exc
    return faiss


#: Rows per block of the exact search's tiles.
_EXACT_TILE = 2048

#: Rows the PCA of the reduced search space is estimated from (a sorted random sample beyond).
_PCA_ROWS = 100_000


def _pca(X: np.ndarray, n_components: int, rng=None, max_rows: int = _PCA_ROWS,
         block: int = 65536) -> tuple[np.ndarray, np.ndarray]:
    """Mean and top principal directions (d, r) of X, accumulated in float64 by blocks.

    Beyond ``max_rows`` rows the covariance is estimated on a sorted random sample of that
    many rows drawn with ``rng``: the search space only needs the leading directions, which a
    100,000-row sample finds as well as the whole matrix, in a fraction of the time
    (benchmarks/README.md, "kNN backends")."""
    d = X.shape[1]
    if X.shape[0] > max_rows:
        rng = check_random_state(rng)
        X = X[np.sort(rng.choice(X.shape[0], max_rows, replace=False))]
    sums = np.zeros(d)
    cross = np.zeros((d, d))
    for s in range(0, X.shape[0], block):
        b = X[s:s + block].astype(np.float64)
        sums += b.sum(0)
        cross += b.T @ b
    return pca_from_sums(X.shape[0], sums, cross, n_components)


def pca_from_sums(n: int, sums: np.ndarray, cross: np.ndarray,
                  n_components: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean (d,) and top principal directions (d, r), float32, from the row count, column
    sums (d,) and ``X^T X`` (d, d) in float64 (sums of row blocks: the row blocks'
    search projection is the single process's).

    Each direction's largest-magnitude entry is made positive, so the reduced copy does not
    depend on LAPACK's signs."""
    mean = sums / n
    cov = cross / n - np.outer(mean, mean)
    _, v = np.linalg.eigh(cov)
    v = v[:, ::-1][:, :n_components]
    v *= np.sign(v[np.abs(v).argmax(0), np.arange(v.shape[1])])
    return mean.astype(np.float32), np.ascontiguousarray(v, dtype=np.float32)


def knn_settings(index: str, reduce_dim, n_candidates, *, n_rows: int, n_features: int,
                 n_neighbors: int, exact_max: int) -> tuple[str, int | None, int]:
    """The search :func:`build_knn_index` (and the row blocks' kNN) makes of its settings
    for ``n_rows`` rows of width ``n_features``.

    Returns
    -------
    method : str
        ``index``, with ``"auto"`` made ``"exact"`` up to ``exact_max`` rows, ``"ivf"``
        beyond.
    reduce_dim : int or None
        The PCA width searched in (``"auto"``: 32 for IVF / HNSW on more than 64 features;
        None when not below ``n_features``).
    n_candidates : int
        Candidates per row re-ranked in full dimension: ``3 * n_neighbors`` by default with
        a reduced search, at least ``n_neighbors``, ``n_neighbors`` without one.
    """
    method = index
    if method == "auto":
        method = "exact" if n_rows <= exact_max else "ivf"
    if reduce_dim == "auto":
        reduce_dim = 32 if (method in ("ivf", "hnsw") and n_features > 64) else None
    elif reduce_dim is not None:
        reduce_dim = _check_int(reduce_dim, "reduce_dim", 1)
        if reduce_dim >= n_features:
            reduce_dim = None
    if n_candidates is None:
        n_candidates = 3 * n_neighbors if reduce_dim is not None else n_neighbors
    n_candidates = max(_check_int(n_candidates, "n_candidates", 1), n_neighbors)
    if reduce_dim is None:
        n_candidates = n_neighbors
    return method, reduce_dim, n_candidates


def full_distances(F: np.ndarray, rows: np.ndarray, Xq: np.ndarray,
                   valid: np.ndarray | None = None) -> np.ndarray:
    """Squared Euclidean distances from each query to its candidate rows of ``F``.

    The re-ranking step of the reduced-space search, shared by :class:`KnnIndex` and the
    row blocks of the distributed grouper: faiss's ``fvec_L2sqr_by_idx`` reads each
    candidate row where it lies and takes the difference's square sum (OpenMP threads), 3x
    faster than gathering the rows and taking batched dot products, which wrote and reread
    every candidate (benchmarks/README.md, "kNN backends").

    Parameters
    ----------
    F : ndarray of shape (n_rows, d), dtype float32
        Candidate rows (never written; a read-only array is fine).
    rows : ndarray of shape (n_queries, c), dtype int64
        Candidate row numbers in ``F`` (any value where ``valid`` is False).
    Xq : ndarray of shape (n_queries, d), dtype float32
        The queries in full dimension.
    valid : ndarray of shape (n_queries, c), dtype bool, optional
        Entries that are real candidates; the others get ``inf``.

    Returns
    -------
    ndarray of shape (n_queries, c), dtype float32
        ``||Xq[i] - F[rows[i, j]]||^2``, ``inf`` where not ``valid``.
    """
    nq, c = rows.shape
    out = np.empty((nq, c), dtype=np.float32)
    if nq == 0 or c == 0:
        return out
    faiss = _faiss()
    F = np.ascontiguousarray(F, dtype=np.float32)
    Xq = np.ascontiguousarray(Xq, dtype=np.float32)
    if Xq.shape != (nq, F.shape[1]):
        raise InputError(f"Xq: expected shape ({nq}, {F.shape[1]}), got {Xq.shape}")
    # a negative id gives inf; every other id must be a row of F
    ids = np.array(rows if valid is None else np.where(valid, rows, -1), dtype=np.int64)
    if ids.size and ids.max() >= F.shape[0]:
        raise InputError(f"rows: candidate {int(ids.max())} is not a row of F ({F.shape[0]})")
    faiss.fvec_L2sqr_by_idx(faiss.swig_ptr(out), faiss.swig_ptr(Xq), faiss.swig_ptr(F),
                            faiss.swig_ptr(ids), F.shape[1], nq, c)
    return out


class KnnIndex:
    """A self-kNN search structure over the rows of a matrix, answered block by block.

    Build it with :func:`build_knn_index`. It pickles (a faiss index is serialised), so it can
    be put in Ray's object store once and queried from many tasks.

    Attributes
    ----------
    n_samples : int
        Number of indexed rows.
    n_neighbors : int
        Neighbours returned per row (the row itself excluded).
    method : str
        Resolved backend (``"exact"``, ``"flat"``, ``"ivf"`` or ``"hnsw"``).
    reduce_dim : int or None
        Dimension of the PCA-reduced search space, or ``None`` when searching in full dimension.
    n_candidates : int
        Candidates re-ranked in full dimension per row (``n_neighbors`` when not reducing).
    block_size : int
        Default rows per query block.
    """

    def __init__(self, X, Z, n_neighbors, method, reduce_dim, n_candidates, block_size,
                 faiss_index=None, nprobe=None, ef_search=None):
        self._X = X
        self._Z = Z
        self.n_samples = int(X.shape[0])
        self.n_neighbors = int(n_neighbors)
        self.method = method
        self.reduce_dim = reduce_dim
        self.n_candidates = int(n_candidates)
        self.block_size = int(block_size)
        self._index = faiss_index
        self._nprobe = nprobe
        self._ef_search = ef_search
        self._znorm = None
        if method == "exact":
            self._znorm = np.einsum("ij,ij->i", Z, Z).astype(np.float32)

    # -- pickling: faiss indexes are SWIG objects, serialise them to bytes --------------------
    def __getstate__(self):
        state = self.__dict__.copy()
        if self._index is not None:
            state["_index"] = _faiss().serialize_index(self._index)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        if self._index is not None:
            faiss = _faiss()
            self._index = faiss.deserialize_index(self._index)
            self._apply_search_params()

    def _apply_search_params(self):
        faiss = _faiss()
        if self.method == "ivf":
            faiss.extract_index_ivf(self._index).nprobe = int(self._nprobe)
        elif self.method == "hnsw":
            self._index.hnsw.efSearch = int(self._ef_search)

    def blocks(self, block_size: int | None = None) -> list[tuple[int, int]]:
        """The ``(start, stop)`` row ranges that together cover every row, in order."""
        b = int(block_size or self.block_size)
        return [(s, min(s + b, self.n_samples)) for s in range(0, self.n_samples, b)]

    def query_order(self) -> np.ndarray:
        """Every row once, in the order that searches fastest: IVF cell by cell for ``"ivf"``
        (the cells a block of neighbouring queries probes stay in the caches;
        benchmarks/README.md, "kNN backends"), row order otherwise.

        Returns
        -------
        ndarray of shape (n_samples,), dtype int64
        """
        if self.method != "ivf":
            return np.arange(self.n_samples, dtype=np.int64)
        faiss = _faiss()
        ivf = faiss.extract_index_ivf(self._index)
        lists = ivf.invlists
        order = [faiss.rev_swig_ptr(lists.get_ids(i), lists.list_size(i)).copy()
                 for i in range(ivf.nlist) if lists.list_size(i)]
        order = np.concatenate(order).astype(np.int64) if order else np.zeros(0, np.int64)
        if order.size != self.n_samples:  # pragma: no cover - every added row is in one list
            raise RuntimeError(f"IVF lists hold {order.size} rows, the index {self.n_samples}")
        return order

    def query_blocks(self, block_size: int | None = None) -> list[np.ndarray]:
        """Blocks of row numbers, in :meth:`query_order`, that together cover every row once;
        answer each with :meth:`search_rows`."""
        b = int(block_size or self.block_size)
        order = self.query_order()
        return [order[s:s + b] for s in range(0, self.n_samples, b)]

    def search(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Neighbours of rows ``start:stop`` among all indexed rows (each row itself excluded).

        Returns
        -------
        indices : ndarray of shape (stop - start, n_neighbors), dtype int64
            Neighbour row numbers, nearest first; ``-1`` where an approximate index found too
            few candidates.
        distances : ndarray of shape (stop - start, n_neighbors), dtype float32
            Euclidean distances in the full dimension; ``inf`` where ``indices`` is ``-1``.
        """
        return self.search_rows(np.arange(start, stop, dtype=np.int64))

    def search_rows(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """Neighbours of the given rows among all indexed rows (each row itself excluded).

        Each row's answer depends on that row only, not on the others asked with it.

        Parameters
        ----------
        rows : array-like of shape (m,), dtype int
            Row numbers in ``[0, n_samples)``.

        Returns
        -------
        indices : ndarray of shape (m, n_neighbors), dtype int64
        distances : ndarray of shape (m, n_neighbors), dtype float32
            As :meth:`search`.
        """
        import torch

        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self.n_samples):
            raise InputError(f"rows: expected row numbers in [0, {self.n_samples})")
        c = self.n_candidates + 1  # one more: the row itself is usually among them
        contiguous = rows.size > 0 and rows[-1] - rows[0] == rows.size - 1 and bool(
            (np.diff(rows) == 1).all())
        sel = slice(int(rows[0]), int(rows[-1]) + 1) if contiguous else rows
        q = np.ascontiguousarray(self._Z[sel])
        if self.method == "exact":
            with torch.no_grad(), warnings.catch_warnings():
                # read-only rows (a memory-mapped input): torch warns, nothing writes to them
                warnings.simplefilter("ignore", UserWarning)
                qt = torch.from_numpy(q)
                zt = torch.from_numpy(self._Z)
                # ||q - z||^2 up to the per-query constant ||q||^2, which does not change ranks
                # (one fused product, without two extra passes over the score block)
                score = torch.addmm(torch.from_numpy(self._znorm)[None, :], qt, zt.T,
                                    beta=1.0, alpha=-2.0)
                c_eff = min(c, self.n_samples)
                val, cand = torch.topk(score, c_eff, dim=1, largest=False, sorted=True)
                cand = cand.numpy().astype(np.int64)
                d2 = (val + (qt * qt).sum(1, keepdim=True)).numpy()
        else:
            d2, cand = self._index.search(np.ascontiguousarray(q), min(c, self.n_samples))
            cand = cand.astype(np.int64)
        if self.reduce_dim is not None:
            # Re-rank the candidates by their exact distance in the full dimension.
            valid = cand >= 0
            d2 = full_distances(self._X, cand, self._X[sel], valid)
        else:
            d2 = d2.astype(np.float32, copy=False)
            d2[cand < 0] = np.inf
        return self._finish(rows, cand, d2)

    def _finish(self, rows, cand, d2):
        """The ``n_neighbors`` nearest of each row's candidates ``cand`` (m, c) at squared
        distances ``d2`` (m, c), the row itself excluded, ties in candidate order."""
        k = self.n_neighbors
        d2 = np.where(cand == rows[:, None], np.inf, d2)  # exclude the row itself
        order = np.argsort(d2, axis=1, kind="stable")[:, :k]
        ind = np.take_along_axis(cand, order, axis=1)
        dist2 = np.take_along_axis(d2, order, axis=1)
        if ind.shape[1] < k:  # fewer rows than neighbours asked: pad
            pad = k - ind.shape[1]
            ind = np.pad(ind, ((0, 0), (0, pad)), constant_values=-1)
            dist2 = np.pad(dist2, ((0, 0), (0, pad)), constant_values=np.inf)
        ind = np.where(np.isfinite(dist2), ind, -1)
        dist = np.sqrt(np.maximum(dist2, 0.0)).astype(np.float32)
        return ind, dist

    # -- the exact search of every row: each pair's distance computed once --------------------
    def exact_tiles(self, i: int, block_size: int | None = None) -> list[tuple]:
        """Candidates from the tiles ``(i, j)``, ``j >= i``, of the exact all-rows search.

        The rows are cut into :meth:`blocks`; tile ``(i, j)`` holds the squared distances
        between blocks ``i`` and ``j``, computed once for both (the distance matrix is
        symmetric: half the products of a row-by-row search). Each tile gives each row of
        both blocks its ``n_neighbors + 1`` nearest in the other block. Combine the pieces of
        all tiles with :class:`ExactMerge`.

        Returns
        -------
        list of (target, source, candidates, d2)
            ``candidates`` (rows of block ``target``, c), int64 row numbers in block
            ``source``; ``d2`` their squared distances, float32.
        """
        import torch

        if self.method != "exact":
            raise InputError(f"exact_tiles: the index is {self.method!r}, not 'exact'")
        bounds = self.blocks(block_size)
        a0, a1 = bounds[i]
        c = self.n_candidates + 1
        out = []
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # read-only rows: nothing writes
            zt = torch.from_numpy(self._Z)
            zn = torch.from_numpy(self._znorm)
            zi = zt[a0:a1]
            for j in range(i, len(bounds)):
                b0, b1 = bounds[j]
                # ||z_a||^2 + ||z_b||^2 - 2 z_a . z_b in one fused product and one pass
                D = torch.addmm(zn[b0:b1][None, :], zi, zt[b0:b1].T, beta=1.0, alpha=-2.0)
                D += zn[a0:a1, None]
                val, cand = torch.topk(D, min(c, b1 - b0), dim=1, largest=False, sorted=True)
                out.append((i, j, cand.numpy().astype(np.int64) + b0, val.numpy()))
                if j != i:
                    val, cand = torch.topk(D.T.contiguous(), min(c, a1 - a0), dim=1,
                                           largest=False, sorted=True)
                    out.append((j, i, cand.numpy().astype(np.int64) + a0, val.numpy()))
        return out


class ExactMerge:
    """Collects the pieces of :meth:`KnnIndex.exact_tiles` (in any order) and answers each
    block once all of its pieces are in, merging them in block order, so the lists do not
    depend on the order the tiles were computed in (in one process or in Ray tasks).

    Parameters
    ----------
    index : KnnIndex
        An ``"exact"`` index.
    block_size : int, optional
        The tiles' block size (default: the index's).
    """

    def __init__(self, index: KnnIndex, block_size: int | None = None):
        self.index = index
        self.bounds = index.blocks(block_size)
        self._pieces = [dict() for _ in self.bounds]

    def add(self, pieces) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Take tile pieces; returns ``(rows, indices, distances)`` of every block they
        completed (as :meth:`KnnIndex.search_rows` answers)."""
        nb = len(self.bounds)
        done = []
        for target, source, cand, d2 in pieces:
            got = self._pieces[target]
            got[source] = (cand, d2)
            if len(got) == nb:
                order = range(nb)
                cand = np.concatenate([got[j][0] for j in order], axis=1)
                d2 = np.concatenate([got[j][1] for j in order], axis=1)
                self._pieces[target] = None
                a, b = self.bounds[target]
                rows = np.arange(a, b, dtype=np.int64)
                done.append((rows, *self.index._finish(rows, cand, d2)))
        return done


def _check_int(value, name, low):
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < low:
        raise InputError(f"{name}: expected an int >= {low}, got {value!r}")
    return int(value)


def build_knn_index(X, n_neighbors: int = 10, *, index: str = "auto", reduce_dim="auto",
                    n_candidates: int | None = None, nlist: int | None = None, nprobe: int = 8,
                    hnsw_m: int = 32, ef_search: int = 64, exact_max: int = 50_000,
                    block_size: int | None = None, random_state=0,
                    n_jobs: int | None = None) -> KnnIndex:
    """Build a :class:`KnnIndex` over the rows of ``X``.

    Parameters
    ----------
    X : array-like of shape (n_samples, n_features), dtype float16/32/64
        Rows to index (and to query: the search is a self-kNN).
    n_neighbors : int, default=10
        Neighbours per row, the row itself excluded.
    index : {"auto", "exact", "flat", "ivf", "hnsw"}, default="auto"
        Backend (see the module docstring). ``"auto"`` is ``"exact"`` up to ``exact_max`` rows,
        else ``"ivf"``.
    reduce_dim : int, None or "auto", default="auto"
        Search in a PCA-reduced space of this dimension and re-rank ``n_candidates`` candidates
        in the full one. ``"auto"``: none for ``"exact"``/``"flat"``; 32 for ``"ivf"``/``"hnsw"``
        when ``n_features > 64`` (as accurate as 64 on 384-d features and faster:
        benchmarks/README.md, "kNN backends").
    n_candidates : int, optional
        Candidates per row re-ranked in full dimension when reducing; default
        ``3 * n_neighbors``.
    nlist : int, optional
        IVF cells; default ``round(2 * sqrt(n_samples))`` clipped to [16, 4096], trained on at
        most ``50 * nlist`` sampled rows.
    nprobe : int, default=8
        IVF cells visited per query.
    hnsw_m, ef_search : int, default=32, 64
        HNSW graph degree and search breadth.
    exact_max : int, default=50000
        Largest ``n_samples`` that ``"auto"`` sends to the exact search.
    block_size : int, optional
        Rows per block: the exact search of every row computes tiles of ``block_size`` x
        ``block_size`` distances (default 2,048: 16 MiB); the other backends answer query
        blocks of this many rows (default 16,384).
    random_state : int, Generator or None, default=0
        Seeds the IVF training sample and k-means.
    n_jobs : int, optional
        Threads of the BLAS and OpenMP pools (faiss, torch) while the index is built, set
        with threadpoolctl and restored afterwards (default: leave them as they are).

    Returns
    -------
    KnnIndex
    """
    X = read_rows(X, name="X", dtype=np.float32)
    n, d = X.shape
    n_neighbors = _check_int(n_neighbors, "n_neighbors", 1)
    if n_neighbors >= n:
        raise InputError(f"n_neighbors: {n_neighbors} must be smaller than the number of rows ({n})")
    if index not in _METHODS:
        raise InputError(f"index: expected one of {_METHODS}, got {index!r}")
    method, reduce_dim, n_candidates = knn_settings(
        index, reduce_dim, n_candidates, n_rows=n, n_features=d, n_neighbors=n_neighbors,
        exact_max=exact_max)
    rng = check_random_state(random_state)
    if reduce_dim is not None:
        mean, comps = _pca(X, reduce_dim, rng)
        Z = np.empty((n, reduce_dim), dtype=np.float32)
        for s in range(0, n, 65536):
            Z[s:s + 65536] = (X[s:s + 65536] - mean) @ comps
    else:
        Z = X
    if block_size is None:
        if method == "exact":
            # tiles of 2,048 x 2,048 distances (16 MiB; 1,024 and 2,048 alike, larger slower:
            # benchmarks/README.md, "kNN backends")
            block_size = _EXACT_TILE
        else:
            block_size = 16384
    block_size = _check_int(block_size, "block_size", 1)
    with _thread_limit(n_jobs):
        faiss_index = _build_faiss_index(Z, method, nlist, hnsw_m, rng)
    idx = KnnIndex(X, Z, n_neighbors, method, reduce_dim, n_candidates, block_size,
                   faiss_index=faiss_index, nprobe=nprobe, ef_search=ef_search)
    if faiss_index is not None:
        idx._apply_search_params()
    return idx


def _thread_limit(n_jobs):
    """threadpoolctl's cap on the BLAS/OpenMP pools, or nothing when ``n_jobs`` is None."""
    if n_jobs is None:
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=_check_int(n_jobs, "n_jobs", 1))


def _build_faiss_index(Z, method, nlist, hnsw_m, rng):
    """The trained, filled faiss index over ``Z`` (None for the torch exact search)."""
    faiss_index = None
    n, zd = Z.shape
    if method != "exact":
        faiss = _faiss()
        if method == "flat":
            faiss_index = faiss.IndexFlatL2(zd)
        elif method == "hnsw":
            faiss_index = faiss.IndexHNSWFlat(zd, int(hnsw_m))
            faiss_index.hnsw.efConstruction = max(40, 2 * int(hnsw_m))
        else:
            if nlist is None:
                nlist = int(np.clip(round(2 * math.sqrt(n)), 16, 4096))
            nlist = min(_check_int(nlist, "nlist", 1), n)
            faiss_index = ivf_index(faiss.IndexFlatL2(zd), zd, nlist)
            faiss_index.cp.seed = int(rng.integers(2**31 - 1))
            # faiss wants >= 39 training points per cell; 50 is enough and keeps training cheap.
            n_train = min(n, 50 * nlist)
            train = Z if n_train == n else Z[np.sort(rng.choice(n, n_train, replace=False))]
            faiss_index.train(np.ascontiguousarray(train))
        faiss_index.add(Z)
    return faiss_index


def ivf_index(quantizer, d: int, nlist: int):
    """The IVF index of the approximate search: cells from ``quantizer``, the rows stored in
    float16 (faiss ``IndexIVFScalarQuantizer``, ``QT_fp16``).

    Float16 codes halve the index and speed up its scan while leaving the candidate lists
    nearly as a float32 ``IndexIVFFlat``'s, and the candidates are re-ranked in full
    dimension anyway (benchmarks/README.md, "kNN backends")."""
    faiss = _faiss()
    return faiss.IndexIVFScalarQuantizer(quantizer, int(d), int(nlist),
                                         faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_L2)


def knn_search(X, n_neighbors: int = 10, *, verbose: bool = False,
               **index_params) -> tuple[np.ndarray, np.ndarray]:
    """k nearest neighbours of every row of ``X`` among the rows of ``X`` (itself excluded).

    Parameters
    ----------
    X : array-like of shape (n_samples, n_features) or KnnIndex
        Rows to search, or an index built by :func:`build_knn_index`.
    n_neighbors : int, default=10
        Neighbours per row.
    verbose : bool, default=False
        Show a progress bar over query blocks.
    **index_params
        Passed to :func:`build_knn_index` (``index``, ``reduce_dim``, ``nprobe``, ...).

    Returns
    -------
    indices : ndarray of shape (n_samples, n_neighbors), dtype int64
    distances : ndarray of shape (n_samples, n_neighbors), dtype float32
        Euclidean distances, nearest first.

    Examples
    --------
    >>> import numpy as np
    >>> X = np.random.default_rng(0).normal(size=(100, 8)).astype(np.float32)
    >>> ind, dist = knn_search(X, 5)
    >>> ind.shape, bool((ind != np.arange(100)[:, None]).all())
    ((100, 5), True)
    """
    from logosp.utils import progress

    with _thread_limit(index_params.get("n_jobs")):
        idx = X if isinstance(X, KnnIndex) else build_knn_index(X, n_neighbors, **index_params)
        ind = np.empty((idx.n_samples, idx.n_neighbors), dtype=np.int64)
        dist = np.empty((idx.n_samples, idx.n_neighbors), dtype=np.float32)
        if idx.method == "exact":  # tiles of the symmetric distance matrix, each pair once
            merge = ExactMerge(idx)
            for i in progress(range(len(merge.bounds)), desc="knn",
                              disable=None if verbose else True):
                for rows, i_, d_ in merge.add(idx.exact_tiles(i)):
                    ind[rows], dist[rows] = i_, d_
            return ind, dist
        for rows in progress(idx.query_blocks(), desc="knn", disable=None if verbose else True):
            ind[rows], dist[rows] = idx.search_rows(rows)
    return ind, dist


def knn_graph(indices: np.ndarray, distances: np.ndarray, *, gamma: float,
              dtype=np.float64) -> sp.csr_matrix:
    """Symmetric affinity graph from kNN lists, weights ``exp(-gamma * distance)``.

    The graph is the union of the directed kNN edges (``W = max(W_knn, W_knn.T)``), so an
    edge exists when either end lists the other; the diagonal is zero.

    Parameters
    ----------
    indices : ndarray of shape (n_samples, n_neighbors), dtype int
        Neighbour rows; entries ``-1`` are skipped.
    distances : ndarray of shape (n_samples, n_neighbors)
        Euclidean distances matching ``indices``.
    gamma : float
        Kernel rate (the paper's gamma; the authors' code uses ``1 / n_features``).
    dtype : numpy dtype, default=np.float64

    Returns
    -------
    W : scipy.sparse.csr_matrix of shape (n_samples, n_samples)
    """
    indices = np.asarray(indices)
    distances = np.asarray(distances)
    if indices.ndim != 2 or indices.shape != distances.shape:
        raise InputError(
            f"indices/distances: expected two arrays of the same shape (n_samples, n_neighbors), "
            f"got {indices.shape} and {distances.shape}"
        )
    n, k = indices.shape
    rows = np.repeat(np.arange(n, dtype=np.int64), k)
    cols = indices.reshape(-1).astype(np.int64)
    keep = (cols >= 0) & (cols != rows)
    if (cols[keep] >= n).any():
        raise InputError(f"indices: contains row numbers >= n_samples ({n})")
    w = np.exp(-float(gamma) * distances.reshape(-1)[keep].astype(np.float64)).astype(dtype)
    W = sp.csr_matrix((w, (rows[keep], cols[keep])), shape=(n, n))
    W.sum_duplicates()
    W = W.maximum(W.T).tocsr()
    W.sort_indices()
    return W


def build_knn_graph(X, n_neighbors: int = 10, *, gamma: float, dtype=np.float64,
                    **index_params) -> sp.csr_matrix:
    """:func:`knn_search` followed by :func:`knn_graph`."""
    ind, dist = knn_search(X, n_neighbors, **index_params)
    return knn_graph(ind, dist, gamma=gamma, dtype=dtype)


def knn_recall(indices: np.ndarray, exact_indices: np.ndarray) -> float:
    """Mean recall@k of approximate neighbour lists against exact ones (row-wise sets)."""
    indices = np.asarray(indices)
    exact_indices = np.asarray(exact_indices)
    if indices.shape[0] != exact_indices.shape[0]:
        raise InputError(
            f"indices: {indices.shape[0]} rows, exact_indices: {exact_indices.shape[0]} rows"
        )
    k = exact_indices.shape[1]
    hits = 0
    for a, b in zip(indices, exact_indices):
        hits += np.intersect1d(a[a >= 0], b).size
    return hits / float(k * exact_indices.shape[0])
