"""Eigensolvers for normalised graph Laplacians, and the canonical eigenvector sign.

- :func:`dense_eigh`: full ``eigh`` of a dense Laplacian (the authors' exact path).
- :func:`laplacian_eigenpairs`: the ``n`` lowest *nontrivial* eigenpairs of the normalised
  Laplacian of a sparse (or dense) affinity, with the null space (one vector per connected
  component) removed analytically. Solvers:

  ``"arpack"``
      ``scipy.sparse.linalg.eigsh`` on the deflated normalised adjacency
      ``M - 2 Y Y^T`` (``M = D^{-1/2} A D^{-1/2}``, ``Y`` the null-space basis of ``L``), for
      the largest algebraic eigenvalues. ``L = I - M`` has the same eigenvectors, so the
      largest ``mu`` of ``M`` are the lowest frequencies ``lambda = 1 - mu``; the deflation sends
      the component vectors to ``-1``, below anything wanted. No shift-invert (a sparse LU of a
      kNN Laplacian was measured far too slow here).
  ``"chebyshev"``
      thick-restart Lanczos on a Chebyshev polynomial ``T_m`` of ``M`` that maps the
      unwanted part of the spectrum ``[-1, a]`` into [-1, 1] and spreads the wanted end
      ``(a, 1]`` (growing up to ~1,000): on a kNN Laplacian, whose wanted end runs into a
      dense bulk of within-class oscillations, Lanczos then converges in little more than one
      basis of ``1.5 n`` vectors, and its orthogonalisation, which dominates an unfiltered
      Lanczos's time, is done about 5x less often, for ``m`` (7-10) cheap sparse products per
      step. The cutoff ``a`` is estimated by stochastic Lanczos quadrature (~3 n eigenvalues
      above it), warm-started or not (a warm start gives only the start vector); the result
      is checked (every pair must lie above ``a``) and the solve repeated with a lower cutoff
      when it was too high. The method is the row blocks'
      (:func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`) on one block
      holding the whole graph: the distributed grouper runs the same arithmetic on many.
      Products in the graph's precision on a float32 basis, float64 Rayleigh-Ritz. Fallback:
      ARPACK.
  ``"lobpcg"``
      ``scipy.sparse.linalg.lobpcg`` on ``L`` with ``Y`` as constraints, optionally
      preconditioned by a pyamg smoothed-aggregation hierarchy (``preconditioner="amg"``).
      Fallback: if the residuals stay above ``tol`` after ``max_iter`` iterations, a
      :class:`~logosp.exceptions.ConvergenceWarning` is issued and ARPACK is run instead.
  ``"block_lanczos"``
      thick-restarted block Lanczos on ``M`` with ``Y`` projected out: float32 sparse products
      and Krylov basis, float64 Rayleigh-Ritz; takes a whole block as a warm start (a previous
      round's eigenvectors). Fallback: ARPACK (from the block's Ritz vectors) when the
      residuals stay above ``tol``, with a :class:`~logosp.exceptions.ConvergenceWarning`.
  ``"eigh"``
      dense ``eigh``; also the documented fallback of the other two when the problem is small
      (``n_nodes < 5 * (n + n_components)``), reported by one INFO log line (logger
      ``logosp.grouping.eigensolvers``): an expected route, not a failure.

Signs: every returned eigenvector is flipped so that its entry of largest absolute value is
positive (the first such entry on ties), :func:`canonical_sign`; the grouping depends on signs.
"""

from __future__ import annotations

import logging
import os
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from logosp.exceptions import ConvergenceWarning, InputError
from logosp.grouping.laplacian import (
    graph_components,
    normalized_adjacency,
    normalized_laplacian,
    trivial_eigenvectors,
)
from logosp.utils import check_random_state

__all__ = ["EigenResult", "canonical_sign", "dense_eigh", "laplacian_eigenpairs",
           "require_pyamg"]

_SOLVERS = ("arpack", "chebyshev", "lobpcg", "block_lanczos", "eigh")

log = logging.getLogger(__name__)


def canonical_sign(U: np.ndarray, *, rtol: float = 1e-6) -> np.ndarray:
    """Flip columns of ``U`` in place so that each column's largest-magnitude entry is positive.

    Ties go to the first such entry; entries within ``rtol`` (relative) of the column's
    largest magnitude count as tied, so that round-off of different solvers (e.g. the two
    mirror-image ends of a path graph's eigenvector) cannot pick different pivots.
    Returns ``U``.

    Examples
    --------
    >>> import numpy as np
    >>> canonical_sign(np.array([[1.0, -0.2], [-3.0, 0.1]]))
    array([[-1. ,  0.2],
           [ 3. , -0.1]])
    """
    if U.ndim != 2 or U.shape[1] == 0:
        return U
    mag = np.abs(U)
    top = mag.max(axis=0)
    pivot = (mag >= top[None, :] * (1.0 - rtol)).argmax(axis=0)  # first (near-)maximum
    signs = np.sign(U[pivot, np.arange(U.shape[1])])
    signs[signs == 0] = 1
    U *= signs.astype(U.dtype)[None, :]
    return U


