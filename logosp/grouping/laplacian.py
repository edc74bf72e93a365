"""Affinities and the symmetric normalised graph Laplacian.

The Laplacian is ``L = I - D^{-1/2} A D^{-1/2}`` on the affinity ``A`` with its diagonal
ignored, exactly as ``scipy.sparse.csgraph.laplacian(A, normed=True)`` (which the authors call):
self-loops take no part in the degrees, and a node of zero degree gets a zero row and column
(``L_ii = 0``) instead of a division by zero.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from logosp.exceptions import InputError

__all__ = [
    "dense_affinity",
    "graph_components",
    "normalized_adjacency",
    "normalized_laplacian",
    "trivial_eigenvectors",
]


def dense_affinity(X: np.ndarray, gamma: float, *, dtype=np.float64,
                   block: int = 4096) -> np.ndarray:
    """Dense affinity ``A_ij = exp(-gamma * ||x_i - x_j||_2)`` with a zero diagonal.

    Parameters
    ----------
    X : ndarray of shape (n_samples, n_features)
        Rows (the grouper passes L2-normalised ones).
    gamma : float
        Kernel rate: the paper's gamma = 1; the authors' code uses ``1 / n_features``.
    dtype : {np.float32, np.float64}, default=np.float64
        Precision of the distances and of the result.

    Returns
    -------
    A : ndarray of shape (n_samples, n_samples), dtype ``dtype``
        Symmetric, zero diagonal.
    """
    import torch

    if X.ndim != 2:
        raise InputError(f"X: expected a 2-D array, got shape {X.shape}")
    tdtype = torch.float64 if np.dtype(dtype) == np.float64 else torch.float32
    n = X.shape[0]
    A = np.empty((n, n), dtype=dtype)
    with torch.no_grad():
        xt = torch.from_numpy(np.ascontiguousarray(X)).to(tdtype)
        for s in range(0, n, block):
            # torch.cdist as the authors do; its matmul form is accurate enough at unit norm
            # in float64, and float32 reproduces their GPU numbers.
            d = torch.cdist(xt[s:s + block], xt, p=2)
            A[s:s + block] = torch.exp(-float(gamma) * d).numpy()
    np.fill_diagonal(A, 0.0)
    return A


def _degrees(A) -> np.ndarray:
    if sp.issparse(A):
        d = np.asarray(A.sum(axis=1)).ravel() - A.diagonal()
    else:
        d = A.sum(axis=1) - np.diag(A)
    return d.astype(np.float64)


def normalized_adjacency(A, *, dtype=None):
    """``D^{-1/2} A D^{-1/2}`` (diagonal ignored) and ``d^{1/2}``.

    Parameters
    ----------
    A : ndarray or scipy.sparse matrix of shape (n, n)
        Symmetric non-negative affinity.
    dtype : numpy dtype, optional
        Output dtype (default: that of ``A``).

    Returns
    -------
    M : same kind as ``A``, shape (n, n)
        Zero diagonal; eigenvalues in [-1, 1]. ``L = I - M`` on nodes of nonzero degree.
    sqrt_degree : ndarray of shape (n,), dtype float64
        Square roots of the degrees (0 for isolated nodes).
    """
    _check_square(A)
    d = _degrees(A)
    if (d < 0).any():
        raise InputError("A: negative degrees; affinities must be non-negative")
    sqrt_d = np.sqrt(d)
    inv = np.where(sqrt_d > 0, 1.0 / np.where(sqrt_d > 0, sqrt_d, 1.0), 0.0)
    out_dtype = np.dtype(dtype) if dtype is not None else A.dtype
    if sp.issparse(A):
        # Entry by entry (a_ij inv_i) inv_j on the CSR arrays, diagonal and explicit zeros
        # dropped: the same values as D^-1/2 A D^-1/2 by sparse products, without their
        # copies and index rebuilds (benchmarks/README.md, the million-row changes).
        A = sp.csr_matrix(A)
        if not A.has_canonical_format:
            A = A.copy()
            A.sum_duplicates()
        n = A.shape[0]
        rows = np.repeat(np.arange(n, dtype=A.indices.dtype), np.diff(A.indptr))
        keep = (rows != A.indices) & (A.data != 0)
        data = (A.data * inv[rows]) * inv[A.indices]
        if keep.all():
            indices, indptr = A.indices.copy(), A.indptr.copy()
        else:
            data, indices = data[keep], A.indices[keep]
            indptr = np.zeros(n + 1, dtype=A.indptr.dtype)
            np.cumsum(np.bincount(rows[keep], minlength=n), out=indptr[1:])
        M = sp.csr_matrix((data.astype(out_dtype, copy=False), indices, indptr), shape=A.shape)
        M.has_sorted_indices = True  # a canonical CSR's rows, filtered, stay sorted
    else:
        M = np.array(A, dtype=out_dtype, copy=True)
        np.fill_diagonal(M, 0.0)
        invc = inv.astype(out_dtype)
        M *= invc[:, None]
        M *= invc[None, :]
    return M, sqrt_d


def normalized_laplacian(A, *, dtype=None):
    """``L = I - D^{-1/2} A D^{-1/2}``, as ``scipy.sparse.csgraph.laplacian(A, normed=True)``.

    Parameters
    ----------
    A : ndarray or scipy.sparse matrix of shape (n, n)
    dtype : numpy dtype, optional

    Returns
    -------
    L : same kind as ``A``, shape (n, n)
        Symmetric, unit diagonal (zero for isolated nodes), eigenvalues in [0, 2].

    Examples
    --------
    >>> import numpy as np
    >>> A = np.array([[0., 1.], [1., 0.]])
    >>> normalized_laplacian(A)
    array([[ 1., -1.],
           [-1.,  1.]])
    """
    M, sqrt_d = normalized_adjacency(A, dtype=dtype)
    diag = (sqrt_d > 0).astype(M.dtype)
    if sp.issparse(M):
        return (sp.diags(diag) - M).tocsr()
    L = -M
    L[np.diag_indices_from(L)] += diag
    return L


def graph_components(A) -> tuple[int, np.ndarray]:
    """Connected components of the graph with affinity ``A``: ``(n_components, labels)``."""
    _check_square(A)
    G = A if sp.issparse(A) else sp.csr_matrix(A)
    n, labels = connected_components(G, directed=False)
    return int(n), labels.astype(np.int64)


def trivial_eigenvectors(sqrt_degree: np.ndarray, component_labels: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the null space of ``L``: one vector per connected component.

    On component ``c`` the vector is ``d^{1/2}`` restricted to ``c`` and normalised (for an
    isolated node, the indicator of that node). These are the "constant" patterns the grouper
    removes.

    Returns
    -------
    Y : ndarray of shape (n, n_components), dtype float64
    """
    n = sqrt_degree.shape[0]
    n_comp = int(component_labels.max()) + 1 if n else 0
    Y = np.zeros((n, n_comp))
    v = np.where(sqrt_degree > 0, sqrt_degree, 1.0)
    Y[np.arange(n), component_labels] = v
    Y /= np.linalg.norm(Y, axis=0, keepdims=True)
    return Y


def _check_square(A) -> None:
    shape = A.shape
    if len(shape) != 2 or shape[0] != shape[1]:
        raise InputError(f"A: must be square, got {shape}")
