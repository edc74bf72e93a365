"""Synthetic unit-feature mixtures for tests and benchmarks of the grouper."""

from __future__ import annotations

import numpy as np

from logosp.exceptions import InputError
from logosp.utils import check_random_state

__all__ = ["make_unit_mixture"]


def make_unit_mixture(n_samples: int, n_features: int = 384, n_clusters: int = 20, *,
                      noise: float = 0.15, random_state=0,
                      dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Unit feature vectors around random unit centres, the grouper's reference workload.

    Each sample is a random centre plus isotropic Gaussian noise of standard deviation
    ``noise`` per dimension, renormalised to unit length (at ``noise=0.05`` and 384 dimensions
    the clusters separate completely; at 0.15 the noise norm is ~3x the centre's).

    Parameters
    ----------
    n_samples : int
    n_features : int, default=384
    n_clusters : int, default=20
    noise : float, default=0.15
    random_state : int, Generator or None, default=0
    dtype : numpy dtype, default=np.float32

    Returns
    -------
    X : ndarray of shape (n_samples, n_features), dtype ``dtype``
        Unit rows.
    y : ndarray of shape (n_samples,), dtype int64
        Mixture component of each row.

    Examples
    --------
    >>> X, y = make_unit_mixture(50, 16, 3)
    >>> X.shape, y.shape, bool(np.allclose(np.linalg.norm(X, axis=1), 1, atol=1e-5))
    ((50, 16), (50,), True)
    """
    if n_samples < 1 or n_features < 1 or n_clusters < 1:
        raise InputError(
            f"make_unit_mixture: n_samples, n_features and n_clusters must be >= 1, got "
            f"{n_samples}, {n_features}, {n_clusters}"
        )
    rng = check_random_state(random_state)
    centres = rng.standard_normal((n_clusters, n_features))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    y = rng.integers(0, n_clusters, size=n_samples)
    X = np.empty((n_samples, n_features), dtype=dtype)
    step = 65536
    for s in range(0, n_samples, step):
        e = min(s + step, n_samples)
        b = centres[y[s:e]] + noise * rng.standard_normal((e - s, n_features))
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        X[s:e] = b
    return X, y.astype(np.int64)
