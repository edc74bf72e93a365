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

Stages. :class:`RowBlock` reads and checks its shards and keeps its checkpoints; each stage's
per-row work is a base class of it, in a module of its own (:mod:`~logosp.grouping.block_base`
lists them): placement, kNN search, graph rows, Krylov kernels, embedding and Lloyd steps.
The caller names a step in code (``RowBlock.knn_send``, ``RowBlock.gram``), never by a string.
"""

from __future__ import annotations

import os
import resource

import numpy as np
import scipy.sparse as sp

from logosp.exceptions import CorruptFileError, InputError
from logosp.grouping._validation import check_features
from logosp.grouping.block_base import Basis, hash_uniform
from logosp.grouping.block_graph import GraphRows
from logosp.grouping.block_knn import KnnSearch
from logosp.grouping.block_krylov import KrylovKernels
from logosp.grouping.block_lloyd import EmbeddingKMeans
from logosp.grouping.block_placement import Placement

__all__ = ["PLACED", "RELOADED", "Basis", "RowBlock", "hash_uniform", "open_shard", "peak_rss_gib",
           "reset_peak_rss"]


def open_shard(data, name: str, *, header: bool = False):
    """A shard as an array: an ndarray as is, a local ``.npy`` path memory-mapped, an
    object-store URI (``s3://``, ``gs://``: :mod:`logosp.utils.fs`) read into memory; never
    unpickled.

    ``header``: only the shape and dtype are wanted. A URI's header is then the only part
    read, and the array returned is a stand-in of that shape and dtype holding no data (a
    read-only broadcast of one zero); other shards are returned as without it.

    Raises
    ------
    InputError
        No such file or object, or the object store cannot be reached (the cause named).
    CorruptFileError
        Not a readable ``.npy`` array (truncated, another format, an object array).
    """
    from logosp.utils.fs import as_path, is_uri

    if is_uri(data):
        return _remote_npy(as_path(data), name, header)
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


def _remote_npy(path, name: str, header: bool) -> np.ndarray:
    """:func:`open_shard` of an object-store ``.npy``: read through one seekable file of
    ``pyarrow.fs``, the header alone when ``header``."""
    from numpy.lib import format as npy

    try:
        fh = path.open("rb")
    except FileNotFoundError:
        raise InputError(f"{name}: no such object {str(path)!r}; check the shard list") from None
    try:
        with fh:
            if not header:
                return npy.read_array(fh, allow_pickle=False)
            version = npy.read_magic(fh)
            read = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
            shape, _, dtype = read(fh)
            if dtype.hasobject:
                raise ValueError("an object array, which is never unpickled")
            # a truncated object is found here, before any work (as a local file's
            # memory map finds it)
            want = fh.tell() + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            if fh.size() < want:
                raise ValueError(f"{fh.size()} bytes, its header says {want}")
            return np.broadcast_to(np.zeros((), dtype=dtype), shape)
    except (ValueError, EOFError) as exc:
        raise CorruptFileError(
            f"{name}: {str(path)!r} is not a readable .npy array ({exc}); rewrite the shard "
            "with np.save") from exc
    except OSError as exc:  # the store failed mid-read: its cause, in words
        from logosp.utils.fs import describe_error

        raise InputError(f"{name}: {path}: {describe_error(exc, path)}") from None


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


#: Attributes a checkpoint leaves out (:meth:`RowBlock.state`).
_TRANSIENT = frozenset({"_quant", "_ivf", "_Mloc", "_Mhalo", "_split", "_filter_tmp",
                        "_filter_pending", "_reread"})

#: A placed block's features and search-space rows: no checkpoint holds them (they would be
#: a second copy of every row in the object store); a restored block keeps its own if it
#: survived, else gets them again from the shards by route (:meth:`RowBlock.restore_rows`).
RELOADED = ("F", "Z")

#: What else a block's placement fixes: kept once, in the placement's checkpoint (with
#: where each row it loaded went, for :meth:`RowBlock.reread_send`).
PLACED = ("orig", "weight", "_reread_plan")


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


class RowBlock(Placement, KnnSearch, GraphRows, KrylovKernels, EmbeddingKMeans):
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
        self.basis: dict[Basis, np.ndarray] = {}
        self.sent_bytes: dict[str, int] = {}
        self.read_bytes: dict[str, int] = {}  # shard rows read (checked float32), per stage
        self._reread_plan: dict[int, np.ndarray] = {}  # loaded shard's offset -> rows' blocks
        self._reread = None  # reread_open .. the last reread_send: the shards and a cursor
        self.threads = 1     # threads of the block products (one per Ray actor's CPU)
        self.ritz_dtype = np.dtype(np.float32)  # the Lanczos Ritz vectors' storage
        self._in_product_order = False  # graph rows already in a locality order (of_graph)
        self._split = None   # the products' row ranges, made at the first product
        self._filter_tmp = None      # the filter recurrence's scratch vector
        self._filter_pending = None  # a filter step's own rows, done before its halo came

    @classmethod
    def of_graph(cls, M, ynull: np.ndarray, comp: np.ndarray, n_comp: int, *,
                 orig: np.ndarray | None = None, threads: int = 1) -> RowBlock:
        """The one block of a whole graph, as the graph stage of
        :func:`~logosp.grouping.block_gft.fit_blocks` leaves it, for the eigensolvers of
        :mod:`~logosp.grouping.block_eigen` in one process (the single-process
        ``solver="chebyshev"`` is their one-block case).

        Parameters
        ----------
        M : scipy.sparse.csr_matrix of shape (N, N)
            ``D^{-1/2} A D^{-1/2}``, in the order its products should run in (e.g.
            renumbered for locality: the block does not reorder it again). Its dtype is the
            block's (products and the filter's recurrence); the Ritz vectors are stored in
            it too (float64 results, as the single process's).
        ynull : ndarray of shape (N,), float64
            Each node's entry of its component's null-space vector.
        comp : ndarray of shape (N,), int
            Each node's connected component, ``0..n_comp - 1``.
        n_comp : int
        orig : ndarray of shape (N,), int64, optional
            Each row's node number (``arange(N)`` by default; a renumbered graph's order):
            the random start vectors and the sign convention are functions of it, so the
            results are the same in any order.
        threads : int, default=1
            Threads of the block products (row ranges of ``M``).
        """
        if not sp.issparse(M) or M.shape[0] != M.shape[1]:
            raise InputError(f"M: expected a square sparse matrix, got "
                             f"{type(M).__name__} of shape {getattr(M, 'shape', None)}")
        M = M if M.format == "csr" else M.tocsr()
        N = M.shape[0]
        for name, a in (("ynull", ynull), ("comp", comp)) + ((("orig", orig),) if orig
                                                             is not None else ()):
            if np.shape(a) != (N,):
                raise InputError(f"{name}: expected shape ({N},) for a graph of {N} rows, "
                                 f"got {np.shape(a)}")
        block = cls(0, 1, dtype=M.dtype.name)
        block.F = np.empty((N, 0), dtype=np.float32)  # no features: only the graph's rows
        block.orig = np.arange(N, dtype=np.int64) if orig is None else np.asarray(
            orig, dtype=np.int64)
        block.offsets = np.array([0, N], dtype=np.int64)
        block.off = 0
        block.halo = np.zeros(0, dtype=np.int64)
        block._halo_owner = np.zeros(0, dtype=np.int64)
        block._send_idx = {}
        block._Mloc_sp = M
        block._Mhalo_sp = sp.csr_matrix((N, 0), dtype=M.dtype)
        block._Mloc = block._Mhalo = None
        block._in_product_order = True
        block.ynull = np.asarray(ynull, dtype=np.float64)
        block.comp = np.asarray(comp, dtype=np.int64)
        block.n_comp = int(n_comp)
        block.threads = int(threads)
        block.ritz_dtype = M.dtype
        return block

    def stats(self) -> dict:
        """Peak RSS of this process (GiB, since :func:`reset_peak_rss`), pid, rows held,
        bytes sent per stage, bytes of shard rows read per stage."""
        return {"block": self.index, "pid": os.getpid(), "rows": self.n,
                "peak_rss_gib": peak_rss_gib(), "sent_bytes": dict(self.sent_bytes),
                "read_bytes": dict(self.read_bytes)}

    def ping(self) -> int:
        return os.getpid()

    def state(self, exclude: tuple = ()) -> dict:
        """This block's attributes as a checkpoint (without those named in ``exclude``,
        unless None: a state says which arrays the block had let go of), for
        :meth:`from_state`: taken between stages, when no exchange is half done.

        The faiss indexes, torch copies of the graph and the products' row ranges (views
        and a thread pool) are left out (``None``): they are not picklable, and no stage
        after a checkpoint needs them (the indexes serve the kNN search and recall check
        only; torch's CSR copies and the row ranges are remade on first use).
        """
        return {k: (None if k in _TRANSIENT else v) for k, v in self.__dict__.items()
                if k not in exclude or v is None}

    @classmethod
    def from_state(cls, *states: dict) -> RowBlock:
        """A block from :meth:`state` dicts (later ones update earlier ones); arrays are
        copied when read-only (as read from an object store: later stages write in place)."""
        block = cls.__new__(cls)
        for st in states:
            block.__dict__.update({k: _writable(v) for k, v in st.items()})
        return block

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
            arr = _to_numpy_block(open_shard(data, name, header=True), name)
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
            F = self._checked_shard(open_shard(data, name), name)
            w = None if weight is None else np.asarray(weight, dtype=np.float64)
            self._parts.append({"F": F, "orig": np.arange(offset, offset + F.shape[0],
                                                          dtype=np.int64), "w": w})
            nbytes += F.nbytes
        self._count_read("load", nbytes)
        return sum(p["F"].shape[0] for p in self._parts), nbytes

    def _count_read(self, stage: str, nbytes: int) -> None:
        self.read_bytes[stage] = self.read_bytes.get(stage, 0) + int(nbytes)

    def _checked_shard(self, arr, name: str) -> np.ndarray:
        """A shard's rows checked and normalised (float32, C-contiguous): the one reading of
        :meth:`load` and of the re-read (:meth:`reread_send`), so a block's rows read again
        are the placed ones bit for bit."""
        return check_features(arr, name=name, dtype=np.float32, n_features=self._d,
                              owner="shards[0]")

    def restore_rows(self, own: tuple | None = None) -> bool:
        """The :data:`RELOADED` arrays of a block made by :meth:`from_state` (whose
        checkpoints keep ``orig`` but not the rows): the block's own from before the loss
        (``own``, a surviving worker's: placement fixed them and no stage writes them), or
        none. A block without them gets them when a stage that reads them begins: each
        shard read again by the block that loaded it, the rows routed to the blocks that
        need them (:meth:`reread_open` with ``need``), so one lost worker costs one reading
        of its rows spread over every worker instead of one worker reading every shard; the
        search rows are then made again (:meth:`search_rows_again`).

        Parameters
        ----------
        own : (F, Z) or None
            The block's own features (its ``orig`` the checkpoint's) and search rows (None
            once the graph is built).

        Returns
        -------
        bool
            Whether the block has its features.
        """
        F, Z = own if own is not None else (None, None)
        self.F = F
        if "Z" not in self.__dict__:  # left out of the checkpoint
            self.Z = Z
        return F is not None

    def search_rows_again(self) -> None:
        """The search-space rows projected again from the features (a block restored for a
        resumed kNN search, once :meth:`reread_recv` gave it its rows)."""
        if self.Z is None:
            self.Z = self._search_rows()

    def drop_features(self) -> None:
        """Let go of the placed features: no step of the graph or the eigensolver reads
        them (they are read again from the shards after it, :meth:`reread_send`)."""
        self.F = None

    def needs_features(self) -> bool:
        """Whether this block has let go of its features (:meth:`drop_features`)."""
        return self.F is None

    def reread_open(self, sources: list, need=None, stage: str = "reread") -> int:
        """Begin the re-read of the features by route (:meth:`reread_send`): the shards this
        block loaded (``sources``: ``(shard_number, row_offset, data)`` as :meth:`load`
        took them) that hold rows of the blocks in ``need`` (default: every block; after
        a lost worker, those without their features), and this block's features allocated
        again if it is one of them; the bytes read and sent counted as ``stage``'s
        (``"restore"`` for a restored block's). Returns the rows to go through."""
        need = np.arange(self.n_blocks) if need is None else np.asarray(need, dtype=np.int64)
        plan = []
        for shard, offset, data in sources:
            dest = self._reread_plan.get(int(offset))
            if dest is None:  # cannot happen for the fit's own sources: a bug
                raise RuntimeError(f"reread_open: block {self.index} did not load "
                                   f"shards[{shard}] (offset {offset})")
            if self.reread_wants(offset, need):
                plan.append((int(shard), int(offset), data, dest))
        mine = bool(np.isin(self.index, need))
        if mine:
            self.F = np.empty((self.n, self._d), dtype=np.float32)
        self._reread = {"plan": plan, "need": need, "mine": mine, "stage": str(stage),
                        "cur": None, "got": 0, "last": False}
        return int(sum(p[3].size for p in plan))

    def reread_wants(self, offset: int, need=None) -> bool:
        """Whether the shard this block loaded at row ``offset`` holds rows of the blocks in
        ``need`` (default: every block; the re-read reads it), or was not loaded here
        (:meth:`reread_open` raises)."""
        dest = self._reread_plan.get(int(offset))
        return dest is None or need is None or bool(np.isin(dest, need).any())

    def reread_send(self, part) -> list:
        """Run ``part = (r, n_parts)`` of the re-read: the r-th of ``n_parts`` contiguous
        ranges of the rows this block loaded, shard after shard, read again (each shard
        once, checked as :meth:`load` checked it: the placed rows bit for bit) and sent to
        the block placement gave each row (``_reread_plan``; its own rows written into
        place here). Payloads as :meth:`place_send`'s: lists of ``{"F", "orig"}`` pieces.

        Only the rows of the blocks that need them (``reread_open``'s ``need``) are sent.
        The data then cross the network once, as in the placement, instead of once per
        block."""
        r, n_parts = int(part[0]), int(part[1])
        st = self._reread
        total = sum(p[3].size for p in st["plan"])
        a, b = total * r // n_parts, total * (r + 1) // n_parts
        out: list = [[] for _ in range(self.n_blocks)]
        start = 0
        for shard, offset, data, dest in st["plan"]:
            m0 = dest.size
            lo, hi = max(a - start, 0), min(b - start, m0)
            start += m0
            if lo >= hi:
                if start >= b:
                    break
                continue
            rows = self._reread_shard(shard, data, m0)
            d = dest[lo:hi]
            for j in np.intersect1d(d, st["need"]):
                m = np.flatnonzero(d == j) + lo
                piece = {"F": rows[m], "orig": offset + m.astype(np.int64)}
                if j == self.index:
                    self._reread_place(piece)
                else:
                    out[int(j)].append(piece)
        st["last"] = r == n_parts - 1
        if st["last"]:
            st["cur"] = None  # the shards are done with
        return self._account(st["stage"], [(o or None) for o in out])

    def _reread_shard(self, shard: int, data, n_rows: int) -> np.ndarray:
        """A loaded shard's rows read again, once for the runs that need it: its shape
        checked against :meth:`load`'s reading, its rows checked as :meth:`load` checked
        them (the placed rows bit for bit), the bytes counted as the re-read's stage's."""
        st = self._reread
        if st["cur"] is not None and st["cur"][0] == shard:
            return st["cur"][1]
        st["cur"] = None  # the previous shard's rows freed before these are read
        name = f"shards[{shard}]"
        arr = open_shard(data, name)
        if np.shape(arr) != (n_rows, self._d):
            raise CorruptFileError(
                f"{name}: has shape {np.shape(arr)} now, ({n_rows}, {self._d}) when the fit "
                "read it; a shard must not change while it is being grouped: fit again")
        rows = self._checked_shard(arr, name)
        self._count_read(st["stage"], rows.nbytes)
        st["cur"] = (shard, rows)
        return rows

    def _reread_place(self, piece: dict) -> None:
        pos = np.searchsorted(self.orig, piece["orig"])
        self.F[pos] = piece["F"]
        self._reread["got"] += pos.size

    def reread_recv(self, payloads: list) -> int:
        """Write the re-read pieces addressed to this block into place; returns the rows
        placed so far (all of the block's rows after the last run)."""
        for p in payloads:
            for q in (p or ()):
                self._reread_place(q)
        got = int(self._reread["got"])
        if self._reread["last"]:
            mine, self._reread = self._reread["mine"], None
            if mine and got != self.n:  # cannot happen: a bug
                raise RuntimeError(f"reread: block {self.index} got {got} rows, expected "
                                   f"{self.n}")
        return got
