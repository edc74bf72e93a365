"""Eigensolvers whose basis lives in row blocks, and the executor they run on.

Two methods, both for the largest eigenvalues of ``M = D^{-1/2} A D^{-1/2}`` off its null
space:

- :func:`filtered_lanczos_eigenpairs` (the default of the distributed grouper, and on one
  block ``GFTGrouper(solver="chebyshev")``'s): Chebyshev-filtered thick-restart Lanczos,
  its float32 Lanczos basis split over the blocks (the filter's products in the blocks'
  dtype); each step is one filter application (``m`` halo exchanges of one vector) and
  one or two Gram-Schmidt reductions, all between the blocks (a :data:`BlockProgram`: one
  call per block for a whole restart cycle); the caller holds only the projected matrix
  and the restarts' small rotations.
- :func:`chebyshev_eigenpairs`: Chebyshev-filtered subspace iteration on a block of
  ``b ~ 1.1 n`` columns, described below; every product moves all ``b`` columns' halo rows,
  which is why it lost to the Lanczos method (benchmarks/README.md). Kept as the fallback.

The basis ``X`` (S x b) of the solver is split by rows over :class:`~logosp.grouping.
row_block.RowBlock` objects; the solver itself (the caller's side) only ever holds b x b
matrices: Gram matrices ``X^T X`` and Rayleigh quotients ``X^T M X`` summed over blocks, the
Ritz values and the rotation that the blocks then apply locally. A block product ``M X`` moves
only the halo rows of ``X`` between blocks.

Method: Chebyshev-filtered subspace iteration (Zhou & Saad, 2007) for the largest eigenvalues
of the normalised adjacency ``M = D^{-1/2} A D^{-1/2}`` restricted to the orthogonal complement
of its null space ``Y`` (one ``d^{1/2}`` vector per connected component), i.e. the lowest
nontrivial frequencies ``lambda = 1 - mu`` of ``L = I - M``. Each outer iteration applies a
Chebyshev polynomial of ``M`` that damps ``[-1, cut]`` (``cut`` the smallest Ritz value of the
block, so the unwanted end of the spectrum) and grows everything above it, then projects out
``Y``, orthonormalises twice by SVQB (eigendecomposition of the b x b Gram matrix) and does a
Rayleigh-Ritz step. The degree is chosen per iteration so the polynomial grows the top of the
spectrum by at most ``1e6`` over the cut (larger growth makes the filtered block too
ill-conditioned for a Gram-based orthonormalisation in float64). Convergence: residual
``||M x - mu x|| <= tol`` for the wanted pairs (``||M|| <= 1``).

Per outer iteration of degree m the blocks exchange, each way, their halo rows of X m times
(the Chebyshev recurrence) plus once for the Rayleigh-Ritz product; the caller receives five
b x b (or n_components x b) reductions per block.

The blocks run the steps they are given by an :class:`Executor` (the steps named in code:
``RowBlock`` methods), or whole loops as :data:`BlockProgram` generators that exchange
payloads among the blocks themselves: :class:`LocalExecutor` in this process (no cluster;
the programs advanced in lockstep); :class:`logosp.distributed.gft.RayExecutor` over Ray
actors (each actor runs its block's program, its exchanges sent actor to actor).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple, Protocol

import numpy as np

from logosp.exceptions import ConvergenceWarning
from logosp.grouping.row_block import Basis, RowBlock

__all__ = ["BlockProgram", "BlockStep", "Executor", "Halo", "LocalExecutor",
           "block_canonical_sign", "block_spectrum_top_count", "chebyshev_eigenpairs",
           "filter_recurrence", "filtered_lanczos_eigenpairs", "keep_restarting",
           "orthonormalize"]


#: A step of the per-block code: a :class:`~logosp.grouping.row_block.RowBlock` method, called
#: as ``step(block, *args)`` (named in code, e.g. ``RowBlock.gram``; never by a string).
BlockStep = Callable[..., Any]

#: A per-block program: a generator function called as ``program(block, n_blocks, *args)``
#: on every block at once (:meth:`Executor.run`), for a loop whose reductions and halo
#: exchanges go between the blocks without the caller (one call per block for a whole
#: Lanczos cycle instead of two or three per step). Each ``payloads = yield out`` is an
#: exchange: ``out`` holds one payload per block (in block order, this block's own
#: included), ``payloads`` the ones the blocks addressed to this block (in block order).
#: Every block must make the same exchanges: its branches may depend only on reduced
#: (summed in block order, so equal on every block) values.
BlockProgram = Callable[..., Any]


class Halo(NamedTuple):
    """A sparse exchange a :data:`BlockProgram` may yield instead of a plain payload list:
    ``out`` as a plain exchange's, None where this block sends nothing; ``sources`` the
    other blocks that send this one a payload (every other block's entry for it is None).
    The program receives the payload list as for a plain exchange (None from non-sources);
    an executor sends only the payloads that are not None (a halo exchange on many blocks
    touches a few neighbours each).

    ``meanwhile``: None, or work of this block's that needs none of the payloads (called
    with no argument once this block's payloads are sent, before it waits for its own), so
    that the messages travel while the block computes."""

    out: list
    sources: tuple
    meanwhile: Callable[[], Any] | None = None


class Executor(Protocol):
    """Runs the steps of the per-block code on every row block, wherever the blocks live.

    ``wait=False``: the caller does not need the results (an executor may then return
    before the blocks have run the step, as long as every block runs its steps in the order
    they were asked for; errors surface at the next waiting call).
    """

    @property
    def n_blocks(self) -> int:
        """Number of blocks."""

    def call(self, step: BlockStep, *args, wait: bool = True) -> list:
        """``step(block, *args)`` on every block; the results in block order."""

    def call_each(self, step: BlockStep, args_list) -> list:
        """``step(block_i, *args_list[i])`` on every block ``i``."""

    def route(self, send: BlockStep, send_args: tuple, recv: BlockStep, recv_args: tuple,
              send_each=None, wait: bool = True) -> list:
        """An exchange: ``send(block_i, *send_args, *send_each[i])`` returns one payload per
        block; block ``j`` then runs ``recv(block_j, *recv_args, [payload of block i for j,
        for every i])``; the ``recv`` results in block order."""

    def run(self, program: BlockProgram, *args, exchanges: int = 1) -> list:
        """``program(block_i, n_blocks, *args)`` on every block ``i`` at once, its
        exchanges (``yield``) answered by the other blocks' (see :data:`BlockProgram`); the
        programs' return values in block order. ``exchanges``: about how many exchanges the
        program makes (an executor that times its waits allows for that many)."""


class LocalExecutor:
    """The :class:`Executor` of a list of row blocks in this process (no cluster)."""

    def __init__(self, blocks):
        self.blocks = list(blocks)

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    def call(self, step: BlockStep, *args, wait: bool = True) -> list:
        return [step(b, *args) for b in self.blocks]

    def call_each(self, step: BlockStep, args_list) -> list:
        return [step(b, *a) for b, a in zip(self.blocks, args_list)]

    def route(self, send: BlockStep, send_args: tuple, recv: BlockStep, recv_args: tuple,
              send_each=None, wait: bool = True) -> list:
        W = self.n_blocks
        out = [send(b, *send_args, *(send_each[i] if send_each else ()))
               for i, b in enumerate(self.blocks)]
        return [recv(b, *recv_args, [out[i][j] for i in range(W)])
                for j, b in enumerate(self.blocks)]

    def run(self, program: BlockProgram, *args, exchanges: int = 1) -> list:
        W = self.n_blocks
        gens = [program(b, W, *args) for b in self.blocks]
        state = [_advance(g, None) for g in gens]
        while True:
            ended = [done for done, _ in state]
            if all(ended):
                return [value for _, value in state]
            if any(ended):
                raise RuntimeError(f"{program.__qualname__}: blocks "
                                   f"{[i for i, e in enumerate(ended) if e]} ended while the "
                                   "others wait in an exchange (a program must take the same "
                                   "branches on every block)")
            out = [value for _, value in state]
            for j, (_, value) in enumerate(state):
                if isinstance(value, Halo):
                    if value.meanwhile is not None:
                        value.meanwhile()
                    extra = [i for i in range(W) if i != j and i not in value.sources
                             and _payload(out[i], j) is not None]
                    if extra:
                        raise RuntimeError(f"{program.__qualname__}: blocks {extra} sent block "
                                           f"{j} a payload it does not expect (its sources: "
                                           f"{list(value.sources)})")
            state = [_advance(g, [_payload(out[i], j) for i in range(W)])
                     for j, g in enumerate(gens)]


def _payload(out, j: int):
    """Block ``j``'s payload of one block's exchange (a plain list or a :class:`Halo`)."""
    return (out.out if isinstance(out, Halo) else out)[j]


def _advance(gen, value):
    """``(ended, value)``: the program's next exchange (its payloads), or its result."""
    try:
        return False, gen.send(value)
    except StopIteration as stop:
        return True, stop.value


def _sum(parts):
    """The sum of the blocks' partial results (in block order: the same rounding with the
    same blocking)."""
    out = parts[0]
    for p in parts[1:]:
        out = out + p
    return out


def _project_null(ex: Executor, name: Basis) -> None:
    C = _sum(ex.call(RowBlock.null_coeffs, name))
    ex.call(RowBlock.null_subtract, name, C)


def orthonormalize(ex: Executor, name: Basis, passes: int = 2) -> np.ndarray:
    """Orthonormalise the columns of basis block ``name`` by SVQB (``passes`` times).

    Returns the singular values' squares of the last pass (its Gram eigenvalues), ascending.
    """
    s = None
    for _ in range(passes):
        G = _sum(ex.call(RowBlock.gram, name, name))
        G = 0.5 * (G + G.T)
        dn = np.sqrt(np.maximum(np.diag(G), 0.0))
        dn[dn == 0] = 1.0
        s, V = np.linalg.eigh(G / np.outer(dn, dn))
        s = np.maximum(s, s.max() * np.finfo(np.float64).eps * 10)
        ex.call(RowBlock.transform, name, (V / np.sqrt(s)[None, :]) / dn[:, None])
    return s


def _halo_product(ex: Executor, src: Basis, dst: Basis, coefs=(1.0, 0.0, 0.0, None)) -> None:
    ex.route(RowBlock.halo_send, (src,), RowBlock.product_recv, (src, dst, coefs))


def _rayleigh_ritz(ex: Executor, x: Basis, mx: Basis):
    _halo_product(ex, x, mx)
    H = _sum(ex.call(RowBlock.gram, x, mx))
    H = 0.5 * (H + H.T)
    w, Q = np.linalg.eigh(H)
    order = np.argsort(-w, kind="stable")
    Q = Q[:, order]
    ex.call(RowBlock.transform, x, Q)
    ex.call(RowBlock.transform, mx, Q)
    return w[order]


#: Columns per halo exchange of the filtered Lanczos's Rayleigh-Ritz step: its products run
#: a column block at a time, so ``M X`` (and its halo) never exists for all of ``X``.
_RR_COLS = 32


def _column_rayleigh_ritz(ex: Executor, x: Basis, cols: int = _RR_COLS) -> np.ndarray:
    """Float64 Rayleigh-Ritz of ``M`` on the span of basis block ``x`` (rotated in place;
    returns the Ritz values, descending). The generalised problem ``H q = mu G q`` with the
    Gram matrix ``G`` takes care of the float32 Lanczos vectors' slight non-orthogonality, as
    the single process's :func:`~logosp.grouping.eigensolvers._rayleigh_ritz`."""
    from scipy.linalg import eigh as generalized_eigh

    G = _sum(ex.call(RowBlock.gram, x, x))
    k = G.shape[0]
    H = np.zeros((k, k))
    for a in range(0, k, cols):
        b = min(a + cols, k)
        H[:, a:b] = _sum(ex.route(RowBlock.halo_cols_send, (x, a, b), RowBlock.rr_recv,
                                  (x, a, b)))
    mu, Q = generalized_eigh(0.5 * (H + H.T), 0.5 * (G + G.T))
    order = np.argsort(-mu, kind="stable")
    ex.call(RowBlock.transform, x, Q[:, order])
    return mu[order]


def _column_residuals(ex: Executor, x: Basis, mu: np.ndarray, cols: int = _RR_COLS) -> np.ndarray:
    """``||M x_j - mu_j x_j||`` for every column of basis block ``x`` (column blocks)."""
    out = np.zeros(mu.size)
    for a in range(0, mu.size, cols):
        b = min(a + cols, mu.size)
        out[a:b] = _sum(ex.route(RowBlock.halo_cols_send, (x, a, b), RowBlock.residual_cols_recv,
                                 (x, a, b, mu[a:b])))
    return np.sqrt(np.maximum(out, 0.0))


def _degree(t: float, max_degree: int) -> int:
    if t <= 1.0 + 1e-12:
        return max_degree
    return int(np.clip(math.floor(math.acosh(1e6) / math.acosh(t)), 2, max_degree))


def chebyshev_eigenpairs(ex: Executor, n: int, *, n_avail: int, tol: float = 1e-6,
                         max_iter: int | None = None, seed: int = 0, block: int | None = None,
                         degree: int | None = None, max_degree: int = 20, out: Basis = Basis.U,
                         callback=None):
    """The ``n`` largest eigenpairs of ``M`` orthogonal to its null space (blocks' ``ynull``).

    Parameters
    ----------
    ex : executor
        Over blocks that hold their normalised adjacency rows and null space
        (:meth:`RowBlock.normalize_recv`, :meth:`RowBlock.set_null_space`).
    n : int
        Pairs wanted.
    n_avail : int
        Dimension of the complement of the null space (graph rows - components).
    tol : float, default=1e-6
        Residual norm ``||M x - mu x||`` each wanted pair must reach.
    max_iter : int, optional
        Outer iterations (default 100). Short of ``tol`` after them: ConvergenceWarning.
    seed : int, default=0
        Start block (a function of each row's input number, see ``hash_uniform``).
    block : int, optional
        Block width b (default ``n + max(8, n // 5)``, at most ``n_avail``).
    degree : int, optional
        Fixed Chebyshev degree (default: chosen per iteration, at most ``max_degree``).
    out : Basis, default=Basis.U
        Name of the blocks' result (S x n, canonical signs).
    callback : callable, optional
        ``callback(iteration, residuals)`` after each outer iteration.

    Returns
    -------
    mu : ndarray of shape (n,), float64
        Eigenvalues of ``M``, descending (``lambda = 1 - mu`` ascending).
    info : dict
        ``iterations``, ``products`` (block products), ``residuals`` (n,), ``block``,
        ``converged``.
    """
    max_iter = 100 if max_iter is None else int(max_iter)
    b = block or n + max(8, n // 5)
    b = int(min(max(b, n), n_avail))
    ex.call(RowBlock.random_block, Basis.X, b, int(seed))
    _project_null(ex, Basis.X)
    orthonormalize(ex, Basis.X)
    mu = _rayleigh_ritz(ex, Basis.X, Basis.MX)
    products = 1
    it = 0
    res = np.full(b, np.inf)
    while True:
        res = np.sqrt(np.maximum(_sum(ex.call(RowBlock.residual_sq, Basis.X, Basis.MX, mu)), 0.0))
        if callback is not None:
            callback(it, res[:n])
        if (res[:n] <= tol).all() or it >= max_iter or b >= n_avail:
            break
        it += 1
        lo, top, cut = -1.0, 1.0, float(mu[-1])
        e, c = (cut - lo) / 2.0, (cut + lo) / 2.0
        t = (top - c) / e
        m = degree or _degree(t, max_degree)
        # T_1 from the Rayleigh-Ritz product already at hand: (M X - c X) / (e t)
        rho_prev, rho = 1.0, t
        ex.call(RowBlock.axpby, Basis.Y1, Basis.MX, 1.0 / (e * t), Basis.X, -c / (e * t))
        ex.call(RowBlock.drop, Basis.MX)
        ex.call(RowBlock.rename, Basis.X, Basis.Y0)
        for _ in range(1, m):
            rho_next = 2.0 * t * rho - rho_prev
            a1 = 2.0 * rho / (e * rho_next)
            coefs = (a1, -c * a1, -rho_prev / rho_next, Basis.Y0)
            _halo_product(ex, Basis.Y1, Basis.Y2, coefs)
            ex.call(RowBlock.drop, Basis.Y0)
            ex.call(RowBlock.rename, Basis.Y1, Basis.Y0)
            ex.call(RowBlock.rename, Basis.Y2, Basis.Y1)
            rho_prev, rho = rho, rho_next
            products += 1
        ex.call(RowBlock.drop, Basis.Y0)
        ex.call(RowBlock.rename, Basis.Y1, Basis.X)
        _project_null(ex, Basis.X)
        orthonormalize(ex, Basis.X)
        mu = _rayleigh_ritz(ex, Basis.X, Basis.MX)
        products += 1
    converged = bool((res[:n] <= tol).all()) or b >= n_avail
    if not converged:
        warnings.warn(
            f"chebyshev: {int((res[:n] > tol).sum())} of {n} eigenpairs short of tol={tol:g} "
            f"after {it} iterations (largest residual {res[:n].max():.2e}); raise max_iter",
            ConvergenceWarning, stacklevel=3)
    sel = np.eye(b)[:, :n]
    ex.call(RowBlock.transform, Basis.X, sel, out)
    ex.call(RowBlock.drop, Basis.X, Basis.MX)
    block_canonical_sign(ex, out)
    return mu[:n].astype(np.float64), {"iterations": it, "products": products,
                                       "residuals": res[:n], "block": b,
                                       "converged": converged}


def block_canonical_sign(ex: Executor, name: Basis, rtol: float = 1e-6) -> np.ndarray:
    """:func:`~logosp.grouping.eigensolvers.canonical_sign` of a basis block split over
    blocks: each column flipped so its largest-magnitude entry (the first in input order
    among those within ``rtol``) is positive. Returns the signs applied."""
    top = np.max(np.stack(ex.call(RowBlock.col_absmax, name)), axis=0)
    piv = ex.call(RowBlock.col_pivot, name, top, rtol)
    first = np.stack([p[0] for p in piv])
    signs = np.stack([p[1] for p in piv])
    s = signs[np.argmin(first, axis=0), np.arange(first.shape[1])]
    ex.call(RowBlock.scale_columns, name, s)
    return s


def _spectrum_lanczos(block: RowBlock, n_blocks: int, steps: int, n_vectors: int, seed: int):
    """A :data:`BlockProgram`: the three-term Lanczos of :func:`block_spectrum_top_count`,
    ``n_vectors`` random start vectors (null space removed) side by side, at most ``steps``
    steps, one halo exchange and two reductions each. Returns ``(alpha, beta)``: lists of
    per-vector arrays (the same on every block); the basis blocks are dropped."""
    block.random_block(Basis.SQ_V, n_vectors, seed)
    C = yield from _allreduce(block, n_blocks, block.null_coeffs(Basis.SQ_V))
    block.null_subtract(Basis.SQ_V, C)
    norms = np.sqrt((yield from _allreduce(block, n_blocks, block.col_sq(Basis.SQ_V))))
    block.scale_columns(Basis.SQ_V, 1.0 / norms)
    sources = block.halo_sources()
    alpha, beta = [], []
    b = np.zeros(n_vectors)
    for j in range(steps):
        payloads = yield Halo(block.halo_send(Basis.SQ_V), sources)
        block.product_recv(Basis.SQ_V, Basis.SQ_W, (1.0, 0.0, 0.0, None), payloads)
        r = yield from _allreduce(block, n_blocks, block.sq_coeffs(Basis.SQ_W, Basis.SQ_V))
        a = r[-1]
        alpha.append(a)
        sq = yield from _allreduce(block, n_blocks, block.sq_update(
            Basis.SQ_W, Basis.SQ_V, Basis.SQ_VP, r[:-1], a, b))
        b = np.sqrt(np.maximum(sq, 0.0))
        if j == steps - 1 or b.min() < 1e-10:
            break
        beta.append(b)
        block.sq_shift(Basis.SQ_W, Basis.SQ_V, Basis.SQ_VP, b)
    block.drop(Basis.SQ_V, Basis.SQ_VP, Basis.SQ_W)
    return alpha, beta


def _quadrature_counts(recurrences, n_free: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`block_spectrum_top_count`'s levels and counts from the Lanczos recurrences
    of its start vectors.

    ``recurrences``: one ``(alpha, beta)`` per start vector, ``alpha`` the diagonal of its
    tridiagonal matrix (length s) and ``beta`` the off-diagonal (at least s - 1 entries)."""
    nodes, weights = [], []
    for alpha, beta in recurrences:
        s = len(alpha)
        off = np.asarray(beta[:s - 1], dtype=np.float64)
        T = np.diag(np.asarray(alpha, dtype=np.float64)) + np.diag(off, 1) + np.diag(off, -1)
        theta, S = np.linalg.eigh(T)
        nodes.append(theta)
        weights.append(S[0] ** 2 / len(recurrences))
    nodes, weights = np.concatenate(nodes), np.concatenate(weights)
    order = np.argsort(-nodes, kind="stable")
    return nodes[order], n_free * np.cumsum(weights[order])


def block_spectrum_top_count(ex: Executor, n_free: int, seed: int, *, steps: int = 64,
                             n_vectors: int = 2):
    """Estimated number of eigenvalues of ``M`` (null space left out) at or above each of
    a few levels, by stochastic Lanczos quadrature, on row blocks.

    Each random start vector ``v`` gives a ``steps``-point Gauss quadrature of the spectral
    measure ``sum_i (u_i^T v)^2 delta(x - mu_i)``: nodes (Ritz values) and weights (the
    squared first components of the Ritz vectors). ``n_free`` times the weight at or above a
    node estimates how many eigenvalues lie there; averaging ``n_vectors`` starts lowers the
    variance (about ``sqrt(2 / (count * n_vectors))`` relative). No reorthogonalisation: the
    quadrature is robust to the loss of orthogonality, and it keeps memory at a few vectors
    (and the nodes then depend on round-off: the estimates, not their bits, are the same
    with any blocking). The ``n_vectors`` start vectors run their three-term Lanczos side
    by side as one block, so each step is one block product and two reductions
    (:func:`_spectrum_lanczos`: one call per block for the whole run).

    Returns
    -------
    levels : ndarray of shape (k,), float64, descending
    counts : ndarray of shape (k,), float64
        Estimated eigenvalues ``>= levels[j]`` (non-decreasing).
    products : int
        The one-column products it took."""
    steps = int(max(2, min(steps, n_free)))
    r = _allreduce_rounds(ex.n_blocks)
    alpha, beta = ex.run(_spectrum_lanczos, steps, n_vectors, int(seed),
                         exchanges=(1 + 2 * r) * steps + 2 * r)[0]
    alpha, beta = np.array(alpha), np.array(beta).reshape(-1, n_vectors)
    levels, counts = _quadrature_counts([(alpha[:, i], beta[:, i]) for i in range(n_vectors)],
                                       n_free)
    return levels, counts, n_vectors * len(alpha)


def _allreduce_rounds(n_blocks: int) -> int:
    """Exchanges per :func:`_allreduce`: ``ceil(log2 n_blocks)``."""
    return (int(n_blocks) - 1).bit_length()


def _allreduce(block: RowBlock, n_blocks: int, x):
    """In a :data:`BlockProgram`: the sum over the blocks of their ``x`` (``yield from``),
    in block order on every block, so every block gets the same value to the last bit.

    The partials are gathered by the dissemination (Bruck) pattern: in round ``r`` each
    block sends all the partials it has to block ``index + 2^r`` and receives those of block
    ``index - 2^r`` (mod ``n_blocks``), so after ``ceil(log2 n_blocks)`` rounds every block
    holds all of them: ``n_blocks`` messages a round instead of ``n_blocks^2`` for sending
    each partial to every block."""
    me = block.index
    known = {me: x}
    step = 1
    while step < n_blocks:
        to, frm = (me + step) % n_blocks, (me - step) % n_blocks
        out = [None] * n_blocks
        out[to] = dict(known)
        got = yield Halo(out, (frm,))
        known.update(got[frm])
        step *= 2
    return _sum([known[i] for i in range(n_blocks)])


def filter_recurrence(degree: int, e: float, c: float):
    """The filter ``p(M) = T_degree((M - c) / e)`` as the in-place three-term recurrence
    the filtered Lanczos runs on every block (:meth:`~logosp.grouping.row_block.RowBlock.
    filter_recv`), as ARPACK's operator did in the single process before 2026-12-24:
    ``u_{k+1} = (M - c) u_k - (e/2)^2 u_{k-1}`` on ``u_k = 2 (e/2)^k T_k(y) x``
    (``u_0 = 2 x``, ``u_1 = (M - c) x``), which needs no scaling pass.

    Returns
    -------
    steps : list of (float, float)
        ``(alpha, beta)`` per product: ``u <- M u + alpha u + beta u_prev`` (``beta`` 0 for
        the first, whose ``u_prev`` is not read; ``-2 (e/2)^2`` for the second, whose
        ``u_prev`` is ``x = u_0 / 2``).
    scale : float
        ``u_degree = scale * p(M) x``: ``2 (e/2)^degree`` (``e`` for degree 1). The Lanczos
        coefficients are divided by it, so the projected matrix is ``p(M)``'s and the
        convergence and breakdown tests keep their scale (down to ~1e-9 at degree 30)."""
    q = e * e / 4.0
    steps = [(-c, 0.0)] + [(-c, -2.0 * q if k == 0 else -q) for k in range(degree - 1)]
    return steps, (e if degree == 1 else 2.0 * (e / 2.0) ** degree)


def _lanczos_cycle(block: RowBlock, n_blocks: int, V: Basis, k: int, m: int, degree: int,
                   e: float, c: float, S: np.ndarray | None):
    """A :data:`BlockProgram`: steps ``k .. m - 1`` of the filtered Lanczos process, after
    the thick restart ``V[:, :k] = V[:, :m] S`` when ``S`` is given.

    Step ``j``: ``w`` = the filter ``T_degree((M - c) / e) v_j`` (``v_j`` in ``lz_t1``, in
    the products' order; :func:`filter_recurrence`, one halo exchange per degree, during
    which the block computes its own columns' part of the product),
    orthogonalised against the null space and ``v_0..v_j`` (a second classical Gram-Schmidt
    pass when the first lost more than half of the norm), stored as ``v_{j+1}`` (and as
    ``lz_t1``, the next step's input).

    Returns
    -------
    list of (ndarray of shape (j + 1,), float)
        Per step, column ``j`` of the projected matrix ``T`` (its rows ``0..j``) and
        ``beta_j = ||w||`` (``v_{j+1}`` is ``w / beta_j``); the same on every block.
    """
    if S is not None:
        block.lanczos_restart(V, S, k, Basis.LZ_T1)
    sources = block.halo_sources()
    recurrence, s = filter_recurrence(degree, e, c)
    cols = []
    for j in range(k, m):
        r = None
        for i, coefs in enumerate(recurrence):
            payloads = yield Halo(block.filter_halo_send(), sources,
                                  partial(block.filter_local, coefs))
            r = block.filter_recv(coefs, (V, j + 1) if i == degree - 1 else None, payloads)
        r = yield from _allreduce(block, n_blocks, r)
        # in p(M)'s scale: the recurrence's w is s p(M) v_j
        h, nn = r[:-1] / s, float(r[-1]) / (s * s)
        nY = r.size - (j + 1) - 1
        beta2 = nn - float(h @ h)
        sub = h
        if beta2 < 0.5 * nn:
            r2 = yield from _allreduce(block, n_blocks,
                                       block.lanczos_coeffs(Basis.LZ_W, V, j + 1, h * s))
            sub = r2[:-1] / s
            h = h + sub
            beta2 = float(r2[-1]) / (s * s) - float(sub @ sub)
        beta = math.sqrt(max(beta2, 0.0))
        hv = h[nY:]
        if beta <= 1e-12 * max(1.0, float(np.abs(hv).max(initial=0.0))):
            # an invariant subspace was found: go on from a fresh random direction
            block.random_block(Basis.LZ_W, 1, int(1_000_003 * (j + 1)))
            sub = None
            for _ in range(2):
                r = yield from _allreduce(block, n_blocks,
                                          block.lanczos_coeffs(Basis.LZ_W, V, j + 1, sub))
                sub = r[:-1]
            beta2 = float(r[-1]) - float(sub @ sub)
            block.lanczos_store(Basis.LZ_W, V, j + 1, sub, 1.0 / math.sqrt(max(beta2, 1e-300)),
                                Basis.LZ_T1)
            beta = 0.0
        else:
            block.lanczos_store(Basis.LZ_W, V, j + 1, sub * s, 1.0 / (beta * s), Basis.LZ_T1)
        cols.append((hv, beta))
    return cols


#: Restarts past which the filtered Lanczos never goes (times the soft cap,
#: ``_FILTER_MAX_RESTARTS``), and the cycles in which the converged count must reach a new
#: high for it to go past the soft cap: :func:`keep_restarting`.
_RESTART_HARD_FACTOR = 3
_RESTART_WINDOW = 3


def keep_restarting(restarts: int, converged: list, cap: int, *, hard: bool) -> bool:
    """Whether a filtered Lanczos attempt goes on after its cycle number ``restarts``
    (0, 1, ...); ``converged``: how many of its wanted pairs passed the test after each
    cycle so far.

    Up to ``cap`` restarts, always. Past them (unless ``hard``: a cap the caller gave is
    one), only while the attempt is on its way: one of the last ``_RESTART_WINDOW`` cycles
    set a new high of the converged count, and at most ``_RESTART_HARD_FACTOR * cap``
    restarts. The count is noisy from one cycle to the next (a pair near the tolerance
    goes in and out: 37, 38, 34, 36, 39, 40 at 3,000 rows and ``tol=1e-9``), hence the
    window. A cutoff set too high leaves the pairs below it crawling and the count stalled,
    and is lowered as before; a large graph whose count still rises is not thrown away one
    cycle short (measured at 4M rows: 33, 34, 41, 45, 51, 69, 74, 79, 80, 85, then all 100
    at the 11th cycle, with the cap at 12; benchmarks/README.md)."""
    if restarts < cap:
        return True
    if hard or restarts >= _RESTART_HARD_FACTOR * cap or len(converged) <= _RESTART_WINDOW:
        return False
    return max(converged[-_RESTART_WINDOW:]) > max(converged[:-_RESTART_WINDOW])


def _warm_start(ex: Executor, warm: Basis, seed: int) -> int:
    """The filtered Lanczos's start vector from a warm block, by the rules of ARPACK's
    warm start (:func:`~logosp.grouping.eigensolvers._init_block`): the null space removed
    and the columns left (numerically) in it dropped
    (:func:`~logosp.grouping.eigensolvers.warm_columns`); the start vector
    ``x / ||x|| + WARM_NOISE r / ||r||`` (``x`` the columns' sum, ``r`` uniform random) into
    ``Basis.LZ_V0``. The cutoff stays the cold one (:func:`filtered_lanczos_eigenpairs`
    says why). ``warm`` is dropped.

    Returns
    -------
    int
        Columns kept (0: none was left off the null space, and no start vector was made).
    """
    from logosp.grouping.eigensolvers import WARM_NOISE, warm_columns

    _project_null(ex, warm)
    norms = np.sqrt(np.maximum(_sum(ex.call(RowBlock.col_sq, warm)), 0.0))
    keep = warm_columns(norms)
    if not keep.all():
        ex.call(RowBlock.transform, warm, np.eye(norms.size)[:, keep])
    kept = int(keep.sum())
    if kept == 0:
        ex.call(RowBlock.drop, warm)
        return 0
    ex.call(RowBlock.warm_start_columns, warm, Basis.LZ_V0, int(seed))
    nx, nr = np.sqrt(np.maximum(_sum(ex.call(RowBlock.col_sq, Basis.LZ_V0)), 0.0))
    ex.call(RowBlock.transform, Basis.LZ_V0,
            np.array([[1.0 / nx if nx > 0 else 0.0], [WARM_NOISE / nr]]))
    ex.call(RowBlock.drop, warm)
    return kept


def filtered_lanczos_eigenpairs(ex: Executor, n: int, *, n_avail: int, tol: float = 1e-6,
                                max_iter: int | None = None, seed: int = 0,
                                cutoff: float | None = None, attempts: int = 3,
                                out: Basis = Basis.U, callback=None,
                                warm: Basis | None = None):
    """The ``n`` largest eigenpairs of ``M`` orthogonal to its null space, by thick-restart
    Lanczos on a Chebyshev filter of ``M``, its basis in the row blocks.

    The one method of both estimators: ``GFTGrouper(solver="chebyshev")`` runs it on one
    block holding the whole graph (:meth:`~logosp.grouping.row_block.RowBlock.of_graph`),
    the distributed grouper on many, with the same arithmetic. The float32 Lanczos basis
    (``1.5 n`` columns) lives in the blocks, each step is ``m`` halo products of one vector
    (:func:`filter_recurrence`) plus one or two Gram-Schmidt reductions, and the caller
    holds only the small projected matrix ``T`` (thick restarts, Wu & Simon 2000: the kept
    Ritz vectors and the last residual vector start the next cycle; ARPACK's rule of
    keeping half the converged ones against stagnation). The cutoff ``a``:
    :func:`block_spectrum_top_count` (``_FILTER_TARGET * n`` eigenvalues above it), then a
    float64 Rayleigh-Ritz step on ``M``; an attempt whose ``n``-th Ritz value falls
    below ``a`` (the check: then the filter kept the pairs' order and they are the ``n``
    largest of ``M``) is repeated with the level of twice the count (or a window widened by
    half).

    Why a cutoff a few times ``n`` eigenvalues deep, warm-started or not: the kNN
    Laplacian's wanted end runs into a dense bulk, so such a cutoff widens the window
    ``(a, 1]`` by only a few percent (the degree hardly changes) while keeping the bulk's
    damped part well below the wanted pairs; a cutoff just under the ``n``-th eigenvalue was
    measured to let ARPACK behind the filter return a damped-bulk vector at a million rows.
    A cutoff from a warm block's own Ritz values on this graph (the rule before 2026-12-24)
    is safe by interlacing but only a lower bound: the more the graph has moved, the deeper
    in the dense bulk their ``n``-th Ritz value sits, and the filter then spreads too many
    eigenvalues for its basis (more Lanczos steps, then restarts that run out;
    benchmarks/README.md, "a warm start never costs more than a cold one"). So a warm start
    gives only the start vector.
    below ``a`` is repeated with a lower cutoff.

    Parameters
    ----------
    ex : executor
        As :func:`chebyshev_eigenpairs`.
    n, n_avail : int
        Pairs wanted; dimension of the complement of the null space.
    tol : float, default=1e-6
        ARPACK's convergence test on the filtered operator: residual of each wanted Ritz pair
        at most ``tol`` times its Ritz value (as ``GFTGrouper(solver="chebyshev", tol=...)``).
    max_iter : int, optional
        Restarts per attempt, a hard cap; running out of them counts as a failed cutoff.
        Default: ``_FILTER_MAX_RESTARTS``, extended while the converged count still grows
        (:func:`keep_restarting`).
    seed : int
        Start vectors (functions of each row's input number: the same with any blocking).
    cutoff : float, optional
        Eigenvalue of ``M`` below which the filter damps (default: estimated, warm start or
        not).
    attempts : int, default=3
    out : Basis, default=Basis.U
        Name of the blocks' result (S x n, canonical signs).
    callback : callable, optional
        ``callback(restart, residuals, n_converged)`` after each restart cycle (residuals of
        the filtered operator's wanted Ritz pairs, and how many pass the test).
    warm : Basis, optional
        A warm start: the blocks' basis block of approximate eigenvectors (S x k, e.g. a
        previous round's patterns), used as ``GFTGrouper(solver="chebyshev")`` uses
        ``init_eigenvectors`` (:func:`_warm_start`): every attempt's Lanczos process starts
        from the sum of its columns (plus a little noise); the cutoff is the cold one.
        Dropped from the blocks. The result does not depend on it beyond ``tol``.

    Returns
    -------
    mu : ndarray of shape (n,), float64, descending, or None
        None when every attempt failed (the caller then falls back to
        :func:`chebyshev_eigenpairs`).
    info : dict
        ``iterations`` (restarts), ``products`` (one-column and block products, counted in
        columns), ``lanczos_steps``, ``attempts``, ``converged``; when ``mu`` is not None
        also ``cutoff``, ``degree`` and ``residuals`` (``||M x - mu x||`` after
        Rayleigh-Ritz); with ``warm``, ``warm_columns`` (the columns kept: 0 when none was
        left off the null space, and the start was random).

    Raises
    ------
    ValueError
        ``n + 2 > n_avail``: no room for a Lanczos basis beyond the wanted pairs (the
        subspace iteration solves such small problems whole).
    """
    from logosp.grouping.eigensolvers import (_FILTER_MAX_RESTARTS, filter_accepts,
                                              filter_basis_size, filter_cutoff,
                                              filter_window, lower_cutoff)

    if n + 2 > n_avail:
        raise ValueError(f"n={n} pairs leave no room for a Lanczos basis in {n_avail} "
                         "dimensions")
    max_restarts = _FILTER_MAX_RESTARTS if max_iter is None else int(max_iter)
    m = filter_basis_size(n, n_avail)
    levels = counts = None
    products = 0
    extra = {}
    start = False
    if warm is not None:
        kept = _warm_start(ex, warm, seed)
        start = kept > 0
        extra = {"warm_columns": kept}
    if cutoff is None:
        levels, counts, more = block_spectrum_top_count(ex, n_avail, seed + 1)
        products += more
    steps_all = restarts_all = 0
    for attempt in range(1, attempts + 1):
        a, degree, e, c = filter_window(
            filter_cutoff(levels, counts, n, attempt) if levels is not None else cutoff)
        V = Basis.LZ_V
        ex.call(RowBlock.lanczos_init, V, m + 1)
        if start:  # the warm start vector (a copy: every attempt starts from it)
            ex.call(RowBlock.transform, Basis.LZ_V0, np.ones((1, 1)), Basis.LZ_W)
        else:
            ex.call(RowBlock.random_block, Basis.LZ_W, 1, int(seed))
        r = _sum(ex.call(RowBlock.lanczos_coeffs, Basis.LZ_W, V, 0, None))
        ex.call(RowBlock.lanczos_store, Basis.LZ_W, V, 0, r[:-1],
                1.0 / math.sqrt(max(float(r[-1]) - float(r[:-1] @ r[:-1]), 1e-300)), Basis.LZ_T1)
        T = np.zeros((m, m))
        k, beta, restarts, steps = 0, 0.0, 0, 0
        history = []  # converged pairs after each cycle
        S_restart = None
        converged = False
        while True:
            # the whole cycle in one call per block: its reductions go between the blocks
            cols = ex.run(_lanczos_cycle, V, k, m, degree, e, c, S_restart,
                          exchanges=(m - k) * (degree + 2 * _allreduce_rounds(ex.n_blocks)))[0]
            for j, (hv, beta) in enumerate(cols, start=k):
                T[:j + 1, j] = hv
                T[j, :j + 1] = hv
                if j + 1 < m:
                    T[j + 1, j] = T[j, j + 1] = beta
            steps += m - k
            theta, S = np.linalg.eigh(0.5 * (T + T.T))
            order = np.argsort(-theta, kind="stable")
            theta, S = theta[order], S[:, order]
            res = np.abs(beta * S[m - 1])
            ok = res[:n] <= tol * np.maximum(np.abs(theta[:n]), np.finfo(np.float32).eps)
            if callback is not None:
                callback(restarts, res[:n], int(ok.sum()))
            if ok.all():
                converged = True
                break
            history.append(int(ok.sum()))
            if not keep_restarting(restarts, history, max_restarts, hard=max_iter is not None):
                break
            restarts += 1
            # keep the wanted pairs plus half the converged ones (ARPACK's rule against
            # stagnation), at most m - 2 so that every cycle adds vectors
            k = int(min(m - 2, n + min(int(ok.sum()), (m - n) // 2)))
            S_restart = np.ascontiguousarray(S[:, :k])  # applied by the next cycle's call
            T = np.zeros((m, m))
            T[np.arange(k), np.arange(k)] = theta[:k]
            T[k, :k] = T[:k, k] = beta * S[m - 1, :k]
        products += steps * degree
        steps_all += steps
        restarts_all += restarts
        if not converged:  # out of restarts: a sign of a cutoff too high
            ex.call(RowBlock.drop, V, Basis.LZ_T1)
            cutoff = lower_cutoff(a)
            continue
        ex.call(RowBlock.drop, Basis.LZ_T1)
        ex.call(RowBlock.lanczos_vectors, V, S[:, :n], Basis.X)
        mu = _column_rayleigh_ritz(ex, Basis.X)
        products += n
        if filter_accepts(mu, n, a):
            res = _column_residuals(ex, Basis.X, mu)
            products += n
            ex.call(RowBlock.rename, Basis.X, out)
            ex.call(RowBlock.drop, Basis.LZ_V0)
            block_canonical_sign(ex, out)
            return mu.astype(np.float64), {
                "iterations": restarts_all, "products": products, "lanczos_steps": steps_all,
                "cutoff": a, "degree": degree, "attempts": attempt, "residuals": res,
                "converged": True, **extra}
        ex.call(RowBlock.drop, Basis.X)
        cutoff = lower_cutoff(a)
    ex.call(RowBlock.drop, Basis.LZ_V0)
    return None, {"iterations": restarts_all, "products": products,
                  "lanczos_steps": steps_all, "attempts": attempts, "converged": False,
                  **extra}
