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
  ``"lobpcg"``
      ``scipy.sparse.linalg.lobpcg`` on ``L`` with ``Y`` as constraints, optionally
      preconditioned by a pyamg smoothed-aggregation hierarchy (``preconditioner="amg"``).
      Fallback: if the residuals stay above ``tol`` after ``max_iter`` iterations, a
      :class:`~logosp.exceptions.ConvergenceWarning` is issued and ARPACK is run instead.
  ``"eigh"``
      dense ``eigh``; also the documented fallback of the other two when the problem is small
      (``n_nodes < 5 * (n + n_components)``), which warns.

Signs: every returned eigenvector is flipped so that its entry of largest absolute value is
positive (the first such entry on ties), :func:`canonical_sign`; the grouping depends on signs.
"""

from __future__ import annotations

import warnings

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

__all__ = ["EigenResult", "canonical_sign", "dense_eigh", "laplacian_eigenpairs"]

_SOLVERS = ("arpack", "lobpcg", "eigh")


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
    """

    def __init__(self, eigenvalues, eigenvectors, n_components, component_labels, solver,
                 residuals, null_space, n_iter=1):
        self.eigenvalues = eigenvalues
        self.eigenvectors = eigenvectors
        self.n_components = n_components
        self.component_labels = component_labels
        self.solver = solver
        self.residuals = residuals
        self.null_space = null_space
        self.n_iter = n_iter


def _residuals(M, U, mu) -> np.ndarray:
    R = M @ U - U * mu[None, :]
    return np.linalg.norm(R, axis=0)


def _dense_nontrivial(M, Y, n, dtype):
    """Lowest ``n`` nontrivial pairs via dense eigh of the deflated adjacency."""
    Md = M.toarray() if sp.issparse(M) else np.array(M)
    Md = Md.astype(np.float64) - 2.0 * (Y @ Y.T)
    mu, U = dense_eigh(Md, dtype=dtype)
    mu, U = mu[::-1][:n], U[:, ::-1][:, :n]
    return mu.astype(np.float64), np.ascontiguousarray(U)


def _arpack(M, Y, n, tol, max_iter, rng, dtype):
    from scipy.sparse.linalg import LinearOperator, eigsh

    N = M.shape[0]
    Yd = Y.astype(dtype)

    count = [0]

    def matvec(x):
        x = np.asarray(x).reshape(N, -1)
        count[0] += x.shape[1]
        return M @ x - 2.0 * (Yd @ (Yd.T @ x))

    op = LinearOperator((N, N), matvec=matvec, matmat=matvec, dtype=dtype)
    v0 = rng.uniform(-1.0, 1.0, N)
    v0 -= Y @ (Y.T @ v0)
    ncv = min(N, max(2 * n + 1, n + 32))
    mu, U = eigsh(op, k=n, which="LA", v0=v0.astype(dtype), tol=tol, ncv=ncv,
                  maxiter=max_iter)
    order = np.argsort(-mu, kind="stable")
    return mu[order].astype(np.float64), np.ascontiguousarray(U[:, order]), count[0]


def _amg_preconditioner(L):
    try:
        from pyamg import smoothed_aggregation_solver
    except ImportError as exc:  # pragma: no cover - pyamg is a declared dependency
        raise ImportError("preconditioner='amg' needs pyamg: pip install pyamg") from exc
    # As scikit-learn's spectral embedding: a tiny diagonal shift makes L positive definite
    # for the multigrid setup without changing the eigenvectors it helps to find.
    shifted = (L + 1e-5 * sp.eye(L.shape[0], format="csr")).tocsr()
    return smoothed_aggregation_solver(shifted).aspreconditioner()


def _lobpcg(L, Y, n, tol, max_iter, rng, preconditioner, dtype):
    from scipy.sparse.linalg import lobpcg

    N = L.shape[0]
    X0 = rng.standard_normal((N, n)).astype(dtype)
    Mp = _amg_preconditioner(L) if preconditioner == "amg" else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # we judge convergence ourselves
        lam, U, history = lobpcg(L, X0, Y=Y.astype(dtype), M=Mp, tol=tol, maxiter=max_iter,
                                 largest=False, retLambdaHistory=True)
    order = np.argsort(lam, kind="stable")
    return (1.0 - lam[order].astype(np.float64), np.ascontiguousarray(U[:, order]),
            max(1, len(history) - 1))