def dense_eigh(L: np.ndarray, *, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """All eigenpairs of a dense symmetric matrix, ascending, canonical signs.

    Parameters
    ----------
    L : ndarray of shape (n, n)
        Symmetric (only the lower triangle is read).
    dtype : {np.float32, np.float64}, default=np.float64
        Precision of the decomposition. The authors' code runs float32 (on a GPU).

    Returns
    -------
    eigenvalues : ndarray of shape (n,), ascending
    eigenvectors : ndarray of shape (n, n), column ``j`` belongs to ``eigenvalues[j]``
    """
    import torch

    tdtype = torch.float64 if np.dtype(dtype) == np.float64 else torch.float32
    with torch.no_grad():
        t = torch.from_numpy(np.ascontiguousarray(L)).to(tdtype)
        w, U = torch.linalg.eigh(t)
    w = w.numpy()
    U = U.numpy()
    canonical_sign(U)
    return w, U


class EigenResult:
    """Result of :func:`laplacian_eigenpairs`.

    Attributes
    ----------
    eigenvalues : ndarray of shape (n,), float64
        Lowest nontrivial eigenvalues of the normalised Laplacian, ascending.
    eigenvectors : ndarray of shape (n_nodes, n)
        Matching orthonormal eigenvectors, canonical signs.
    n_components : int
        Connected components of the graph (their null-space vectors were removed).
    component_labels : ndarray of shape (n_nodes,), int64
    solver : str
        The solver that produced the result (after any fallback).
    residuals : ndarray of shape (n,)
        ``||L u - lambda u||`` per pair.
    null_space : ndarray of shape (n_nodes, n_components), float64
        The removed constant patterns (``d^{1/2}`` per component, unit norm).
    n_iter : int
        Iterations: operator applications (Lanczos steps) for ARPACK, block iterations for
        LOBPCG, 1 for ``eigh``; summed over a fallback's attempts.
    filter : dict or None
        ``solver="chebyshev"``: the filter used, ``{"cutoff": a, "degree": m, "attempts": k,
        "lanczos_steps": s}`` (``a``: eigenvalue of ``M = I - L`` below which the spectrum was
        damped); None otherwise.
    """

    def __init__(self, eigenvalues, eigenvectors, n_components, component_labels, solver,
                 residuals, null_space, n_iter=1, filter=None):
        self.eigenvalues = eigenvalues
        self.eigenvectors = eigenvectors
        self.n_components = n_components
        self.component_labels = component_labels
        self.solver = solver
        self.residuals = residuals
        self.null_space = null_space
        self.n_iter = n_iter
        self.filter = filter


def _residuals(M, U, mu, cols: int = 16, out_order=None) -> np.ndarray:
    """``||M u_i - mu_i u_i||`` per column, ``cols`` columns at a time (the whole residual
    block in float64 would be the solve's peak at a million rows). ``out_order``: as in
    :func:`_rayleigh_ritz`, ``M`` is the renumbered graph whose node ``i`` is ``U``'s row
    ``out_order[i]`` (its products are the fast ones)."""
    out = np.empty(U.shape[1])
    for j in range(0, U.shape[1], cols):
        Uj = U[:, j:j + cols] if out_order is None else U[out_order, j:j + cols]
        R = _graph_product(M, Uj)
        R -= Uj * mu[None, j:j + cols]
        out[j:j + cols] = np.linalg.norm(R, axis=0)
    return out


#: Graphs at least this large are renumbered for the filter's products (the vector no
#: longer fits the caches; benchmarks/README.md, "Eigensolver throughput").
_REORDER_MIN_NODES = 50_000


def _locality_order(M):
    """A node order that keeps each row's neighbours close in memory (reverse Cuthill-McKee),
    or None for a graph small enough that order does not matter.

    A kNN graph's neighbours are scattered over the vector in input order; at a million nodes
    every product then misses the caches on nearly each entry (measured 82 ms per product in
    input order, 25 ms renumbered, for 0.6 s of ordering)."""
    if M.shape[0] < _REORDER_MIN_NODES:
        return None
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    return np.asarray(reverse_cuthill_mckee(sp.csr_matrix(M), symmetric_mode=True),
                      dtype=np.int64)


def _dense_nontrivial(M, Y, n, dtype):
    """Lowest ``n`` nontrivial pairs via dense eigh of the deflated adjacency."""
    Md = M.toarray() if sp.issparse(M) else np.array(M)
    Md = Md.astype(np.float64) - 2.0 * (Y @ Y.T)
    mu, U = dense_eigh(Md, dtype=dtype)
    mu, U = mu[::-1][:n], U[:, ::-1][:, :n]
    return mu.astype(np.float64), np.ascontiguousarray(U)


def _arpack(M, Y, n, tol, max_iter, rng, dtype, X0=None):
    from scipy.sparse.linalg import LinearOperator, eigsh

    N = M.shape[0]
    # Null-space vectors have disjoint supports: sparse, so the deflation costs O(N) (dense
    # products with a few columns were slower than the sparse product itself).
    Ys = sp.csc_matrix(Y.astype(dtype))
    YsT = Ys.T.tocsr()

    count = [0]

    def matvec(x):
        x = np.asarray(x).reshape(N, -1)
        count[0] += x.shape[1]
        return M @ x - 2.0 * (Ys @ (YsT @ x))

    op = LinearOperator((N, N), matvec=matvec, matmat=matvec, dtype=dtype)
    v0 = rng.uniform(-1.0, 1.0, N)
    if X0 is not None:  # one vector rich in every wanted direction, with a little noise
        x = X0.sum(axis=1)
        v0 = x / np.linalg.norm(x) + WARM_NOISE * v0 / np.linalg.norm(v0)
    v0 -= Y @ (Y.T @ v0)
    ncv = min(N, max(2 * n + 1, n + 32))
    mu, U = eigsh(op, k=n, which="LA", v0=v0.astype(dtype), tol=tol, ncv=ncv,
                  maxiter=max_iter)
    order = np.argsort(-mu, kind="stable")
    return mu[order].astype(np.float64), np.ascontiguousarray(U[:, order]), count[0]


def _arpack_fallback(message, M, Y, n, tol, max_iter, rng, dtype, X0):
    """A solver's ConvergenceWarning (at the caller of :func:`laplacian_eigenpairs`), then
    ARPACK from ``X0``: ``(mu, U, operator applications)``."""
    # (this <- a _solve_* branch <- laplacian_eigenpairs <- its caller)
    warnings.warn(message, ConvergenceWarning, stacklevel=4)
    return _arpack(M, Y, n, tol, max_iter, rng, dtype, X0)


def require_pyamg():
    """The ``pyamg`` module, or an :class:`~logosp.exceptions.InputError` saying how to get it.

    pyamg is an optional extra (``logosp[amg]``): only ``preconditioner="amg"`` uses it.
    """
    try:
        import pyamg
    except ImportError:
        raise InputError('preconditioner="amg" needs pyamg, an optional extra: '
                         'pip install "logosp[amg]"') from None
    return pyamg


def _amg_preconditioner(L):
    smoothed_aggregation_solver = require_pyamg().smoothed_aggregation_solver
    # As scikit-learn's spectral embedding: a tiny diagonal shift makes L positive definite
    # for the multigrid setup without changing the eigenvectors it helps to find.
    shifted = (L + 1e-5 * sp.eye(L.shape[0], format="csr")).tocsr()
    return smoothed_aggregation_solver(shifted).aspreconditioner()


def _lobpcg(L, Y, n, tol, max_iter, rng, preconditioner, dtype, init=None):
    from scipy.sparse.linalg import lobpcg

    N = L.shape[0]
    X0 = rng.standard_normal((N, n)).astype(dtype)
    if init is not None:
        k = min(n, init.shape[1])
        X0[:, :k] = init[:, :k]
    Mp = _amg_preconditioner(L) if preconditioner == "amg" else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # we judge convergence ourselves
        lam, U, history = lobpcg(L, X0, Y=Y.astype(dtype), M=Mp, tol=tol, maxiter=max_iter,
                                 largest=False, retLambdaHistory=True)
    order = np.argsort(lam, kind="stable")
    return (1.0 - lam[order].astype(np.float64), np.ascontiguousarray(U[:, order]),
            max(1, len(history) - 1))


# ------------------------------------------------------------------ thick-restart block Lanczos
_ROWS = 65536  # row block of the float64 Gram products: a few tens of MB of temporaries


def _torch_csr(M, dtype):
    """``M`` as a torch CSR tensor of ``dtype`` (int32 indices when they fit)."""
    import torch

    M = sp.csr_matrix(M)
    itype = np.int32 if M.nnz < 2**31 else np.int64
    return torch.sparse_csr_tensor(
        torch.from_numpy(M.indptr.astype(itype)), torch.from_numpy(M.indices.astype(itype)),
        torch.from_numpy(M.data.astype(dtype)), size=M.shape)


def _gram(A, B):
    """``A^T B`` accumulated in float64 over row blocks (A, B: torch, same rows)."""
    import torch

    out = torch.zeros((A.shape[1], B.shape[1]), dtype=torch.float64)
    for s in range(0, A.shape[0], _ROWS):
        out += A[s:s + _ROWS].double().T @ B[s:s + _ROWS].double()
    return out


def _col_norms(A):
    import torch

    out = torch.zeros(A.shape[1], dtype=torch.float64)
    for s in range(0, A.shape[0], _ROWS):
        b = A[s:s + _ROWS].double()
        out += (b * b).sum(0)
    return out.sqrt()


def _project_out(W, bases):
    """``W`` minus its components in the (orthonormal) ``bases``, twice (CGS2), in place."""
    # In W's precision: the second pass removes what round-off the first leaves.
    for _ in range(2):
        for Q in bases:
            if Q.shape[1]:
                W -= Q @ (Q.T @ W)
    return W


def _compress(W, max_cols, floor):
    """An orthonormal basis of the dominant ``<= max_cols`` directions of ``W`` whose norms
    exceed ``floor`` (SVQB: eigen-decomposition of the float64 Gram matrix, twice)."""
    import torch

    G = _gram(W, W)
    s, V = torch.linalg.eigh(G)
    s, V = s.flip(0), V.flip(1)
    keep = int((s > floor ** 2).sum().clamp(max=max_cols))
    if keep == 0:
        return W[:, :0]
    B = W @ (V[:, :keep] / s[:keep].sqrt()).to(W.dtype)
    s2, V2 = torch.linalg.eigh(_gram(B, B))  # second pass: orthonormal to float32 round-off
    return B @ (V2 / s2.clamp(min=1e-30).sqrt()).to(W.dtype)


def _block_lanczos(M, Y, n, tol, max_iter, rng, dtype, X0=None, block_size=None, ncv=None):
    """The ``n`` largest eigenpairs of ``M`` on the orthogonal complement of ``Y``.

    Thick-restarted block Lanczos (a block Krylov-Schur method): a Krylov basis ``Q`` is grown
    by blocks of ``block_size`` columns, with products ``M Q`` computed once each in
    ``dtype`` (float32 halves the memory traffic of the sparse products, which dominate) and
    kept, so that the Rayleigh-Ritz step (float64 Gram matrices, generalised symmetric
    eigenproblem so that float32 round-off in ``Q`` costs no accuracy in the Ritz values) and
    every restart need no further products. A restart keeps the best ``n + (ncv - n) // 2``
    Ritz vectors and continues from their residuals. ``X0`` (n_nodes x k) seeds the first
    basis (a warm start, as ``block_size`` random combinations of its columns).

    Returns ``(mu, U, n_restarts, n_matvec, residuals)``.
    """
    import torch
    from scipy.linalg import eigh as dense_generalized_eigh

    N = M.shape[0]
    tdtype = torch.float32 if np.dtype(dtype) == np.float32 else torch.float64
    n_free = N - Y.shape[1]
    p = int(block_size or max(4, min(16, n // 3)))
    ncv = int(ncv or min(n_free, max(2 * n, n + 32)))
    ncv = max(ncv, n + 2 * p) if n + 2 * p <= n_free else n_free
    k_keep = n + (ncv - n) // 2
    Mt = _torch_csr(M, np.dtype(dtype))
    Yt = torch.from_numpy(np.ascontiguousarray(Y, dtype=np.float64)).to(tdtype)
    Q = torch.empty((N, ncv + p), dtype=tdtype)
    MQ = torch.empty((N, ncv + p), dtype=tdtype)
    # First block: p random columns, or (warm start) p random combinations of X0's columns
    # plus a little noise. A block of p columns keeps the Krylov-Schur relation that the
    # restarts rely on; a start block rich in every wanted direction is what shortens them.
    W = torch.from_numpy(rng.standard_normal((N, p))).to(tdtype)
    W /= _col_norms(W).clamp(min=1e-30).to(tdtype)
    if X0 is not None:
        X0n = X0 / np.linalg.norm(X0, axis=0, keepdims=True)
        mix = torch.from_numpy(X0n @ rng.standard_normal((X0n.shape[1], p))).to(tdtype)
        mix /= _col_norms(mix).clamp(min=1e-30).to(tdtype)
        W = mix + 1e-2 * W
    floor = 1e-3 if tdtype == torch.float32 else 1e-6  # relative: W's columns are ~unit here
    B = _compress(_project_out(W, [Yt]), p, floor)
    m = 0          # columns of Q in use
    n_matvec = 0
    restarts = 0
    limit = 1000 if max_iter is None else int(max_iter)
    while True:
        # -- expand the basis block by block up to ncv columns
        while B.shape[1] and m + B.shape[1] <= ncv + p:
            b = B.shape[1]
            Q[:, m:m + b] = B
            MQ[:, m:m + b] = Mt @ B
            n_matvec += b
            m += b
            if m >= ncv:
                break
            W = MQ[:, m - b:m].clone()
            W_norm = _col_norms(W).max()
            B = _compress(_project_out(W, [Yt, Q[:, :m]]), p, float(floor * W_norm))
        # -- Rayleigh-Ritz in float64 (generalised: Q is orthonormal to float32 only)
        H = _gram(Q[:, :m], MQ[:, :m]).numpy()
        G = _gram(Q[:, :m], Q[:, :m]).numpy()
        theta, V = dense_generalized_eigh((H + H.T) / 2, (G + G.T) / 2)
        theta, V = theta[::-1].copy(), np.ascontiguousarray(V[:, ::-1])
        k = min(k_keep, m - 1) if m > n else m
        Vk = torch.from_numpy(V[:, :k]).to(tdtype)
        Z = Q[:, :m] @ Vk
        MZ = MQ[:, :m] @ Vk
        R = MZ - Z * torch.from_numpy(theta[:k]).to(tdtype)
        res = _col_norms(R[:, :n]).numpy()
        restarts += 1
        if (res <= tol).all() or restarts >= limit or m < n:
            break
        # -- thick restart: keep the k best Ritz pairs, continue from their residuals
        Q[:, :k] = Z
        MQ[:, :k] = MZ
        m = k
        del Z, MZ
        R_norm = _col_norms(R).max()
        B = _compress(_project_out(R, [Yt, Q[:, :m]]), p, float(floor * R_norm))
        if B.shape[1] == 0:
            break
    U = Z[:, :n].numpy().astype(dtype, copy=False)
    return theta[:n].astype(np.float64), np.ascontiguousarray(U), restarts, n_matvec, res



# ------------------------------------ Chebyshev-filtered Lanczos (block_eigen on one block)
#: The filter's parameters, shared by the single process's one block and the distributed
#: grouper's many (:func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`).
#: Growth of the filter at the top of the spectrum, ``T_m((1 - c) / e)``: large enough to
#: spread the wanted end over many times the width the bulk keeps, small enough that float32
#: products keep the bulk's part of a vector to a few digits (benchmarks/README.md,
#: "Eigensolver throughput").
_FILTER_GROWTH = 1e3
_FILTER_MAX_DEGREE = 30
#: Lanczos basis (times the pairs wanted) behind the filter: 1.5 n needs about the steps of
#: 2 n with a quarter less basis memory (benchmarks/README.md, the million-row changes).
_FILTER_NCV = 1.5
#: Restarts per attempt, a soft cap (:func:`~logosp.grouping.block_eigen.keep_restarting`).
_FILTER_MAX_RESTARTS = 12
#: Eigenvalues (times the pairs wanted) the estimated cutoff leaves above it: 3 n needs
#: 7-8 % fewer Lanczos steps than 4 n at 100,000 and a million rows, with the same
#: eigenvalues; 2-2.5 n saved no more (benchmarks/README.md, "2026-12-23").
_FILTER_TARGET = 3
#: A warm start: weight of the random part of the start vector (beside the warm block's
#: normalised column sum, one vector rich in every wanted direction).
WARM_NOISE = 1e-3


def _product_threads() -> int:
    """Threads for the filter's sparse products: the BLAS pool's current size (so
    ``GFTGrouper(n_jobs=...)`` and threadpoolctl limits apply), at most the CPUs."""
    try:
        from threadpoolctl import threadpool_info

        sizes = [int(i.get("num_threads") or 1) for i in threadpool_info()
                 if i.get("user_api") == "blas"]
    except Exception:  # pragma: no cover - threadpoolctl is a dependency of scikit-learn
        sizes = []
    return max(1, min(max(sizes, default=1), os.cpu_count() or 1))


def _block_product_into(B, X, out):
    """``out[...] = B @ X`` for CSR ``B`` and a block of columns ``X``, written in place by
    scipy's kernel when the dtypes and layouts allow (no temporary of the result's size)."""
    if _CSR_MATVECS is None or not (B.dtype == X.dtype == out.dtype and X.ndim == 2
                                    and X.flags.c_contiguous and out.flags.c_contiguous):
        out[...] = B @ X
        return
    out[...] = 0.0
    _CSR_MATVECS(B.shape[0], B.shape[1], X.shape[1], B.indptr, B.indices, B.data,
                 X.ravel(), out.ravel())


_POOLS: dict = {}  # threads -> the executor of the filter's products, made once


def _row_split(M, threads: int | None = None):
    """``(blocks, bounds, pool)``: CSR ``M`` cut into one row block per thread of the filter's
    products (views of its arrays, :func:`_row_block_view`) and their executor, or ``M``
    whole and no executor for one thread.

    ``threads``: by default the filter's threads for a graph of at least
    ``_REORDER_MIN_NODES`` rows and one below (too small for threads to pay); a row block's
    own count otherwise (:class:`~logosp.grouping.block_krylov.KrylovKernels`).

    scipy's CSR products release the GIL: row blocks on threads (1.9x on 2 cores at a
    million rows), between the solver's own BLAS calls, never during them."""
    n_rows = M.shape[0]
    if threads is None:
        threads = _product_threads() if n_rows >= _REORDER_MIN_NODES else 1
    threads = max(1, min(int(threads), n_rows))
    if threads == 1:
        return [M], np.array([0, n_rows]), None
    bounds = np.linspace(0, n_rows, threads + 1).astype(int)
    blocks = [_row_block_view(M, a, b) for a, b in zip(bounds[:-1], bounds[1:])]
    return blocks, bounds, _product_pool(threads)


def _on_row_blocks(blocks, bounds, pool, fn, *args):
    """``fn(B, a, b, *args)`` for each row block ``B`` (rows ``a:b``) of :func:`_row_split`,
    on ``pool``'s threads when there is one."""
    spans = list(zip(blocks, bounds[:-1], bounds[1:]))
    if pool is None:
        for B, a, b in spans:
            fn(B, a, b, *args)
        return
    for f in [pool.submit(fn, B, a, b, *args) for B, a, b in spans]:
        f.result()


def _graph_product(M, X):
    """``M @ X`` (``X`` of shape (n_nodes, k)), by row blocks on the filter's threads when
    ``M`` is a large CSR graph: scipy's product of a sparse matrix and a block of columns
    runs on one thread, and Rayleigh-Ritz and the residual check are such products."""
    if not (sp.issparse(M) and M.format == "csr"):
        return M @ X
    blocks, bounds, pool = _row_split(M)
    if pool is None:
        return M @ X
    out = np.empty((M.shape[0],) + X.shape[1:], dtype=np.result_type(M.dtype, X.dtype))
    _on_row_blocks(blocks, bounds, pool, lambda B, a, b: _block_product_into(B, X, out[a:b]))
    return out


def _product_pool(threads: int):
    from concurrent.futures import ThreadPoolExecutor

    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="logosp-spmv")
    return _POOLS[threads]


def _row_block_view(M: sp.csr_matrix, a: int, b: int) -> sp.csr_matrix:
    """Rows ``a:b`` of CSR ``M`` sharing its data and index arrays (slicing copies them)."""
    s, e = int(M.indptr[a]), int(M.indptr[b])
    B = sp.csr_matrix((b - a, M.shape[1]), dtype=M.dtype)
    # assigned, not passed to the constructor, which copies them
    B.data, B.indices, B.indptr = M.data[s:e], M.indices[s:e], (M.indptr[a:b + 1] - s).astype(
        M.indices.dtype, copy=False)
    return B


def _sparse_kernel():
    """scipy's CSR kernels ``y += A x`` and ``Y += A X`` (those behind ``A @ x`` and
    ``A @ X``), or None for each if this scipy lacks them: they accumulate into a given
    array, so a Chebyshev step needs neither the product's temporary nor the passes that
    combine it with the previous vectors."""
    # A private scipy module, kept for measured gains (benchmarks/README.md, issue 19):
    # - csr_matvec, in the filter's in-place step ("2026-12-22: three memory-traffic cuts",
    #   item 2, scratch timings on the stored 1M graph): a filter product went from 24.7 to
    #   22.0 ms (median; the bare product is 18.6 ms) and the whole solve from 139.5 to
    #   128.2 s (mean of four, ABBA order; an earlier pair gave 135.9 against 138.8 s),
    #   against the step with temporaries it replaced;
    # - csr_matvecs, in _graph_product's threaded block products ("2026-12-23", item 2):
    #   writing in place removed the ~30 MB its temporaries added to the fit's peak.
    # Both are guarded: with None (an absent kernel, or a scipy that moved it) every caller
    # takes the public product (``out += B @ x``, ``out[...] = B @ X``), which
    # tests/test_grouping_chebyshev.py checks gives the same results.
    try:
        from scipy.sparse import _sparsetools

        return _sparsetools.csr_matvec, _sparsetools.csr_matvecs
    except (ImportError, AttributeError):  # pragma: no cover - present since scipy 0.x
        return None, None


_CSR_MATVEC, _CSR_MATVECS = _sparse_kernel()


def _product_add(B, x, out):
    """``out += B @ x`` for CSR ``B`` (in place; ``out`` a contiguous vector)."""
    if _CSR_MATVEC is None or not (B.dtype == x.dtype == out.dtype and x.ndim == 1
                                   and out.flags.c_contiguous and x.flags.c_contiguous):
        out += B @ x
        return
    _CSR_MATVEC(B.shape[0], B.shape[1], B.indptr, B.indices, B.data, x, out)


def _step_rows(B, a, b, u, out, alpha, beta, tmp):
    """Rows ``a:b`` of ``out <- B u + alpha u + beta out`` (``B`` the CSR rows ``a:b``)."""
    o = out[a:b]
    if beta == 0.0:
        np.multiply(u[a:b], alpha, out=o)
    else:
        o *= beta
        t = tmp[a:b]
        np.multiply(u[a:b], alpha, out=t)
        o += t
    _product_add(B, u, o)


def filter_cutoff(levels, counts, n: int, attempt: int) -> float:
    """The filter cutoff of attempt ``attempt`` (1, 2, ...) of the filtered Lanczos
    (:func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`): the
    level above which ``_FILTER_TARGET * n`` eigenvalues are estimated, twice that count
    for each failed attempt."""
    target = max(_FILTER_TARGET * n, n + 64)
    j = int(np.searchsorted(counts, target * 2 ** (attempt - 1)))
    return float(levels[min(j, levels.size - 1)])


def filter_window(cutoff: float) -> tuple[float, int, float, float]:
    """The Chebyshev filter of a cutoff, as the filtered Lanczos builds it
    (:func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`, on one block or
    many): ``(a, degree, e, c)``, the cutoff clipped to
    ``[-0.9, 1 - 1e-6]``, the filter's degree (:func:`_filter_degree`) and the affine map
    ``[c - e, c + e] = [-1, a]`` of the damped interval."""
    a = float(np.clip(cutoff, -0.9, 1.0 - 1e-6))
    return a, _filter_degree(a), (a + 1.0) / 2.0, (a - 1.0) / 2.0


def filter_basis_size(n: int, n_avail: int) -> int:
    """Lanczos basis behind the filter for ``n`` pairs: ``_FILTER_NCV * n`` columns, at least
    ``n + 32``, at most the ``n_avail`` dimensions there are."""
    return int(min(n_avail, max(int(_FILTER_NCV * n) + 1, n + 32)))


def filter_accepts(mu: np.ndarray, n: int, cutoff: float) -> bool:
    """The check of a filtered solve: its ``n``-th Ritz value of ``M`` (``mu`` descending)
    lies above the cutoff, so the filter kept the pairs' order and they are the ``n``
    largest."""
    return bool(mu[n - 1] >= cutoff - 1e-8)


def lower_cutoff(cutoff: float) -> float:
    """The cutoff of the next attempt after a failed one: the window ``(a, 1]`` widened by
    half (at least -0.9)."""
    return max(-0.9, cutoff - 0.5 * (1.0 - cutoff))


def _filter_degree(cutoff: float) -> int:
    """Degree of the Chebyshev filter damping [-1, cutoff] whose growth at 1 is about
    ``_FILTER_GROWTH``."""
    x_top = (3.0 - cutoff) / (1.0 + cutoff)  # 1 in the filter's variable
    if x_top <= 1.0 + 1e-12:
        return 1
    return int(np.clip(np.ceil(np.arccosh(_FILTER_GROWTH) / np.arccosh(x_top)), 1,
                       _FILTER_MAX_DEGREE))


def warm_columns(norms: np.ndarray) -> np.ndarray:
    """Which columns of a warm-start block to keep, from their norms once the null space is
    removed (:func:`_init_block`, and the row blocks' warm start): those above ``1e-8`` of
    the largest (and of 1), i.e. not (numerically) in the null space."""
    norms = np.asarray(norms, dtype=np.float64)
    return norms > 1e-8 * max(1.0, float(norms.max(initial=0.0)))


def _rayleigh_ritz(M, Y, U, *, cols: int = 32, out_order=None):
    """Float64 Rayleigh-Ritz of ``M`` on span(U) (Y projected out): ``(mu desc, U)``.

    After float32 Lanczos the span is right to float32 accuracy but the vectors of tightly
    clustered eigenvalues are mixed at that level; one float64 product block and a small
    generalised eigenproblem sort them out. Done by blocks (``cols`` columns of the products,
    ``_ROWS`` rows of the Gram sums) so that besides ``U`` and the float64 result only a few
    columns exist in float64 at a time: at a million rows and 100 patterns the whole-matrix
    version held four 800 MB copies (32 columns: their two blocks stay below the float64
    result that follows them, and each column block re-reads all of ``U``). ``M Y = Y``
    (the null space is invariant), so the projected block's product is ``M U - Y C`` with
    ``C = Y^T U``. ``out_order``: row ``i`` of the result goes to row ``out_order[i]`` (a
    renumbered graph's vectors come back in node order without another copy of them)."""
    from scipy.linalg import eigh as dense_generalized_eigh

    N, k = U.shape
    Y = np.asarray(Y, dtype=np.float64)

    def rows(a, b):
        return U[a:b].astype(np.float64) - Y[a:b] @ C

    C = np.zeros((Y.shape[1], k))
    for a in range(0, N, _ROWS):
        C += Y[a:a + _ROWS].T @ U[a:a + _ROWS].astype(np.float64)
    H, G = np.zeros((k, k)), np.zeros((k, k))
    for a in range(0, N, _ROWS):
        Qa = rows(a, a + _ROWS)
        G += Qa.T @ Qa
    for j in range(0, k, cols):
        Qj = U[:, j:j + cols].astype(np.float64) - Y @ C[:, j:j + cols]
        MQj = _graph_product(M, Qj)
        del Qj
        for a in range(0, N, _ROWS):
            H[:, j:j + cols] += rows(a, a + _ROWS).T @ MQj[a:a + _ROWS]
        del MQj
    mu, V = dense_generalized_eigh((H + H.T) / 2, (G + G.T) / 2)
    mu, V = mu[::-1].copy(), np.ascontiguousarray(V[:, ::-1])
    out = np.empty((N, k), dtype=np.float64)
    for a in range(0, N, _ROWS):
        if out_order is None:
            out[a:a + _ROWS] = rows(a, a + _ROWS) @ V
        else:
            out[out_order[a:a + _ROWS]] = rows(a, a + _ROWS) @ V
    return mu, out


def _init_block(init, N, Y):
    """Warm-start columns as float64, the null space removed (None when nothing is left)."""
    if init is None:
        return None
    X0 = np.asarray(init, dtype=np.float64)
    if X0.ndim != 2 or X0.shape[0] != N:
        raise InputError(f"init: expected shape ({N}, k), got {X0.shape}")
    if not np.isfinite(X0).all():
        raise InputError("init: contains NaN or infinity")
    X0 = X0 - Y @ (Y.T @ X0)
    X0 = X0[:, warm_columns(np.linalg.norm(X0, axis=0))]
    return X0 if X0.shape[1] else None


def laplacian_eigenpairs(A, n: int, *, solver: str = "arpack", tol: float = 1e-6,
                         max_iter: int | None = None, preconditioner: str | None = None,
                         random_state=0, dtype=np.float64,
                         components: tuple[int, np.ndarray] | None = None,
                         init=None, matvec_dtype=None, cutoff=None) -> EigenResult:
    """The ``n`` lowest nontrivial eigenpairs of the normalised Laplacian of ``A``.

    Parameters
    ----------
    A : scipy.sparse matrix or ndarray of shape (n_nodes, n_nodes)
        Symmetric non-negative affinity (diagonal ignored).
    n : int
        Number of nontrivial pairs wanted (the null space is always removed).
    solver : {"arpack", "chebyshev", "lobpcg", "block_lanczos", "eigh"}, default="arpack"
    tol : float, default=1e-6
        Solver tolerance (ARPACK: relative accuracy of Ritz values; LOBPCG and block Lanczos:
        residual norm ``||M u - mu u||`` of each unit eigenvector).
    max_iter : int, optional
        Iteration cap (ARPACK restarts / LOBPCG iterations); solver default when ``None``
        (LOBPCG: 200).
    preconditioner : {None, "amg"}, default=None
        LOBPCG preconditioner.
    random_state : int, Generator or None, default=0
        Seeds the starting vectors.
    dtype : {np.float32, np.float64}, default=np.float64
    components : (int, ndarray of shape (n_nodes,)), optional
        ``graph_components(A)`` when the caller has it already (it is not recomputed and the
        components are not reported here).
    init : array-like of shape (n_nodes, k), optional
        Warm start: approximate eigenvectors (e.g. a previous round's, carried over to these
        nodes with :func:`logosp.grouping.transfer_eigenvectors`). Block Lanczos starts from
        random combinations of them (one per block column), LOBPCG from their first
        ``min(k, n)`` columns, ARPACK (a single-vector method) from their sum, and so does
        the Chebyshev-filtered Lanczos (whose cutoff is the cold one, estimated or
        ``cutoff``: :func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs` says
        why). Components in the null space are dropped.
    matvec_dtype : {None, np.float32, np.float64}, default=None
        Precision of the sparse products and the Krylov basis of ARPACK and block Lanczos,
        and of the Chebyshev filter's products and recurrence (``None``: ``dtype`` for
        ARPACK and the filter, float32 for block Lanczos). The filter's Lanczos basis is
        float32 whatever this; float32 products cannot replace ``dtype``'s there at scale:
        they left the dense bulk's vectors with M-residuals ~1e-2 at a million rows. With
        float32 and ``dtype=float64`` a float64 Rayleigh-Ritz step on the result follows
        (always after the filter).
    cutoff : float, optional
        ``solver="chebyshev"``: eigenvalue of ``M = I - L`` below which the filter damps the
        spectrum (it must leave at least ``n`` eigenvalues above it; one too high is found
        out and lowered). Default: estimated by stochastic Lanczos quadrature
        (:func:`~logosp.grouping.block_eigen.block_spectrum_top_count`) so that about
        ``3 n`` eigenvalues lie above it. A previous round's ``1 - eigenvalues[-1]``, lowered
        a little, is a good value.

    Returns
    -------
    EigenResult

    Warns
    -----
    ConvergenceWarning
        Graph in more components than ``n`` (each constant vector is removed, but the
        ``n`` pairs then describe at most ``n`` components; fewer components are an INFO
        log line, as is a small problem sent to dense ``eigh``); LOBPCG, block Lanczos or
        the filter short (falls back to ARPACK); residuals large after solving.

    Notes
    -----
    Block Lanczos (thick-restarted, Krylov-Schur style, :func:`_block_lanczos`) needs about
    as many operator applications as ARPACK but does its orthogonalisation with matrix-matrix
    products in float32, and it takes a whole block as a warm start.
    Single-vector Lanczos (ARPACK) can miss copies of an *exactly* repeated eigenvalue (e.g.
    two identical components, or the rings of symmetric graphs); LOBPCG and ``eigh`` are block
    methods and do not. kNN graphs of real features have no exact repeats.
    ARPACK's cost grows with ``n`` (the Lanczos basis is re-orthogonalised against
    ``ncv ~ 2n`` vectors) more than with the graph size; LOBPCG without a preconditioner
    stalls on kNN Laplacians whose low end is tightly clustered.
    """
    if solver not in _SOLVERS:
        raise InputError(f"solver: expected one of {_SOLVERS}, got {solver!r}")
    if preconditioner not in (None, "amg"):
        raise InputError(f"preconditioner: expected None or 'amg', got {preconditioner!r}")
    if preconditioner == "amg" and solver == "lobpcg":
        require_pyamg()  # before the Laplacian is built, not after
    rng = check_random_state(random_state)
    dtype = np.dtype(dtype)
    N = A.shape[0]
    n_comp, comp = _checked_components(A, n, components)
    M, sqrt_d = normalized_adjacency(A, dtype=dtype)
    Y = trivial_eigenvectors(sqrt_d, comp)
    used = solver
    if solver != "eigh" and (N < 5 * (n + n_comp) or n + n_comp >= N - 1):
        # the documented route for a small graph, not a failure: nothing to act on
        log.info("small problem (%d nodes for %d eigenpairs): solved with dense eigh "
                 "instead of %s", N, n, solver)
        used = "eigh"
    # (the problem holds the only reference to M: the Chebyshev branch may drop it)
    p = _Problem(A, M, Y, n, tol, max_iter, rng, dtype, _init_block(init, N, Y), comp)
    del M
    if used == "eigh":
        got = _Solved(*_dense_nontrivial(p.M, Y, n, dtype), 1, "eigh")
    elif used == "arpack":
        got = _solve_arpack(p, matvec_dtype)
    elif used == "chebyshev":
        got = _solve_chebyshev(p, matvec_dtype, cutoff)
    elif used == "block_lanczos":
        got = _solve_block_lanczos(p, matvec_dtype)
    else:
        got = _solve_lobpcg(p, preconditioner)
    U = np.asarray(got.U)
    canonical_sign(U)  # in node order: ties go to the first node
    res = _residuals(p.M, U, got.mu) if got.residuals is None else got.residuals
    limit = max(1e-3, 100 * float(tol))
    if (res > limit).any():
        warnings.warn(
            f"{solver}: {int((res > limit).sum())} of {n} eigenpairs have residual "
            f"||Lu - lambda u|| above {limit:g} (max {res.max():.2e}); results may be inexact",
            ConvergenceWarning, stacklevel=2)
    return EigenResult(1.0 - got.mu, U, n_comp, comp, got.solver, res, Y, got.n_iter,
                       got.filter)


def _checked_components(A, n: int, components) -> tuple[int, np.ndarray]:
    """``(n_components, labels)`` of ``A`` (``components`` when the caller has them),
    checked to leave ``n`` nontrivial pairs.

    Components found here are reported: an INFO line, or a
    :class:`~logosp.exceptions.ConvergenceWarning` (at the caller of
    :func:`laplacian_eigenpairs`) when they outnumber the ``n`` pairs asked for. Each
    constant eigenvector is removed exactly whatever their number; but the eigenvectors of a
    disconnected graph can each be taken inside one component, so ``n`` pairs then describe
    at most ``n`` of them.
    """
    N = A.shape[0]
    if components is not None:
        n_comp, comp = components
    else:
        n_comp, comp = graph_components(A)
        if n_comp > 1:
            message = (f"graph is not connected: {n_comp} components; their {n_comp} "
                       "constant eigenvectors are removed")
            if n_comp > n:
                warnings.warn(
                    f"{message}; more components than the n={n} pairs asked for, which "
                    "describe at most n of them (raise n_neighbors for a connected kNN "
                    "graph)", ConvergenceWarning, stacklevel=3)
            else:
                log.info("%s", message)
    n_avail = N - n_comp
    if n < 1 or n > n_avail:
        raise InputError(
            f"n: asked for {n} nontrivial eigenpairs, the graph has {n_avail} "
            f"({N} nodes, {n_comp} components)"
        )
    return n_comp, comp


@dataclass
class _Problem:
    """The operands one :func:`laplacian_eigenpairs` call hands its solver branches.

    Attributes
    ----------
    A : sparse matrix or ndarray of shape (N, N)
        The affinity.
    M : sparse matrix or ndarray of shape (N, N), or None
        ``D^{-1/2} A D^{-1/2}`` in ``dtype``; None while the Chebyshev branch solves in a
        renumbered copy (at a million rows a second graph was the solve's memory peak).
    Y : ndarray of shape (N, n_components), float64
        The null space.
    n, tol, max_iter, rng, dtype
        As :func:`laplacian_eigenpairs` (``rng`` a Generator, ``dtype`` a numpy dtype).
    X0 : ndarray of shape (N, k), float64, or None
        The warm start, null space removed (:func:`_init_block`).
    comp : ndarray of shape (N,), int
        Each node's connected component (the column of ``Y`` it is in).
    """

    A: object
    M: object
    Y: np.ndarray
    n: int
    tol: float
    max_iter: int | None
    rng: np.random.Generator
    dtype: np.dtype
    X0: np.ndarray | None
    comp: np.ndarray


class _Solved(NamedTuple):
    """A solver branch's result: eigenvalues ``mu`` of ``M`` (descending, float64), their
    vectors (N, n), iterations, the solver used after any fallback, the Chebyshev filter's
    info and residuals the branch computed already (None: computed afterwards)."""

    mu: np.ndarray
    U: np.ndarray
    n_iter: int
    solver: str
    filter: dict | None = None
    residuals: np.ndarray | None = None


def _solve_arpack(p: _Problem, matvec_dtype) -> _Solved:
    """``solver="arpack"``: ARPACK in ``matvec_dtype`` (float32 products and basis under
    ``dtype=float64`` are followed by a float64 Rayleigh-Ritz step)."""
    mdtype = p.dtype if matvec_dtype is None else np.dtype(matvec_dtype)
    if mdtype == np.float32 and p.dtype == np.float64:
        mu, U, n_iter = _arpack(p.M.astype(np.float32), p.Y, p.n, p.tol, p.max_iter, p.rng,
                                np.float32, p.X0)
        mu, U = _rayleigh_ritz(p.M, p.Y, U)
    else:
        mu, U, n_iter = _arpack(p.M, p.Y, p.n, p.tol, p.max_iter, p.rng, p.dtype, p.X0)
    return _Solved(mu, U, n_iter, "arpack")


def _filtered_on_one_block(M, Y, comp, n, tol, max_iter, seed, X0, cutoff, order):
    """The filtered Lanczos of the row blocks (:func:`~logosp.grouping.block_eigen.
    filtered_lanczos_eigenpairs`) on one block holding the whole graph: the single
    process's ``solver="chebyshev"`` is its one-block case, with the same arithmetic as on
    many blocks (the products on the filter's threads, :func:`_product_threads`).

    ``M``: the graph in the order of ``order`` (None: node order), whose row ``i`` is node
    ``order[i]``; ``Y``, ``comp`` and ``X0`` in node order. Returns ``(mu, U, info)``, ``U``
    (N, n) in node order and ``M``'s dtype, or ``(None, None, info)`` when every cutoff
    tried failed."""
    from logosp.grouping.block_eigen import LocalExecutor, filtered_lanczos_eigenpairs
    from logosp.grouping.row_block import Basis, RowBlock

    N = M.shape[0]
    n_comp = Y.shape[1]
    rows = np.arange(N) if order is None else order
    comp_r = np.asarray(comp, dtype=np.int64)[rows]
    ynull = np.asarray(Y)[rows, comp_r]
    block = RowBlock.of_graph(M, ynull, comp_r, n_comp, orig=rows,
                              threads=_product_threads() if N >= _REORDER_MIN_NODES else 1)
    warm = None
    if X0 is not None:
        block.basis[Basis.INIT] = np.asarray(X0[rows], dtype=block.dtype)
        warm = Basis.INIT
    mu, info = filtered_lanczos_eigenpairs(LocalExecutor([block]), n, n_avail=N - n_comp,
                                           tol=tol, max_iter=max_iter, seed=seed,
                                           cutoff=cutoff, warm=warm)
    if mu is None:
        return None, None, info
    Ub = block.basis.pop(Basis.U)
    if order is None:
        return mu, Ub, info
    U = np.empty_like(Ub)
    U[order] = Ub
    return mu, U, info


def _solve_chebyshev(p: _Problem, matvec_dtype, cutoff) -> _Solved:
    """``solver="chebyshev"``: the Chebyshev-filtered thick-restart Lanczos
    (:func:`_filtered_on_one_block`), on a renumbered copy of a large graph; ARPACK alone,
    with a warning, when every cutoff tried fails."""
    # The products in the graph's precision under the float32 Lanczos basis: float32
    # products leave the dense bulk's vectors with M-residuals ~1e-2 at a million rows,
    # whatever the tolerance (benchmarks/README.md)
    pdtype = p.dtype if matvec_dtype is None else np.dtype(matvec_dtype)
    order = _locality_order(p.M)
    M = sp.csr_matrix(p.M)
    if order is not None:  # solved in the renumbered graph, results put back in node order
        M = M[order][:, order].tocsr()
        p.M = None  # the node-order copy is remade only if the filter fails (memory peak)
    if M.dtype != pdtype:
        M = M.astype(pdtype)
    seed = int(p.rng.integers(2**31 - 1))
    mu, U, info = _filtered_on_one_block(M, p.Y, p.comp, p.n, p.tol, p.max_iter, seed, p.X0,
                                         cutoff, order)
    del M
    if mu is not None:
        filt = {key: info[key] for key in ("cutoff", "degree", "attempts", "lanczos_steps",
                                           "iterations")}
        return _Solved(mu, U.astype(p.dtype, copy=False), info["products"], "chebyshev",
                       filt, info["residuals"])
    if p.M is None:
        p.M, _ = normalized_adjacency(p.A, dtype=p.dtype)
    mu, U, more = _arpack_fallback(
        f"chebyshev: every cutoff tried left fewer than {p.n} eigenvalues above it; "
        "solved with ARPACK instead", p.M, p.Y, p.n, p.tol, p.max_iter, p.rng, p.dtype, p.X0)
    return _Solved(mu, U, info["products"] + more, "arpack")


def _solve_block_lanczos(p: _Problem, matvec_dtype) -> _Solved:
    """``solver="block_lanczos"``: :func:`_block_lanczos` (float32 basis by default);
    ARPACK from its Ritz vectors, with a warning, when residuals stay above ``tol``."""
    mdtype = np.float32 if matvec_dtype is None else np.dtype(matvec_dtype)
    mu, U, n_iter, _, res = _block_lanczos(p.M, p.Y, p.n, p.tol, p.max_iter, p.rng, mdtype,
                                           X0=p.X0)
    U = U.astype(p.dtype, copy=False)
    if np.all(res <= p.tol):
        return _Solved(mu, U, n_iter, "block_lanczos")
    mu, U, more = _arpack_fallback(
        f"block_lanczos did not reach tol={p.tol:g} in {n_iter} restarts (largest "
        f"residual {res.max():.2e}, {int((res > p.tol).sum())} of {p.n} pairs); falling "
        "back to ARPACK", p.M, p.Y, p.n, p.tol, p.max_iter, p.rng, p.dtype, U)
    return _Solved(mu, U, n_iter + more, "arpack")


def _solve_lobpcg(p: _Problem, preconditioner) -> _Solved:
    """``solver="lobpcg"``: LOBPCG on ``L`` with the null space as constraints (200
    iterations by default); ARPACK, with a warning, when residuals stay above ``10 tol``."""
    A, dtype = p.A, p.dtype
    L = normalized_laplacian(A, dtype=dtype) if sp.issparse(A) else sp.csr_matrix(
        normalized_laplacian(A, dtype=dtype))
    mu, U, n_iter = _lobpcg(L, p.Y, p.n, p.tol, 200 if p.max_iter is None else p.max_iter,
                            p.rng, preconditioner, dtype, p.X0)
    res = _residuals(p.M, U, mu)
    if np.all(res <= max(p.tol, 1e-8) * 10):
        return _Solved(mu, U, n_iter, "lobpcg")
    mu, U, more = _arpack_fallback(
        f"lobpcg did not reach tol={p.tol:g} (largest residual {res.max():.2e}, "
        f"{int((res > p.tol * 10).sum())} of {p.n} pairs); falling back to ARPACK",
        p.M, p.Y, p.n, p.tol, p.max_iter, p.rng, p.dtype, p.X0)
    return _Solved(mu, U, n_iter + more, "arpack")
