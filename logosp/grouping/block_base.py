"""What every per-stage part of a row block shares: row numbers, the counter-based random
numbers, the eigensolvers' basis names and the block's bookkeeping.

The per-block code of the sparse GFT grouper is one class per stage, each a base of
:class:`~logosp.grouping.row_block.RowBlock` and each reached by name in code (a method such
as ``RowBlock.gram`` handed to an :class:`~logosp.grouping.block_eigen.Executor`):

- :class:`~logosp.grouping.block_placement.Placement`: search projection, quantizer cells,
  rows moved to their owners;
- :class:`~logosp.grouping.block_knn.KnnSearch`: the kNN index part and queries;
- :class:`~logosp.grouping.block_graph.GraphRows`: affinity rows, halos, normalisation,
  connected components, null space;
- :class:`~logosp.grouping.block_krylov.KrylovKernels`: the eigensolvers' products,
  reductions and basis updates;
- :class:`~logosp.grouping.block_lloyd.EmbeddingKMeans`: frequency features, embedding,
  Lloyd steps and labels.
"""

from __future__ import annotations

import enum

import numpy as np

__all__ = ["Basis", "BlockBase", "hash_uniform"]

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


def chunks(n: int, step: int = 65536):
    """``(start, stop)`` of the row runs of at most ``step`` rows that cover ``0..n``."""
    for s in range(0, n, step):
        yield s, min(s + step, n)


class Basis(enum.StrEnum):
    """The eigensolvers' basis blocks, keys of :attr:`RowBlock.basis` (S_block x columns).

    The subspace iteration's block and its product (``X``, ``MX``) and Chebyshev vectors
    (``Y0``-``Y2``); the filtered Lanczos's basis (``LZ_V``), its filter's recurrence
    (``LZ_T0``-``LZ_T2``, ``LZ_T1`` the filter's input) and new direction (``LZ_W``); the
    spectrum count's three-term Lanczos (``SQ_V``, ``SQ_VP``, ``SQ_W``); the eigenvectors
    (``U``) and between-component patterns (``C``); a warm start's block (``INIT``, the
    caller's approximate eigenvectors on own rows) and the filtered Lanczos's start vector
    made from it (``LZ_V0``).
    """

    X = "X"
    MX = "MX"
    Y0 = "Y0"
    Y1 = "Y1"
    Y2 = "Y2"
    LZ_V = "lz_V"
    LZ_T0 = "lz_t0"
    LZ_T1 = "lz_t1"
    LZ_T2 = "lz_t2"
    LZ_W = "lz_w"
    SQ_V = "sq_v"
    SQ_VP = "sq_vp"
    SQ_W = "sq_w"
    U = "U"
    C = "C"
    INIT = "init"
    LZ_V0 = "lz_v0"


class BlockBase:
    """A row block's identity and bookkeeping, used by every stage.

    Attributes
    ----------
    index, n_blocks : int
        This block's number and the number of blocks.
    dtype : numpy.dtype
        Precision of the affinity and the eigensolver basis.
    F : ndarray of shape (n, d), float32, or None
        Own rows (unit features), in ``orig`` order, after placement.
    orig : ndarray of shape (n,), int64
        Their input row numbers.
    offsets : ndarray of shape (n_blocks + 1,), int64
        Placed-id ranges of every block.
    basis : dict of Basis to ndarray
        The eigensolvers' blocks of own rows.
    sent_bytes : dict of str to int
        Bytes of payloads sent to other blocks, per stage.
    """

    @property
    def n(self) -> int:
        """Own rows: those of ``orig``, which placement sets with ``F`` (the features may be
        let go of for a stage, :meth:`~logosp.grouping.row_block.RowBlock.drop_features`)."""
        if self.orig is not None:
            return int(self.orig.size)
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

    def _owner(self, gids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.offsets, gids, side="right") - 1

    def _halo(self, payloads, like):
        got = [p for p in payloads if p is not None]
        if not got:
            return np.zeros((0,) + like.shape[1:], dtype=like.dtype)
        return np.concatenate(got)

    def _tdot(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """``A^T B`` (float64) of two blocks of own rows; unless both are float64, summed in
        float64 by row chunks (a float32 block is never cast whole)."""
        if A.dtype == np.float64 and B.dtype == np.float64:
            return A.T @ B
        out = np.zeros((A.shape[1], B.shape[1]))
        for a, b in chunks(self.n):
            out += A[a:b].T.astype(np.float64) @ B[a:b].astype(np.float64, copy=False)
        return out