def laplacian_eigenpairs(A, n: int, *, solver: str = "arpack", tol: float = 1e-6,
                         max_iter: int | None = None, preconditioner: str | None = None,
                         random_state=0, dtype=np.float64,
                         components: tuple[int, np.ndarray] | None = None) -> EigenResult:
    """The ``n`` lowest nontrivial eigenpairs of the normalised Laplacian of ``A``.

    Parameters
    ----------
    A : scipy.sparse matrix or ndarray of shape (n_nodes, n_nodes)
        Symmetric non-negative affinity (diagonal ignored).
    n : int
        Number of nontrivial pairs wanted (the null space is always removed).
    solver : {"arpack", "lobpcg", "eigh"}, default="arpack"
    tol : float, default=1e-6
        Solver tolerance (ARPACK: relative accuracy of Ritz values; LOBPCG: residual norm).
    max_iter : int, optional
        Iteration cap (ARPACK restarts / LOBPCG iterations); solver default when ``None``
        (LOBPCG: 200).
    preconditioner : {None, "amg"}, default=None
        LOBPCG preconditioner.
    random_state : int, Generator or None, default=0
        Seeds the starting vectors.
    dtype : {np.float32, np.float64}, default=np.float64
    components : (int, ndarray of shape (n_nodes,)), optional
        ``graph_components(A)`` when the caller has it already (it is not recomputed and no
        disconnection warning is issued here).

    Returns
    -------
    EigenResult

    Warns
    -----
    ConvergenceWarning
        Graph not connected (components removed); small problem sent to dense ``eigh``;
        LOBPCG short of ``tol`` (falls back to ARPACK); residuals large after solving.

    Notes
    -----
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
    rng = check_random_state(random_state)
    dtype = np.dtype(dtype)
    N = A.shape[0]
    if components is not None:
        n_comp, comp = components
    else:
        n_comp, comp = graph_components(A)
    if n_comp > 1 and components is None:
        warnings.warn(
            f"graph is not connected: {n_comp} components; their {n_comp} constant "
            "eigenvectors are removed (raise n_neighbors for a connected kNN graph)",
            ConvergenceWarning, stacklevel=2)
    n_avail = N - n_comp
    if n < 1 or n > n_avail:
        raise InputError(
            f"n: asked for {n} nontrivial eigenpairs, the graph has {n_avail} "
            f"({N} nodes, {n_comp} components)"
        )
    M, sqrt_d = normalized_adjacency(A, dtype=dtype)
    Y = trivial_eigenvectors(sqrt_d, comp)
    used = solver
    if solver != "eigh" and (N < 5 * (n + n_comp) or n + n_comp >= N - 1):
        warnings.warn(
            f"small problem ({N} nodes for {n} eigenpairs): solved with dense eigh instead "
            f"of {solver}", ConvergenceWarning, stacklevel=2)
        used = "eigh"
    n_iter = 1
    if used == "eigh":
        mu, U = _dense_nontrivial(M, Y, n, dtype)
    elif used == "arpack":
        mu, U, n_iter = _arpack(M, Y, n, tol, max_iter, rng, dtype)
    else:
        L = normalized_laplacian(A, dtype=dtype) if sp.issparse(A) else sp.csr_matrix(
            normalized_laplacian(A, dtype=dtype))
        mu, U, n_iter = _lobpcg(L, Y, n, tol, 200 if max_iter is None else max_iter, rng,
                                preconditioner, dtype)
        res = _residuals(M, U, mu)
        if not np.all(res <= max(tol, 1e-8) * 10):
            warnings.warn(
                f"lobpcg did not reach tol={tol:g} (largest residual {res.max():.2e}, "
                f"{int((res > tol * 10).sum())} of {n} pairs); falling back to ARPACK",
                ConvergenceWarning, stacklevel=2)
            mu, U, more = _arpack(M, Y, n, tol, max_iter, rng, dtype)
            n_iter += more
            used = "arpack"
    U = np.asarray(U)
    canonical_sign(U)
    res = _residuals(M, U, mu)
    limit = max(1e-3, 100 * float(tol))
    if (res > limit).any():
        warnings.warn(
            f"{solver}: {int((res > limit).sum())} of {n} eigenpairs have residual "
            f"||Lu - lambda u|| above {limit:g} (max {res.max():.2e}); results may be inexact",
            ConvergenceWarning, stacklevel=2)
    return EigenResult(1.0 - mu, U, n_comp, comp, used, res, Y, n_iter)
