"""Seeded K-means: scikit-learn (exact reproduction; subsampled fit at scale) or faiss.

The authors call ``sklearn.cluster.KMeans(n_clusters, random_state=0)`` under scikit-learn
1.3, whose default was ``n_init=10`` (k-means++ init, Lloyd iterations, tol 1e-4, 300 iterations);
``backend="sklearn"`` with ``n_init=10`` and ``random_state=0`` is exactly that call.
Above ``max_fit_samples`` rows the scikit-learn backend fits on a seeded random subsample of
that many rows and assigns every row to its nearest centroid (what ``"auto"`` does at scale).
``backend="faiss"`` runs ``faiss.Kmeans`` (``nredo=n_init`` restarts from random
initialisations, trained on at most 256 points per centroid, faiss's default) and assigns every
row: fast, but much poorer than the subsampled scikit-learn fit on the grouper's spectral
embedding at scale (its few restarts from random points settle in poor minima of the
tightly packed class clusters; benchmarks/README.md), so it is never chosen automatically.
"""

from __future__ import annotations


import numpy as np

from logosp.exceptions import InputError
from logosp.utils import int_seed

__all__ = ["kmeans"]


def kmeans(X: np.ndarray, n_clusters: int, *, n_init: int = 10, max_iter: int = 300,
           backend: str = "auto", sample_weight: np.ndarray | None = None, random_state=0,
           max_fit_samples: int | None = 100_000) -> tuple[np.ndarray, np.ndarray]:
    """K-means of the rows of ``X``.

    Parameters
    ----------
    X : ndarray of shape (n_samples, n_features)
    n_clusters : int
    n_init : int, default=10
        Restarts (the best inertia wins).
    max_iter : int, default=300
        Lloyd iterations per restart (faiss: ``niter``, capped at 50).
    backend : {"auto", "sklearn", "faiss"}, default="auto"
        ``"auto"`` is ``"sklearn"``.
    sample_weight : ndarray of shape (n_samples,), optional
        Row weights (scikit-learn backend only).
    random_state : int, Generator or None, default=0
        An int is handed to the backend as is (``KMeans(random_state=0)`` reproduces the
        authors); a generator is drawn from once.
    max_fit_samples : int or None, default=100000
        scikit-learn backend: fit on a random subsample of this many rows when there are more,
        then assign all rows (``None``: always fit on all rows).

    Returns
    -------
    labels : ndarray of shape (n_samples,), dtype int64
        The backend's cluster numbers, in ``[0, n_clusters)``.
    centers : ndarray of shape (n_clusters, n_features), dtype float32 or float64
    """
    if backend not in ("auto", "sklearn", "faiss"):
        raise InputError(f"backend: expected 'auto', 'sklearn' or 'faiss', got {backend!r}")
    n = X.shape[0]
    if n_clusters > n:
        raise InputError(f"n_clusters: {n_clusters} clusters asked of only {n} rows")
    seed = int_seed(random_state)
    if backend == "auto":
        backend = "sklearn"
    if backend == "faiss" and sample_weight is not None:
        raise InputError("sample_weight: not supported by the faiss K-means backend")
    if backend == "sklearn":
        from sklearn.cluster import KMeans

        km = KMeans(n_clusters=n_clusters, n_init=n_init, max_iter=max_iter,
                    random_state=seed, algorithm="lloyd")
        if max_fit_samples is None or n <= max_fit_samples:
            labels = km.fit_predict(X, sample_weight=sample_weight)
            return labels.astype(np.int64), km.cluster_centers_
        fit_rows = np.sort(np.random.default_rng(seed).choice(n, max_fit_samples, replace=False))
        km.fit(X[fit_rows], sample_weight=None if sample_weight is None
               else sample_weight[fit_rows])
        labels = np.empty(n, dtype=np.int64)
        C = km.cluster_centers_.astype(X.dtype)
        cn = np.einsum("ij,ij->i", C, C)
        for s in range(0, n, 65536):
            b = X[s:s + 65536]
            labels[s:s + 65536] = (cn[None, :] - 2.0 * (b @ C.T)).argmin(axis=1)
        return labels, km.cluster_centers_
    import faiss

    Xf = np.ascontiguousarray(X, dtype=np.float32)
    km = faiss.Kmeans(Xf.shape[1], n_clusters, niter=min(int(max_iter), 50), nredo=int(n_init),
                      seed=seed % (2**31 - 1), verbose=False)
    km.train(Xf)
    _, labels = km.index.search(Xf, 1)
    return labels.ravel().astype(np.int64), km.centroids.copy()
