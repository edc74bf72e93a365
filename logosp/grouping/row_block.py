"""One block of rows of the sparse GFT grouper: its features, kNN part, graph rows and the
eigensolver's basis rows.

A :class:`RowBlock` holds the rows one worker owns and runs every per-row step of the sparse
GFT grouper on them; everything it returns to the caller is small (k x k Gram matrices,
patterns x d projections, centroid partial sums, per-cell counts) or is a *payload* addressed
to another block (rows moved to their owner, kNN queries, reversed graph edges, halo rows of a
block product). Which process holds the block, and how payloads travel, is the executor's
business (:class:`logosp.grouping.block_eigen.LocalExecutor` in-process, or Ray actors in
:mod:`logosp.distributed.gft`); the algorithm is the same.

Row numbering. Rows arrive in input order (``orig``: their position in the concatenated
shards). After placement, block ``r`` owns the contiguous *placed* ids
``offsets[r]:offsets[r + 1]``, its rows sorted by ``orig``; kNN lists and graph columns use
placed ids, so the owner of a column is ``searchsorted(offsets, id)`` and no S-length map is
needed anywhere. Random choices that must not depend on the placement (the eigensolver start,
the samples) are functions of ``orig`` (:func:`hash_uniform`).

Halo. A block's graph rows have columns owned by other blocks; those distinct columns are its
*halo*, sorted by placed id (hence grouped by owner in block order). Each block product moves
only the halo rows of the basis (``halo_send`` -> ``*_recv``), so its cost is the cut-edge
share, which the placement (cells of a coarse quantizer assigned to blocks) keeps small.
"""

from __future__ import annotations

import os
import resource

import numpy as np
import scipy.sparse as sp

from logosp.exceptions import CorruptFileError, InputError
from logosp.grouping._validation import check_features
from logosp.grouping.knn_graph import full_distances, ivf_index

__all__ = ["RowBlock", "hash_uniform", "open_shard", "peak_rss_gib", "reset_peak_rss"]

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)


