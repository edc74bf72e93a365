"""A block eigensolver whose basis lives in row blocks, and the executor it runs on.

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

:class:`LocalExecutor` runs a list of blocks in this process (no cluster);
:mod:`logosp.distributed.gft` supplies the same interface over Ray actors.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from logosp.exceptions import ConvergenceWarning

__all__ = ["LocalExecutor", "block_canonical_sign", "chebyshev_eigenpairs", "orthonormalize"]


class LocalExecutor:
    """Runs methods of a list of row blocks in this process.

    The interface every executor provides:

    ``n_blocks``
        Number of blocks.
    ``call(method, *args)``
        ``method(*args)`` on every block; list of the results in block order.
    ``call_each(method, args_list)``
        ``method(*args_list[i])`` on block ``i``.
    ``route(send, send_args, recv, recv_args, send_each=None)``
        ``send`` on every block returns one payload per block; block ``j`` then runs
        ``recv(*recv_args, [payload of block i for j, for every i])``; list of the ``recv``
        results. ``send_each[i]`` (a tuple) is appended to block i's ``send_args``.
    """

    def __init__(self, blocks):
        self.blocks = list(blocks)

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    def call(self, method: str, *args) -> list:
        return [getattr(b, method)(*args) for b in self.blocks]

    def call_each(self, method: str, args_list) -> list:
        return [getattr(b, method)(*a) for b, a in zip(self.blocks, args_list)]

    def route(self, send: str, send_args: tuple, recv: str, recv_args: tuple,
              send_each=None) -> list:
        W = self.n_blocks
        out = [getattr(b, send)(*send_args, *(send_each[i] if send_each else ()))
               for i, b in enumerate(self.blocks)]
        return [getattr(b, recv)(*recv_args, [out[i][j] for i in range(W)])
                for j, b in enumerate(self.blocks)]


def _sum(parts):
    out = parts[0]
    for p in parts[1:]:
        out = out + p
    return out


def _project_null(ex, name: str) -> None:
    C = _sum(ex.call("null_coeffs", name))
    ex.call("null_subtract", name, C)


def orthonormalize(ex, name: str, passes: int = 2) -> np.ndarray:
    """Orthonormalise the columns of basis block ``name`` by SVQB (``passes`` times).

    Returns the singular values' squares of the last pass (its Gram eigenvalues), ascending.
    """
    s = None
    for _ in range(passes):
        G = _sum(ex.call("gram", name, name))
        G = 0.5 * (G + G.T)
        dn = np.sqrt(np.maximum(np.diag(G), 0.0))
        dn[dn == 0] = 1.0
        s, V = np.linalg.eigh(G / np.outer(dn, dn))
        s = np.maximum(s, s.max() * np.finfo(np.float64).eps * 10)
        ex.call("transform", name, (V / np.sqrt(s)[None, :]) / dn[:, None])
    return s


def _halo_product(ex, src: str, dst: str, coefs=(1.0, 0.0, 0.0, None)) -> None:
    ex.route("halo_send", ("@" + src,), "product_recv", (src, dst, coefs))


def _rayleigh_ritz(ex, x: str, mx: str):
    _halo_product(ex, x, mx)
    H = _sum(ex.call("gram", x, mx))
    H = 0.5 * (H + H.T)
    w, Q = np.linalg.eigh(H)
    order = np.argsort(-w, kind="stable")
    Q = Q[:, order]
    ex.call("transform", x, Q)
    ex.call("transform", mx, Q)
    return w[order]


def _degree(t: float, max_degree: int) -> int:
    if t <= 1.0 + 1e-12:
        return max_degree
    return int(np.clip(math.floor(math.acosh(1e6) / math.acosh(t)), 2, max_degree))


def chebyshev_eigenpairs(ex, n: int, *, n_avail: int, tol: float = 1e-6,
                         max_iter: int | None = None, seed: int = 0, block: int | None = None,
                         degree: int | None = None, max_degree: int = 20, out: str = "U",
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
    out : str, default="U"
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
    ex.call("random_block", "X", b, int(seed))
    _project_null(ex, "X")
    orthonormalize(ex, "X")
    mu = _rayleigh_ritz(ex, "X", "MX")
    products = 1
    it = 0
    res = np.full(b, np.inf)
    while True:
        res = np.sqrt(np.maximum(_sum(ex.call("residual_sq", "X", "MX", mu)), 0.0))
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
        ex.call("axpby", "Y1", "MX", 1.0 / (e * t), "X", -c / (e * t))
        ex.call("drop", "MX")
        ex.call("rename", "X", "Y0")
        for _ in range(1, m):
            rho_next = 2.0 * t * rho - rho_prev
            a1 = 2.0 * rho / (e * rho_next)
            coefs = (a1, -c * a1, -rho_prev / rho_next, "Y0")
            _halo_product(ex, "Y1", "Y2", coefs)
            ex.call("drop", "Y0")
            ex.call("rename", "Y1", "Y0")
            ex.call("rename", "Y2", "Y1")
            rho_prev, rho = rho, rho_next
            products += 1
        ex.call("drop", "Y0")
        ex.call("rename", "Y1", "X")
        _project_null(ex, "X")
        orthonormalize(ex, "X")
        mu = _rayleigh_ritz(ex, "X", "MX")
        products += 1
    converged = bool((res[:n] <= tol).all()) or b >= n_avail
    if not converged:
        warnings.warn(
            f"chebyshev: {int((res[:n] > tol).sum())} of {n} eigenpairs short of tol={tol:g} "
            f"after {it} iterations (largest residual {res[:n].max():.2e}); raise max_iter",
            ConvergenceWarning, stacklevel=3)
    sel = np.eye(b)[:, :n]
    ex.call("transform", "X", sel, out)
    ex.call("drop", "X", "MX")
    block_canonical_sign(ex, out)
    return mu[:n].astype(np.float64), {"iterations": it, "products": products,
                                       "residuals": res[:n], "block": b,
                                       "converged": converged}


def block_canonical_sign(ex, name: str, rtol: float = 1e-6) -> np.ndarray:
    """:func:`~logosp.grouping.eigensolvers.canonical_sign` of a basis block split over
    blocks: each column flipped so its largest-magnitude entry (the first in input order
    among those within ``rtol``) is positive. Returns the signs applied."""
    top = np.max(np.stack(ex.call("col_absmax", name)), axis=0)
    piv = ex.call("col_pivot", name, top, rtol)
    first = np.stack([p[0] for p in piv])
    signs = np.stack([p[1] for p in piv])
    s = signs[np.argmin(first, axis=0), np.arange(first.shape[1])]
    ex.call("scale_columns", name, s)
    return s
