"""Bottom-up superpoint growing (LogoSP step 4, from GrowSP): per scene, average the current
per-point features over each superpoint, L2-normalise, and K-means the superpoints into fewer,
larger ones; repeat each round down to the final count.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from sklearn.cluster import KMeans

from logosp.exceptions import InputError
from logosp.superpoints._common import check_ids, check_int, relabel
from logosp.utils.random import check_random_state

__all__ = ["grow_superpoints", "growing_schedule", "superpoint_means"]


def superpoint_means(ids, features, *, normalize: bool = True) -> np.ndarray:
    """Mean feature of every superpoint.

    Parameters
    ----------
    ids : array-like of shape (n_points,)
        Superpoint ids, -1 for dropped points (ignored).
    features : array-like of shape (n_points, n_features)
    normalize : bool, default=True
        L2-normalise each mean (zero means stay zero).

    Returns
    -------
    ndarray of shape (max(ids) + 1, n_features), dtype float32
        Rows of ids without points are zero.
    """
    ids = check_ids(ids)
    feats = _check_features(features, ids.shape[0])
    valid = ids >= 0
    n_sp = int(ids[valid].max()) + 1 if valid.any() else 0
    rows = ids[valid]
    onehot = csr_matrix((np.ones(rows.size), (rows, np.nonzero(valid)[0])),
                        shape=(n_sp, ids.shape[0]))
    sums = onehot @ feats.astype(np.float64)
    counts = np.bincount(rows, minlength=n_sp).astype(np.float64)
    means = sums / np.maximum(counts, 1.0)[:, None]
    if normalize:
        norm = np.linalg.norm(means, axis=1, keepdims=True)
        means = np.where(norm > 0, means / np.where(norm > 0, norm, 1.0), 0.0)
    return means.astype(np.float32)


def _check_features(features, n_points: int) -> np.ndarray:
    feats = np.asarray(features)
    if feats.ndim != 2 or feats.shape[0] != n_points:
        raise InputError(f"features: expected shape ({n_points}, n_features) to match ids, "
                         f"got {feats.shape}")
    if feats.dtype.kind not in "fiu":
        raise InputError(f"features: expected a numeric array, got dtype {feats.dtype}")
    if not np.all(np.isfinite(feats)):
        raise InputError("features: has NaN/inf values")
    return feats


def grow_superpoints(ids, features, n_superpoints: int, random_state=0, *, n_init: int = 5,
                     normalize: bool = True) -> np.ndarray:
    """Merge superpoints into ``n_superpoints`` larger ones by K-means of their mean features.

    Parameters
    ----------
    ids : array-like of shape (n_points,)
        Current superpoints, -1 for dropped points (they stay dropped).
    features : array-like of shape (n_points, n_features)
        Per-point features (e.g. the distilled 384-d features).
    n_superpoints : int
        Target count; a scene with fewer superpoints keeps them all, as the authors do.
    random_state : None, int or Generator, default=0
        Seeds K-means (the authors: ``random_state=0``).
    n_init : int, default=5
        K-means restarts (the authors: 5).
    normalize : bool, default=True
        L2-normalise the mean features before clustering (the paper).

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        Contiguous from 0, at most ``n_superpoints`` values; -1 kept.

    Examples
    --------
    >>> import numpy as np
    >>> ids = np.repeat(np.arange(6), 10)
    >>> f = np.repeat(np.eye(3)[[0, 0, 1, 1, 2, 2]], 10, axis=0)
    >>> new = grow_superpoints(ids, f, 3, random_state=0)
    >>> int(new.max()) + 1, bool((new[:20] == new[0]).all())
    (3, True)
    """
    ids = check_ids(ids)
    feats = _check_features(features, ids.shape[0])
    n_superpoints = check_int("n_superpoints", n_superpoints, minimum=1)
    n_init = check_int("n_init", n_init, minimum=1)
    ids = relabel(ids)
    valid = ids >= 0
    n_sp = int(ids[valid].max()) + 1 if valid.any() else 0
    if n_sp <= n_superpoints:
        return ids
    means = superpoint_means(ids, feats, normalize=normalize)
    rng = check_random_state(random_state)
    seed = int(rng.integers(0, 2**31 - 1)) if not isinstance(random_state, (int, np.integer)) \
        else int(random_state)
    km = KMeans(n_clusters=n_superpoints, n_init=n_init, random_state=seed)
    sp_label = km.fit_predict(means.astype(np.float64))
    out = np.full(ids.shape, -1, dtype=np.int64)
    out[valid] = sp_label[ids[valid]]
    return relabel(out)


def growing_schedule(start: int = 80, end: int = 40, n_rounds: int = 5) -> list:
    """Superpoint counts of the growing rounds, evenly from ``start`` to ``end``.

    The paper: 80 -> 40 over 5 rounds, i.e. ``[80, 70, 60, 50, 40]``.

    Examples
    --------
    >>> growing_schedule()
    [80, 70, 60, 50, 40]
    """
    start = check_int("start", start, minimum=1)
    end = check_int("end", end, minimum=1)
    n_rounds = check_int("n_rounds", n_rounds, minimum=1)
    if end > start:
        raise InputError(f"end: the growing only merges, so end ({end}) must be <= start "
                         f"({start})")
    if n_rounds == 1:
        return [end]
    return [round(start + (end - start) * r / (n_rounds - 1)) for r in range(n_rounds)]