def _splitmix(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = x + _M1
        z = (z ^ (z >> np.uint64(30))) * _M2
        z = (z ^ (z >> np.uint64(27))) * _M3
        return z ^ (z >> np.uint64(31))


def hash_uniform(ids: np.ndarray, n_cols: int, seed: int) -> np.ndarray:
    """Uniform numbers in [0, 1) that depend only on (seed, row id, column): a counter-based
    generator, so a row draws the same values whichever block holds it.

    Returns
    -------
    U : ndarray of shape (len(ids), n_cols), float64
    """
    ids = np.asarray(ids, dtype=np.uint64)
    key = _splitmix(np.array([seed & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64))[0]
    out = np.empty((ids.size, n_cols), dtype=np.float64)
    cols = np.arange(n_cols, dtype=np.uint64)
    step = 1 << 16
    with np.errstate(over="ignore"):
        for s in range(0, ids.size, step):
            z = _splitmix((ids[s:s + step, None] * np.uint64(n_cols) + cols[None, :]) ^ key)
            out[s:s + step] = (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))
    return out


def open_shard(data, name: str):
    """A shard as an array: an ndarray as is, a ``.npy`` path memory-mapped (never pickled)."""
    if isinstance(data, (str, os.PathLike)):
        path = os.fspath(data)
        if not os.path.isfile(path):
            raise InputError(f"{name}: no such file {path!r}; check the shard list")
        try:
            return np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise CorruptFileError(
                f"{name}: {path!r} is not a readable .npy array ({exc}); rewrite the shard "
                "with np.save") from exc
    return data


def peak_rss_gib() -> float:
    """Peak resident set size of this process in GiB: ``VmHWM`` (which
    :func:`reset_peak_rss` resets) where /proc has it, else ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def reset_peak_rss() -> bool:
    """Restart this process's peak RSS count (Linux ``clear_refs``); whether it could."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _torch_csr(M: sp.csr_matrix):
    """A torch CSR tensor sharing ``M``'s arrays (torch's sparse x dense product was measured
    ~2x faster than scipy's on one thread for kNN-sized rows and b ~ 50 columns)."""
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(
            torch.from_numpy(M.indptr.astype(np.int64)),
            torch.from_numpy(M.indices.astype(np.int64)), torch.from_numpy(M.data),
            size=M.shape)


#: Attributes a checkpoint leaves out (:meth:`RowBlock.state`).
_TRANSIENT = frozenset({"_quant", "_ivf", "_Mloc", "_Mhalo"})


def _writable(x):
    """``x`` with every read-only array in it (through dicts, lists, tuples and scipy
    sparse matrices) replaced by a writable copy."""
    if isinstance(x, np.ndarray):
        return x if x.flags.writeable else x.copy()
    if sp.issparse(x):
        return x.copy()
    if isinstance(x, dict):
        return {k: _writable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_writable(v) for v in x)
    return x


#: Widest block whose products go through scipy rather than torch (block_eigen's vectors).
_SCIPY_MAX_COLS = 2


def _chunks(n: int, step: int = 65536):
    for s in range(0, n, step):
        yield s, min(s + step, n)


class RowBlock:
    """The rows of one block and every per-row step of the sparse GFT grouper on them.

    Parameters
    ----------
    index : int
        This block's number in ``0..n_blocks-1``.
    n_blocks : int
        Blocks in all.
    dtype : {"float64", "float32"}, default="float64"
        Precision of the affinity and the eigensolver basis.

    Notes
    -----
    Methods ending in ``_send`` return a list of ``n_blocks`` payloads (``None`` for itself and
    for blocks it has nothing for); the matching ``_recv`` method takes the list of payloads
    addressed to this block, in sender order. Other methods return small reductions that the
    caller sums over blocks.
    """

    def __init__(self, index: int, n_blocks: int, dtype: str = "float64"):
        self.index = int(index)
        self.n_blocks = int(n_blocks)
        self.dtype = np.dtype(dtype)
        self._parts: list[dict] = []  # loaded shards, before placement
        self._own_ids = None  # placement: input row numbers this block keeps
        self._placed = self._sent_rows = 0
        self._placing_last = False
        self.F = None        # (n, d) float32 unit rows, owned after placement
        self.orig = None     # (n,) int64 input row numbers
        self.weight = None   # (n,) float64 or None
        self.Z = None        # (n, r) float32 search-space rows
        self.offsets = None  # (n_blocks + 1,) placed-id ranges
        self.basis: dict[str, np.ndarray] = {}
        self.sent_bytes: dict[str, int] = {}

    # ----------------------------------------------------------------------- bookkeeping
    @property
    def n(self) -> int:
        return 0 if self.F is None else int(self.F.shape[0])

    def _account(self, stage: str, payloads: list) -> list:
        total = 0
        for j, p in enumerate(payloads):
            if p is None or j == self.index:
                continue
            for piece in (p if isinstance(p, list) else [p]):
                items = (piece.values() if isinstance(piece, dict)
                         else (piece if isinstance(piece, tuple) else (piece,)))
                total += sum(int(getattr(a, "nbytes", 0)) for a in items)
        self.sent_bytes[stage] = self.sent_bytes.get(stage, 0) + total
        return payloads

    def stats(self) -> dict:
        """Peak RSS of this process (GiB, since :func:`reset_peak_rss`), pid, rows held,
        bytes sent per stage."""
        return {"block": self.index, "pid": os.getpid(), "rows": self.n,
                "peak_rss_gib": peak_rss_gib(), "sent_bytes": dict(self.sent_bytes)}

    def ping(self) -> int:
        return os.getpid()

    # -------------------------------------------------------------------------- checkpoints
    def state(self, exclude: tuple = ()) -> dict:
        """This block's attributes as a checkpoint (without those named in ``exclude``),
        for :meth:`from_state`: taken between stages, when no exchange is half done.

        The faiss indexes and torch copies of the graph are left out (``None``): they are
        not picklable, and no stage after a checkpoint needs them (the indexes serve the
        kNN search and recall check only; torch's CSR copies are remade on first use).
        """
        return {k: (None if k in _TRANSIENT else v) for k, v in self.__dict__.items()
                if k not in exclude}

    @classmethod
    def from_state(cls, *states: dict) -> RowBlock:
        """A block from :meth:`state` dicts (later ones update earlier ones); arrays are
        copied when read-only (as read from an object store: later stages write in place)."""
        block = cls.__new__(cls)
        for st in states:
            block.__dict__.update({k: _writable(v) for k, v in st.items()})
        return block

    # ----------------------------------------------------------------------------- loading
    def describe(self, sources: list) -> list:
        """Shape and dtype of each shard (a path's header only), checked as
        :func:`~logosp.grouping._validation.check_features` checks an array's.

        Parameters
        ----------
        sources : list of (shard_number, data)

        Returns
        -------
        list of (shard_number, shape, dtype name)
        """
        from logosp.grouping._validation import (
            _check_block_dtype,
            _check_block_shape,
            _to_numpy_block,
        )

        out = []
        for shard, data in sources:
            name = f"shards[{shard}]"
            arr = _to_numpy_block(open_shard(data, name), name)
            _check_block_dtype(arr, name)
            _check_block_shape(arr, name, None)
            out.append((shard, tuple(int(x) for x in arr.shape), arr.dtype.name))
        return out

    def load(self, sources: list, n_features: int) -> tuple[int, int]:
        """Read and check this block's shards.

        Parameters
        ----------
        sources : list of (shard_number, row_offset, data, weight)
            ``data``: an ndarray or a ``.npy`` path (memory-mapped); ``weight``: None or an
            array of the shard's rows.
        n_features : int
            Width every shard must have (the first shard's).

        Returns
        -------
        (rows, bytes) read.
        """
        nbytes = 0
        self._d = int(n_features)
        for shard, offset, data, weight in sources:
            name = f"shards[{shard}]"
            arr = open_shard(data, name)
            F = check_features(arr, name=name, dtype=np.float32, n_features=self._d,
                               owner="shards[0]")
            w = None if weight is None else np.asarray(weight, dtype=np.float64)
            self._parts.append({"F": F, "orig": np.arange(offset, offset + F.shape[0],
                                                          dtype=np.int64), "w": w})
            nbytes += F.nbytes
        return sum(p["F"].shape[0] for p in self._parts), nbytes

    def pca_stats(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(rows, column sums (d,), X^T X (d, d)), float64, for a PCA of all blocks' rows."""
        # the width every block was told in load: a block that loaded no shard (more
        # workers than shards) adds zeros of the right shape
        d = self._d
        s, c, n = np.zeros(d), np.zeros((d, d)), 0
        for p in self._parts:
            for a, b in _chunks(p["F"].shape[0]):
                blk = p["F"][a:b].astype(np.float64)
                s += blk.sum(0)
                c += blk.T @ blk
            n += p["F"].shape[0]
        return n, s, c

    def set_projection(self, mean, comps) -> None:
        """Search-space rows ``Z = (F - mean) @ comps`` (``comps`` None: Z is F)."""
        self._mean, self._comps = mean, comps
        for p in self._parts:
            p["Z"] = self._project(p["F"])

    def _project(self, F):
        if self._comps is None:
            return F
        Z = np.empty((F.shape[0], self._comps.shape[1]), dtype=np.float32)
        for a, b in _chunks(F.shape[0]):
            Z[a:b] = (F[a:b] - self._mean) @ self._comps
        return Z

    def sample_search_rows(self, fraction: float, seed: int):
        """Search-space rows whose hash of ``orig`` falls below ``fraction``: (orig, Z)."""
        ids, rows = [], []
        for p in self._parts:
            keep = hash_uniform(p["orig"], 1, seed)[:, 0] < fraction
            ids.append(p["orig"][keep])
            rows.append(p["Z"][keep])
        if not ids:
            return np.zeros(0, np.int64), None
        return np.concatenate(ids), np.concatenate(rows)

    # --------------------------------------------------------------------------- placement
    def cell_counts(self, centroids: np.ndarray) -> np.ndarray:
        """Assign every loaded row to its nearest cell; rows per cell, int64 (n_cells,)."""
        import faiss

        q = faiss.IndexFlatL2(centroids.shape[1])
        q.add(np.ascontiguousarray(centroids, dtype=np.float32))
        counts = np.zeros(centroids.shape[0], dtype=np.int64)
        for p in self._parts:
            cell = np.empty(p["Z"].shape[0], dtype=np.int64)
            for a, b in _chunks(p["Z"].shape[0]):
                cell[a:b] = q.search(np.ascontiguousarray(p["Z"][a:b]), 1)[1][:, 0]
            p["cell"] = cell
            counts += np.bincount(cell, minlength=centroids.shape[0])
        return counts

    def place_ids_send(self, cell_owner: np.ndarray) -> list:
        """The input row numbers addressed to each block, int64 (None for a block that gets
        none, and for this block: its own stay here)."""
        out: list = [[] for _ in range(self.n_blocks)]
        for p in self._parts:
            # each row's block, kept for place_send's runs (its cell is not needed again)
            dest = p["dest"] = cell_owner[p.pop("cell")]
            for j in np.unique(dest):
                out[int(j)].append(p["orig"][dest == j])
        out = [np.concatenate(o) if o else None for o in out]
        self._own_ids, out[self.index] = out[self.index], None
        return self._account("placement", out)

    def place_ids_recv(self, payloads: list) -> int:
        """Learn this block's rows (in input order) and allocate them; returns their count."""
        ids = [q for q in payloads if q is not None]
        if self._own_ids is not None:
            ids.append(self._own_ids)
        self._own_ids = None
        self.orig = (np.sort(np.concatenate(ids)) if ids else np.zeros(0, np.int64))
        self.F = np.empty((self.orig.size, self._d), dtype=np.float32)
        self.weight = None
        self._placed = self._sent_rows = 0
        self._placing_last = False
        return int(self.orig.size)

    def _place(self, piece: dict) -> None:
        pos = np.searchsorted(self.orig, piece["orig"])
        self.F[pos] = piece["F"]
        if piece["w"] is not None:
            if self.weight is None:
                self.weight = np.empty(self.orig.size, np.float64)
            self.weight[pos] = piece["w"]
        self._placed += pos.size

    def place_send(self, part=None) -> list:
        """Rows addressed to the block owning their cell, as lists of per-shard pieces
        ``{"F", "orig", "w"}`` (None for a block that gets nothing); after
        :meth:`place_ids_send` (which gave every row its block) / :meth:`place_ids_recv`.

        ``part``: ``(r, n_parts)``, only the r-th of ``n_parts`` contiguous ranges of the
        block's loaded rows, shard after shard (default all); the runs are sent in order
        ``r = 0, 1, ...``, and each loaded shard is let go once its last row is sent.

        Memory: the rows addressed to this block are written into place here (``None`` in
        their place), and every piece received goes straight into place too: a block holds
        its rows once, plus one run's pieces. Only the rows that move go through the object
        store, a run at a time: the store's pages that a worker maps to write or read a
        payload stay counted in its resident memory after the object is freed (placing all
        rows at once left a full block's features mapped that way: 0.72 GiB per worker at a
        million rows; benchmarks/README.md).
        """
        r, n_parts = (0, 1) if part is None else (int(part[0]), int(part[1]))
        out: list = [[] for _ in range(self.n_blocks)]
        # run r: the r-th of n_parts contiguous ranges of the loaded rows, shard after shard,
        # each shard let go once its last row is sent (a memory-mapped shard's pages count as
        # resident once read)
        total = sum(p["F"].shape[0] for p in self._parts) + self._sent_rows
        a, b = total * r // n_parts, total * (r + 1) // n_parts
        start = self._sent_rows
        while self._parts and start < b:
            p = self._parts[0]
            m0 = p["F"].shape[0]
            sl = slice(max(a - start, 0), min(b - start, m0))
            dest = p["dest"][sl]
            F, orig = p["F"][sl], p["orig"][sl]
            w = None if p["w"] is None else p["w"][sl]
            for j in np.unique(dest):
                m = dest == j
                piece = {"F": F[m], "orig": orig[m], "w": None if w is None else w[m]}
                if j == self.index:
                    self._place(piece)
                else:
                    out[int(j)].append(piece)
            del dest, F, orig, w
            if sl.stop < m0:
                break
            start += m0
            self._sent_rows += m0
            del p
            self._parts.pop(0)
        self._placing_last = r == n_parts - 1
        if self._placing_last:
            self._parts = []
        out = [(o or None) for o in out]
        return self._account("placement", out)

    def place_recv(self, payloads: list) -> int:
        """Write the pieces addressed to this block into place; returns the rows placed so far
        (all of the block's rows after the last run)."""
        for p in payloads:
            for q in (p or ()):
                self._place(q)
        if self._placing_last and self._placed != self.orig.size:  # cannot happen: a bug
            raise RuntimeError(f"placement: block {self.index} got {self._placed} rows, "
                               f"expected {self.orig.size}")
        return int(self._placed)

    def set_offsets(self, offsets) -> None:
        """Placed-id ranges of every block; computes this block's search-space rows."""
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.off = int(self.offsets[self.index])
        self.Z = self._project(self.F) if self.n else np.zeros((0, 1), np.float32)

    def _owner(self, gids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.offsets, gids, side="right") - 1

    # --------------------------------------------------------------------------------- kNN
    def knn_build(self, centroids, method: str, n_neighbors: int, n_candidates: int,
                  nprobe: int, cell_owner) -> None:
        """This block's part of the kNN index: its own rows (IVF cells or exact)."""
        self._k = int(n_neighbors)
        self._method = method
        self.knn_ind = self.knn_dist = None
        self._reduce = self._comps is not None
        self._c = (int(n_candidates) if self._reduce else int(n_neighbors)) + 1
        self._cell_owner = None if cell_owner is None else np.asarray(cell_owner)
        self._xnorm = np.einsum("ij,ij->i", self.F, self.F) if self.n else np.zeros(0, np.float32)
        if method == "ivf":
            import faiss

            self._quant = faiss.IndexFlatL2(centroids.shape[1])
            self._quant.add(np.ascontiguousarray(centroids, dtype=np.float32))
            self._ivf = ivf_index(self._quant, centroids.shape[1], centroids.shape[0])
            # the cells come trained; the float16 codes need no training beyond a call
            self._ivf.train(np.ascontiguousarray(centroids, dtype=np.float32))
            if self.n:
                self._ivf.add_with_ids(np.ascontiguousarray(self.Z),
                                       np.arange(self.off, self.off + self.n, dtype=np.int64))
            self._ivf.nprobe = int(nprobe)
            self._nprobe = int(nprobe)
        else:
            self._znorm = np.einsum("ij,ij->i", self.Z, self.Z).astype(np.float32)

    def _search_part(self, Zq, Xq, c, exact_full=False, cells=None):
        """Top ``c`` candidates among this block's rows: (placed ids, search d2, full d2).

        ``cells``: each query's nearest IVF cell when the caller has it (the search runs cell
        by cell; found with the quantizer otherwise)."""
        import torch

        nq = Zq.shape[0]
        if not Zq.flags.writeable:  # a payload read from the object store: torch wants a copy
            Zq = np.array(Zq)
        if self.n == 0 or nq == 0:
            return (np.full((nq, c), -1, np.int64), np.full((nq, c), np.inf, np.float32),
                    np.full((nq, c), np.inf, np.float32))
        if exact_full or self._method == "exact":
            Zp, zn = (self.F, self._xnorm) if exact_full else (self.Z, self._znorm)
            ce = min(c, self.n)
            cand = np.empty((nq, ce), np.int64)
            sd2 = np.empty((nq, ce), np.float32)
            step = int(np.clip((1 << 24) // max(1, self.n), 16, 4096))
            with torch.no_grad():
                zt = torch.from_numpy(np.ascontiguousarray(Zp))
                znt = torch.from_numpy(np.ascontiguousarray(zn, dtype=np.float32))
                for a in range(0, nq, step):
                    qt = torch.from_numpy(np.ascontiguousarray(Zq[a:a + step]))
                    score = torch.addmm(znt[None, :], qt, zt.T, beta=1.0, alpha=-2.0)
                    val, ix = torch.topk(score, ce, dim=1, largest=False, sorted=True)
                    cand[a:a + step] = ix.numpy()
                    sd2[a:a + step] = (val + (qt * qt).sum(1, keepdim=True)).numpy()
            cand += self.off
            if ce < c:
                cand = np.pad(cand, ((0, 0), (0, c - ce)), constant_values=-1)
                sd2 = np.pad(sd2, ((0, 0), (0, c - ce)), constant_values=np.inf)
        else:
            Zq = np.ascontiguousarray(Zq)
            # Queries cell by cell: the lists a run of them probes stay in the caches (the
            # answers do not depend on the order; see KnnIndex.query_order).
            if cells is None:
                cells = self._quant.search(Zq, 1)[1][:, 0]
            perm = np.argsort(cells, kind="stable")
            sd2, cand = np.empty((nq, c), np.float32), np.empty((nq, c), np.int64)
            sd2[perm], cand[perm] = self._ivf.search(np.ascontiguousarray(Zq[perm]), c)
            sd2 = np.where(cand >= 0, sd2, np.inf).astype(np.float32)
        if exact_full or not self._reduce:
            return cand, sd2, np.maximum(sd2, 0.0)
        # re-rank in full dimension with this block's rows
        valid = cand >= 0
        fd2 = full_distances(self.F, cand - self.off, Xq, valid)
        return cand, sd2, fd2

    def knn_send(self, exact_full: bool = False, rows=None, part=None) -> list:
        """Search own rows in own part; queries for the blocks owning other probed cells.

        ``exact_full``: exact search in full dimension sent to every block (the recall
        check); ``rows``: only these local rows; ``part``: ``(b, n_parts)``, only the b-th
        of ``n_parts`` contiguous runs of own rows (default all rows).
        """
        sl = None
        if part is not None:
            b, n_parts = part
            sl = slice(self.n * b // n_parts, self.n * (b + 1) // n_parts)
        elif rows is None:
            sl = slice(0, self.n)
        rows = (np.arange(sl.start, sl.stop) if sl is not None
                else np.asarray(rows, dtype=np.int64))
        c = self._k + 1 if exact_full else self._c
        # a run of rows: views, not copies (a copy of F was the kNN stage's memory peak)
        X = self.F[sl] if sl is not None else self.F[rows]
        Zq = X if exact_full else (self.Z[sl] if sl is not None else self.Z[rows])
        self._q = {"rows": rows, "c": c, "exact_full": exact_full}
        route = cells = None
        if not (exact_full or self._method == "exact") and self.n_blocks > 1 and rows.size:
            # the cells an IVF search of each row visits: only their owners are asked (the
            # nearest one also orders the own search)
            probes = self._quant.search(np.ascontiguousarray(Zq), self._nprobe)[1]
            route = self._cell_owner[np.maximum(probes, 0)]
            cells = probes[:, 0]
        self._q["cand"], self._q["sd2"], self._q["fd2"] = self._search_part(
            Zq, X, c, exact_full=exact_full, cells=cells)
        out = [None] * self.n_blocks
        self._q["sent"] = {}
        for j in range(self.n_blocks):
            if j == self.index or self.offsets[j + 1] == self.offsets[j]:
                continue
            m = np.arange(rows.size) if route is None else np.flatnonzero((route == j).any(1))
            if m.size == 0:
                continue
            self._q["sent"][j] = m
            out[j] = {"Z": np.ascontiguousarray(Zq[m]),
                      "X": None if (exact_full or not self._reduce)
                      else np.ascontiguousarray(X[m])}
        return self._account("knn_recall" if exact_full else "knn", out)

    def knn_answer(self, exact_full: bool, payloads: list) -> int:
        """Answer other blocks' queries against this block's part (kept for ``knn_reply``)."""
        c = self._k + 1 if exact_full else self._c
        out = [None] * self.n_blocks
        for i, p in enumerate(payloads):
            if p is None:
                continue
            X = p["Z"] if p["X"] is None else p["X"]
            out[i] = self._search_part(p["Z"], X, c, exact_full=exact_full)
        self._answers = self._account("knn_recall" if exact_full else "knn", out)
        return int(sum(p["Z"].shape[0] for p in payloads if p is not None))

    def knn_reply(self) -> list:
        """The answers of :meth:`knn_answer`, one payload per asking block."""
        out, self._answers = self._answers, None
        return out

    def knn_merge(self, payloads: list):
        """Merge the answers into the top-k lists of own rows.

        Returns the number of own rows that were queried on other blocks. For the recall
        check (``knn_send(exact_full=True)``) returns (hits, queries) against own lists.
        """
        q = self._q
        cand, sd2, fd2 = q["cand"], q["sd2"], q["fd2"]
        c = q["c"]
        for j, ans in enumerate(payloads):
            if ans is None:
                continue
            m = q["sent"][j]
            cc = np.concatenate([cand[m], ans[0]], axis=1)
            ss = np.concatenate([sd2[m], ans[1]], axis=1)
            ff = np.concatenate([fd2[m], ans[2]], axis=1)
            order = np.argsort(ss, axis=1, kind="stable")[:, :c]
            cand[m] = np.take_along_axis(cc, order, 1)
            sd2[m] = np.take_along_axis(ss, order, 1)
            fd2[m] = np.take_along_axis(ff, order, 1)
        gid = (self.off + q["rows"])[:, None]
        fd2 = np.where((cand == gid) | (cand < 0), np.inf, fd2)
        order = np.argsort(fd2, axis=1, kind="stable")[:, :self._k]
        ind = np.take_along_axis(cand, order, 1)
        d2 = np.take_along_axis(fd2, order, 1)
        ind = np.where(np.isfinite(d2), ind, -1)
        n_remote = len(np.unique(np.concatenate([np.zeros(0, np.int64)]
                                                + list(q["sent"].values()))))
        self._q = None
        if q["exact_full"]:
            approx = self.knn_ind[q["rows"]]
            hits = sum(np.intersect1d(a[a >= 0], b[b >= 0]).size for a, b in zip(approx, ind))
            return hits, int(ind.shape[0] * self._k)
        if self.knn_ind is None:  # the first run of rows of this search
            self.knn_ind = np.full((self.n, self._k), -1, dtype=np.int64)
            self.knn_dist = np.full((self.n, self._k), np.inf, dtype=np.float32)
        self.knn_ind[q["rows"]] = ind
        self.knn_dist[q["rows"]] = np.sqrt(np.maximum(d2, 0.0))
        return n_remote

    def recall_rows(self, fraction: float, seed: int) -> np.ndarray:
        """Local rows sampled (by hash of orig) for the recall check."""
        return np.flatnonzero(hash_uniform(self.orig, 1, seed)[:, 0] < fraction)

    # ------------------------------------------------------------------------------- graph
    def graph_send(self, gamma: float) -> list:
        """Directed kNN edges with weights ``exp(-gamma d)``; reversed ones go to the owner
        of their target, so every block can form ``max(W, W^T)`` for its rows."""
        k = self.knn_ind.shape[1]
        rows = np.repeat(np.arange(self.off, self.off + self.n, dtype=np.int64), k)
        cols = self.knn_ind.reshape(-1)
        keep = (cols >= 0) & (cols != rows)
        w = np.exp(-float(gamma) * self.knn_dist.reshape(-1)[keep].astype(np.float64)).astype(
            self.dtype)
        rows, cols = rows[keep], cols[keep]
        del self.knn_dist
        self.knn_ind = None
        # the search structures are done with (the recall check ran before)
        self.Z = self._ivf = self._quant = self._znorm = self._xnorm = None
        self._edges = (rows, cols, w)
        owner = self._owner(cols)
        out = [None] * self.n_blocks
        for j in range(self.n_blocks):
            if j == self.index:
                continue
            m = owner == j
            if m.any():
                out[j] = (cols[m], rows[m], w[m])  # reversed: row = target
        return self._account("graph", out)

    def graph_recv(self, payloads: list) -> dict:
        """This block's rows of the symmetric affinity, columns remapped to local + halo."""
        rows, cols, w = self._edges
        del self._edges
        S = int(self.offsets[-1])
        n = self.n
        W1 = sp.csr_matrix((w, (rows - self.off, cols)), shape=(n, S))
        W1.sum_duplicates()
        own = self._owner(cols) == self.index
        rr = [cols[own]] + [p[0] for p in payloads if p is not None]
        cc = [rows[own]] + [p[1] for p in payloads if p is not None]
        ww = [w[own]] + [p[2] for p in payloads if p is not None]
        W2 = sp.csr_matrix((np.concatenate(ww), (np.concatenate(rr) - self.off,
                                                 np.concatenate(cc))), shape=(n, S))
        W2.sum_duplicates()
        W = W1.maximum(W2).tocsr()
        del W1, W2
        W.sort_indices()
        gcol = W.indices.astype(np.int64)
        local = (gcol >= self.off) & (gcol < self.off + n)
        self.halo = np.unique(gcol[~local])
        idx = np.where(local, gcol - self.off, n + np.searchsorted(self.halo, gcol))
        W = sp.csr_matrix((W.data, idx, W.indptr), shape=(n, n + self.halo.size))
        self._W = W
        self._halo_owner = self._owner(self.halo)
        return {"nnz": int(W.nnz), "cut_nnz": int((~local).sum()), "halo": int(self.halo.size)}

    def halo_request_send(self) -> list:
        out = [None] * self.n_blocks
        for j in range(self.n_blocks):
            if j != self.index:
                m = self._halo_owner == j
                if m.any():
                    out[j] = self.halo[m]
        return self._account("graph", out)

    def halo_request_recv(self, payloads: list) -> int:
        """Remember which own rows each other block needs in every block product."""
        self._send_idx = {i: p - self.off for i, p in enumerate(payloads) if p is not None}
        return int(sum(v.size for v in self._send_idx.values()))

    def _vec(self, name):
        return getattr(self, name) if isinstance(name, str) and not name.startswith("@") \
            else self.basis[name[1:]]

    def halo_send(self, name: str, stage: str = "eigensolver") -> list:
        """Rows of ``name`` (an attribute, or ``"@key"`` for a basis block) other blocks need."""
        arr = self._vec(name)
        out = [None] * self.n_blocks
        for i, idx in self._send_idx.items():
            out[i] = np.ascontiguousarray(arr[idx])
        return self._account(stage, out)

    def _halo(self, payloads, like):
        got = [p for p in payloads if p is not None]
        if not got:
            return np.zeros((0,) + like.shape[1:], dtype=like.dtype)
        return np.concatenate(got)

    # ------------------------------------------------------------------ normalised Laplacian
    def degrees(self) -> tuple[float, int]:
        """Degrees of own rows (diagonal is empty): (sum, zero-degree rows)."""
        d = np.asarray(self._W.sum(axis=1)).ravel().astype(np.float64)
        self.sqrt_d = np.sqrt(np.maximum(d, 0.0))
        self.inv_sqrt_d = np.where(self.sqrt_d > 0, 1.0 / np.where(self.sqrt_d > 0,
                                                                    self.sqrt_d, 1.0), 0.0)
        return float(d.sum()), int((d <= 0).sum())

    def normalize_recv(self, payloads: list) -> None:
        """``M = D^{-1/2} W D^{-1/2}`` on own rows, with the halo's ``d^{-1/2}``, split into
        local and halo columns (so a block product needs no stacked copy of the basis)."""
        ext = np.concatenate([self.inv_sqrt_d, self._halo(payloads, self.inv_sqrt_d)])
        W = self._W
        del self._W
        M = sp.diags(self.inv_sqrt_d) @ W @ sp.diags(ext)
        M = M.tocsr().astype(self.dtype)
        M.sort_indices()
        n = self.n
        Ml, Mh = M[:, :n].tocsr(), M[:, n:].tocsr()
        # scipy matrices for the component search and the filtered Lanczos (torch's CSR
        # product has a large fixed cost per one-vector call); torch's copies (int64
        # indices) only once a wide block product asks for them (the subspace iteration)
        self._Mloc_sp, self._Mhalo_sp = Ml, Mh
        self._Mloc = self._Mhalo = None
        self.graph_nnz = int(M.nnz)

    def _Mhalo_coo(self):
        return self._Mhalo_sp.tocoo()

    def components_local(self) -> int:
        """Connected components of the local subgraph; number of them."""
        from scipy.sparse.csgraph import connected_components

        nc, lab = connected_components(self._Mloc_sp, directed=False)
        self.local_comp = lab.astype(np.int64)
        return int(nc)

    def components_recv(self, payloads: list):
        """Pairs (own local component, other block, its local component) joined by cut edges,
        and the smallest ``orig`` of every local component."""
        halo_comp = self._halo(payloads, self.local_comp)
        nc = int(self.local_comp.max()) + 1 if self.n else 0
        first = np.full(nc, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(first, self.local_comp, self.orig)
        H = self._Mhalo_coo()
        if H.nnz:
            pairs = np.stack([self.local_comp[H.row], self._halo_owner[H.col],
                              halo_comp[H.col]], axis=1)
            pairs = np.unique(pairs, axis=0)
        else:
            pairs = np.zeros((0, 3), np.int64)
        return first, pairs

    def set_components(self, mapping: np.ndarray, n_comp: int) -> np.ndarray:
        """Global component of every row. Returns partial sums per component (2, n_comp):
        ``v^2`` (``v = d^{1/2}``, 1 for isolated rows: the null-space norms) and ``d``."""
        self.comp = np.asarray(mapping, dtype=np.int64)[self.local_comp]
        del self.local_comp
        self.n_comp = int(n_comp)
        self._v = np.where(self.sqrt_d > 0, self.sqrt_d, 1.0)
        return np.stack([np.bincount(self.comp, weights=self._v**2, minlength=self.n_comp),
                         np.bincount(self.comp, weights=self.sqrt_d**2,
                                     minlength=self.n_comp)])

    def set_null_space(self, norms: np.ndarray) -> None:
        """Null space of L on own rows: ``y = v / ||v_c||`` on component c."""
        self.ynull = self._v / np.asarray(norms)[self.comp]
        del self._v

    # --------------------------------------------------------------- eigensolver primitives
    def random_block(self, name: str, b: int, seed: int) -> None:
        self.basis[name] = (2.0 * hash_uniform(self.orig, b, seed) - 1.0).astype(self.dtype)

    def null_coeffs(self, name: str) -> np.ndarray:
        """``Y^T X`` partial (n_comp, b): coefficients of the null space in ``X``."""
        X = self.basis[name]
        if self.n_comp == 1:
            return (self.ynull @ X)[None, :].astype(np.float64)
        Yi = sp.csr_matrix((self.ynull, (self.comp, np.arange(self.n))),
                           shape=(self.n_comp, self.n))
        return np.asarray(Yi @ X, dtype=np.float64)

    def null_subtract(self, name: str, C: np.ndarray) -> None:
        X = self.basis[name]
        C = np.asarray(C, dtype=X.dtype)
        for a, b in _chunks(self.n):
            X[a:b] -= self.ynull[a:b, None].astype(X.dtype) * C[self.comp[a:b]]

    def gram(self, a: str, b: str) -> np.ndarray:
        """``A^T B`` partial (float64; float32 blocks summed in float64 by row chunks)."""
        return self._tdot(self.basis[a], self.basis[b])

    def _tdot(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """``A^T B`` (float64) of two blocks of own rows; unless both are float64, summed in
        float64 by row chunks (a float32 block is never cast whole)."""
        if A.dtype == np.float64 and B.dtype == np.float64:
            return A.T @ B
        out = np.zeros((A.shape[1], B.shape[1]))
        for a, b in _chunks(self.n):
            out += A[a:b].T.astype(np.float64) @ B[a:b].astype(np.float64, copy=False)
        return out

    def transform(self, name: str, Q: np.ndarray, out: str | None = None) -> None:
        """``out = name @ Q`` (in place of ``name`` when ``out`` is None)."""
        X = self.basis[name]
        Q = np.asarray(Q, dtype=self.dtype)
        if out is None and Q.shape[0] == Q.shape[1] and X.flags.c_contiguous:
            for a, b in _chunks(self.n):  # by rows: no second copy of the block
                X[a:b] = X[a:b] @ Q
            return
        self.basis[out or name] = X @ Q

    def drop(self, *names: str) -> None:
        for nm in names:
            self.basis.pop(nm, None)

    def rename(self, src: str, dst: str) -> None:
        self.basis[dst] = self.basis.pop(src)

    def _product(self, X: np.ndarray, H: np.ndarray, wide_torch: bool = True) -> np.ndarray:
        """``M X`` on own rows, ``H`` the halo rows of ``X``; blocks wider than
        ``_SCIPY_MAX_COLS`` through torch unless ``wide_torch`` is False."""
        import torch

        if X.shape[1] <= _SCIPY_MAX_COLS or not wide_torch:
            Z = self._Mloc_sp @ X
            if H.shape[0]:
                Z += self._Mhalo_sp @ H
            return Z
        if self._Mloc is None:
            self._Mloc, self._Mhalo = _torch_csr(self._Mloc_sp), _torch_csr(self._Mhalo_sp)
        with torch.no_grad():
            Z = (self._Mloc @ torch.from_numpy(np.ascontiguousarray(X))).numpy()
            if H.shape[0]:
                Z += (self._Mhalo @ torch.from_numpy(np.array(H))).numpy()
        return Z

    def halo_cols_send(self, name: str, a: int, b: int, stage: str = "eigensolver") -> list:
        """:meth:`halo_send` of columns ``a:b`` of basis block ``name``."""
        X = self.basis[name]
        out = [None] * self.n_blocks
        for i, idx in self._send_idx.items():
            out[i] = np.ascontiguousarray(X[idx, a:b])
        return self._account(stage, out)

    def rr_recv(self, name: str, a: int, b: int, payloads: list) -> np.ndarray:
        """Partial ``X^T (M X[:, a:b])`` (float64, k x (b - a)) with the halo rows of those
        columns: one column block of a Rayleigh quotient, without keeping ``M X``."""
        X = self.basis[name]
        # scipy: a few such products per fit do not pay for torch's int64 copy of the graph
        # (and gives the graph's float64 products for a float32 X)
        Z = self._product(X[:, a:b], self._halo(payloads, X[:0, a:b]), wide_torch=False)
        return self._tdot(X, Z)

    def residual_cols_recv(self, name: str, a: int, b: int, mu, payloads: list) -> np.ndarray:
        """Partial ``||M x_j - mu_j x_j||^2`` for the columns ``a:b`` of ``name``."""
        X = self.basis[name]
        Z = self._product(X[:, a:b], self._halo(payloads, X[:0, a:b]), wide_torch=False)
        Z -= X[:, a:b] * np.asarray(mu, dtype=Z.dtype)[None, :]
        return np.einsum("ij,ij->j", Z, Z, dtype=np.float64)

    def product_recv(self, src: str, dst: str, coefs, payloads: list) -> None:
        """``dst = a1 * (M src) + a0 * src + ap * prev`` with the halo rows of ``src``.

        ``coefs``: (a1, a0, ap, prev name or None). ``(1, 0, 0, None)`` is ``M src``.
        """
        a1, a0, ap, prev = coefs
        X = self.basis[src]
        Z = self._product(X, self._halo(payloads, X))
        if a1 != 1.0:
            Z *= a1
        if a0 != 0.0:
            Z += a0 * X
        if prev is not None and ap != 0.0:
            Z += ap * self.basis[prev]
        self.basis[dst] = Z

    def axpby(self, dst: str, a: str, alpha: float, b: str, beta: float) -> None:
        """``dst = alpha * a + beta * b`` (local)."""
        self.basis[dst] = alpha * self.basis[a] + beta * self.basis[b]

    def residual_sq(self, x: str, mx: str, mu: np.ndarray) -> np.ndarray:
        """Partial ``||M x_j - mu_j x_j||^2`` per column."""
        R = self.basis[mx] - self.basis[x] * np.asarray(mu, dtype=self.dtype)[None, :]
        return np.einsum("ij,ij->j", R, R, dtype=np.float64)

    def col_absmax(self, name: str) -> np.ndarray:
        X = self.basis[name]
        if X.shape[0] == 0:
            return np.zeros(X.shape[1])
        return np.abs(X).max(axis=0).astype(np.float64)

    def col_pivot(self, name: str, top: np.ndarray, rtol: float):
        """Per column: smallest ``orig`` among rows within ``rtol`` of the global largest
        magnitude ``top``, and the sign there (canonical_sign's pivot, in input order)."""
        X = self.basis[name]
        b = X.shape[1]
        first = np.full(b, np.iinfo(np.int64).max, dtype=np.int64)
        sign = np.ones(b)
        if X.shape[0] == 0:
            return first, sign
        near = np.abs(X) >= (np.asarray(top) * (1.0 - rtol))[None, :]
        for j in np.flatnonzero(near.any(0)):
            rows = np.flatnonzero(near[:, j])
            r = rows[np.argmin(self.orig[rows])]
            first[j] = self.orig[r]
            sign[j] = 1.0 if X[r, j] >= 0 else -1.0
        return first, sign

    def scale_columns(self, name: str, s: np.ndarray) -> None:
        self.basis[name] *= np.asarray(s, dtype=self.dtype)[None, :]

    def col_sq(self, name: str) -> np.ndarray:
        """Partial squared norms of the columns of ``name`` (float64)."""
        X = self.basis[name]
        return np.einsum("ij,ij->j", X, X, dtype=np.float64)

    # ------------------------------------------- Lanczos behind a filter (block_eigen.py)
    def _null_part(self, x: np.ndarray) -> np.ndarray:
        """``Y^T x`` partial (n_comp,) of one vector."""
        if self.n_comp == 1:
            return np.array([float(self.ynull @ x)])
        return np.bincount(self.comp, weights=self.ynull * x, minlength=self.n_comp)

    def lanczos_init(self, V: str, n_cols: int) -> None:
        """A zero float32 Lanczos basis of ``n_cols`` columns, column-major (a column is one
        contiguous vector)."""
        self.basis[V] = np.zeros((self.n, int(n_cols)), dtype=np.float32, order="F")

    def _lanczos_subtract(self, x, V, j, sub):
        if sub is None:
            return
        sub = np.asarray(sub, dtype=np.float64)
        nY = self.n_comp
        x -= self.ynull * sub[:nY][self.comp]
        if j:
            x -= self.basis[V][:, :j] @ sub[nY:nY + j].astype(np.float32)

    def lanczos_coeffs(self, w: str, V: str, j: int, sub=None) -> np.ndarray:
        """One Gram-Schmidt pass of the one-column block ``w`` against the null space ``Y``
        and the first ``j`` basis columns.

        When ``sub`` is given, ``w -= Y sub[:n_comp] + V[:, :j] sub[n_comp:]`` first. Returns
        the partial ``[Y^T w, V[:, :j]^T w, w^T w]`` (float64, n_comp + j + 1) of the result.
        """
        x = self.basis[w].reshape(-1)
        self._lanczos_subtract(x, V, j, sub)
        cV = self.basis[V][:, :j].T @ x.astype(np.float32) if j else np.zeros(0)
        return np.concatenate([self._null_part(x), cV.astype(np.float64),
                               [float(x @ x)]])

    def lanczos_store(self, w: str, V: str, j: int, sub, scale: float,
                      next_input: str | None = None) -> None:
        """``V[:, j] = scale * (w - Y sub[:n_comp] - V[:, :j] sub[n_comp:])``; ``w`` dropped.

        ``next_input``: also keep the new column as that one-column block (the blocks'
        dtype: the filter's products run in the graph's precision, as the single
        process's), the input of the next filter application."""
        x = self.basis.pop(w).reshape(-1)
        self._lanczos_subtract(x, V, j, sub)
        self.basis[V][:, j] = x * scale
        if next_input is not None:
            self.basis[next_input] = self.basis[V][:, j:j + 1].astype(self.dtype)

    def filter_recv(self, coefs, finish, payloads: list):
        """One step of a three-term recurrence on ``lz_t0``, ``lz_t1``:
        ``lz_t0, lz_t1 = lz_t1, a1 M lz_t1 + a0 lz_t1 + ap lz_t0`` (``coefs = (a1, a0, ap)``;
        ``lz_t0`` may be absent when ``ap`` is 0), with the halo rows of ``lz_t1``.

        ``finish``: None, or ``(V, j)`` when this is the filter's last step: the result
        becomes ``lz_w`` and the first Gram-Schmidt pass of :meth:`lanczos_coeffs` against
        ``V[:, :j]`` is returned."""
        a1, a0, ap = coefs
        self.product_recv("lz_t1", "lz_t2", (a1, a0, ap, "lz_t0" if ap else None), payloads)
        self.basis["lz_t0"] = self.basis.pop("lz_t1")
        self.basis["lz_t1"] = self.basis.pop("lz_t2")
        if finish is None:
            return None
        self.basis.pop("lz_t0")
        self.basis["lz_w"] = self.basis.pop("lz_t1")
        V, j = finish
        return self.lanczos_coeffs("lz_w", V, j, None)

    def lanczos_restart(self, V: str, S: np.ndarray, k: int,
                        next_input: str | None = None) -> None:
        """Thick restart: ``V[:, :k] = V[:, :m] S`` (S: m x k), ``V[:, k] = V[:, m]``
        (also kept as the one-column block ``next_input`` when given)."""
        Vb = self.basis[V]
        S = np.asarray(S, dtype=np.float32)
        m = S.shape[0]
        last = Vb[:, m].copy()
        for a, b in _chunks(self.n):  # row chunks: no second basis-sized array
            Vb[a:b, :k] = Vb[a:b, :m] @ S
        Vb[:, k] = last
        Vb[:, k + 1:] = 0.0
        if next_input is not None:
            self.basis[next_input] = last[:, None].astype(self.dtype)

    def lanczos_vectors(self, V: str, S: np.ndarray, out: str) -> None:
        """``out = V[:, :m] S`` (the Ritz vectors); ``V`` dropped.

        Stored in float32, the basis' precision: the Rayleigh-Ritz step that follows takes
        its products in the graph's dtype and its sums in float64 by column and row blocks
        (:meth:`gram`, :meth:`rr_recv`, :meth:`transform`), so only the stored vectors are
        rounded. The float64 copy was the workers' memory peak (the basis and it side by
        side: 1,400 bytes per row at 100 patterns; benchmarks/README.md).
        """
        Vb = self.basis.pop(V)
        S = np.asarray(S, dtype=np.float32)
        m = S.shape[0]
        X = np.empty((self.n, S.shape[1]), dtype=np.float32)
        for a, b in _chunks(self.n):
            X[a:b] = Vb[a:b, :m] @ S
        self.basis[out] = X

    def sq_coeffs(self, w: str, v: str) -> np.ndarray:
        """Partial ``[Y^T w (n_comp x c); (v_j^T w_j)_j (1 x c)]`` of two c-column blocks
        (the three-term Lanczos of the spectrum count)."""
        W, Vv = self.basis[w], self.basis[v]
        a = np.einsum("ij,ij->j", Vv, W, dtype=np.float64)[None, :]
        return np.concatenate([self.null_coeffs(w), a])

    def sq_update(self, w: str, v: str, vprev: str, C, a, b) -> np.ndarray:
        """``w -= Y C + v diag(a) + vprev diag(b)``; partial squared column norms of ``w``."""
        self.null_subtract(w, C)
        W = self.basis[w]
        W -= self.basis[v] * np.asarray(a, dtype=W.dtype)[None, :]
        if vprev in self.basis:
            W -= self.basis[vprev] * np.asarray(b, dtype=W.dtype)[None, :]
        return np.einsum("ij,ij->j", W, W, dtype=np.float64)

    def sq_shift(self, w: str, v: str, vprev: str, beta) -> None:
        """``vprev = v``; ``v = w diag(1 / beta)``; ``w`` dropped."""
        self.basis[vprev] = self.basis.pop(v)
        W = self.basis.pop(w)
        W *= (1.0 / np.asarray(beta, dtype=np.float64)).astype(W.dtype)[None, :]
        self.basis[v] = W

    def between_components(self, name: str, Q: np.ndarray) -> None:
        """Basis block of the between-component patterns ``Y Q`` (``Y`` the null space
        columns, one per component; ``Q`` (n_comp, n_comp - 1))."""
        self.basis[name] = (self.ynull[:, None] * np.asarray(Q)[self.comp]).astype(self.dtype)

    # ----------------------------------------------------------------- features and K-means
    def project_features(self, name: str) -> np.ndarray:
        """``U^T F`` partial (b, d), float64, by row chunks."""
        return self._tdot(self.basis[name], self.F)

    def trivial_stats(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(``(d^{1/2})^T F`` partial (d,), column sums of F (d,), ``sum ||f||^2``)."""
        g = np.zeros(self.F.shape[1])
        cs = np.zeros(self.F.shape[1])
        e = 0.0
        for a, b in _chunks(self.n):
            blk = self.F[a:b].astype(np.float64)
            g += self.sqrt_d[a:b] @ blk
            cs += blk.sum(0)
            e += float(np.einsum("ij,ij->", blk, blk))
        return g, cs, e

    def make_embedding(self, name: str, G: np.ndarray) -> None:
        """Group embedding ``V = U G`` (float32); frees the eigensolver blocks and graph."""
        U = self.basis[name]
        V = U @ np.asarray(G, dtype=U.dtype)
        self.V = V.astype(np.float32)
        self.basis.clear()
        self._Mloc = self._Mhalo = self._Mloc_sp = self._Mhalo_sp = None

    def sample_embedding(self, fraction: float, seed: int):
        """(orig, V rows, weights) of the rows whose hash falls below ``fraction``."""
        keep = hash_uniform(self.orig, 1, seed)[:, 0] < fraction
        return (self.orig[keep], self.V[keep],
                None if self.weight is None else self.weight[keep])

    def lloyd(self, centers: np.ndarray):
        """One Lloyd step: assign own embedding rows to the nearest center.

        Returns
        -------
        (sums (k, m) float64, weights (k,), inertia, rows whose label changed)
        """
        C = np.asarray(centers, dtype=np.float32)
        cn = np.einsum("ij,ij->i", C, C)
        k = C.shape[0]
        labels = np.empty(self.n, dtype=np.int64)
        inertia = 0.0
        for a, b in _chunks(self.n):
            blk = self.V[a:b]
            d2 = cn[None, :] - 2.0 * (blk @ C.T)
            labels[a:b] = d2.argmin(1)
            best = d2[np.arange(b - a), labels[a:b]] + np.einsum("ij,ij->i", blk, blk)
            w = 1.0 if self.weight is None else self.weight[a:b]
            inertia += float((np.maximum(best, 0.0) * w).sum())
        w = np.ones(self.n) if self.weight is None else self.weight
        sums = np.zeros((k, C.shape[1]))
        np.add.at(sums, labels, self.V.astype(np.float64) * w[:, None])
        mass = np.bincount(labels, weights=w, minlength=k)
        prev = getattr(self, "km_labels", None)
        changed = self.n if prev is None else int((prev != labels).sum())
        self.km_labels = labels
        return sums, mass, inertia, changed

    def class_sums(self, n_classes: int):
        """Per class: weighted feature sums (C, d) float64 and mass (C,)."""
        w = np.ones(self.n) if self.weight is None else self.weight
        sums = np.zeros((n_classes, self.F.shape[1]))
        for a, b in _chunks(self.n):
            member = sp.csr_matrix((w[a:b], (self.km_labels[a:b], np.arange(b - a))),
                                   shape=(n_classes, b - a))
            sums += member @ self.F[a:b].astype(np.float64)
        return sums, np.bincount(self.km_labels, weights=w, minlength=n_classes)

    def relabel(self, mapping: np.ndarray) -> None:
        self.km_labels = np.asarray(mapping, dtype=np.int64)[self.km_labels]

    def hstack(self, dst: str, a: str, b: str) -> None:
        A, B = self.basis.pop(a), self.basis.pop(b)
        self.basis[dst] = np.concatenate([A, B.astype(A.dtype, copy=False)], axis=1)

    def assign(self, centers: np.ndarray) -> None:
        """Labels of own rows: cosine argmax to the class centroids (worker-local)."""
        C = np.asarray(centers, dtype=np.float32)
        self.labels = np.empty(self.n, dtype=np.int64)
        for a, b in _chunks(self.n):
            self.labels[a:b] = (self.F[a:b] @ C.T).argmax(axis=1)

    def results(self):
        """(orig, labels, K-means classes) of own rows, int64."""
        return self.orig, self.labels, self.km_labels
