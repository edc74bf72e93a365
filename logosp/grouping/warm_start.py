"""Carry a grouping's eigenvectors over to the next round's superpoints (warm starts).

Segmentation rounds regroup the same scenes with slowly changing features and grown
superpoints, so the previous round's patterns are a good starting block for this round's
eigensolver (``GFTGrouper.fit(..., init_eigenvectors=...)``). Superpoints change between rounds
(they merge as they grow, and features are pooled anew), so rows are matched through the points
they hold: each current superpoint takes the point-weighted mean of the previous rows its
points belonged to. Restricting (rows kept) and extending (rows new, left zero) are the two
special cases.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from logosp.exceptions import InputError

__all__ = ["transfer_eigenvectors"]


def transfer_eigenvectors(eigenvectors, previous_rows, current_rows, n_current: int) -> np.ndarray:
    """The previous round's eigenvectors expressed on the current round's rows.

    Parameters
    ----------
    eigenvectors : array-like of shape (n_previous, k)
        The previous fit's ``eigenvectors_`` (rows: its graph rows).
    previous_rows : array-like of shape (n_points,), int
        Row of ``eigenvectors`` that each point belonged to (``-1``: none, e.g. a point
        outside every superpoint or outside the previous graph).
    current_rows : array-like of shape (n_points,), int
        Row of the current feature matrix that each point belongs to (``-1``: none).
    n_current : int
        Rows of the current feature matrix.

    Returns
    -------
    init : ndarray of shape (n_current, k), float64
        Row ``j``: the mean of the previous rows of the points of current row ``j``, weighted
        by point counts; zero where no point carries over.

    Examples
    --------
    >>> import numpy as np
    >>> U = np.array([[1.0], [3.0], [5.0]])
    >>> prev = np.array([0, 0, 1, 2, 2, -1])   # six points, three previous superpoints
    >>> cur = np.array([0, 0, 0, 1, 1, 2])     # merged: rows 0+1 -> 0, 2 -> 1, new row 2
    >>> transfer_eigenvectors(U, prev, cur, 3).ravel().round(4).tolist()
    [1.6667, 5.0, 0.0]
    """
    U = np.asarray(eigenvectors, dtype=np.float64)
    prev = np.asarray(previous_rows).reshape(-1)
    cur = np.asarray(current_rows).reshape(-1)
    if U.ndim != 2:
        raise InputError(f"eigenvectors: expected a 2-D array (n_previous, k), got {U.shape}")
    if prev.shape != cur.shape:
        raise InputError(
            f"previous_rows/current_rows: one entry per point in both, got {prev.shape} and "
            f"{cur.shape}")
    for name, r, hi in (("previous_rows", prev, U.shape[0]), ("current_rows", cur, n_current)):
        if r.dtype.kind not in "iu":
            raise InputError(f"{name}: expected integer row numbers, got dtype {r.dtype}")
        if r.size and (r.max() >= hi or r.min() < -1):
            raise InputError(f"{name}: row numbers must lie in [-1, {hi}), got "
                             f"[{int(r.min())}, {int(r.max())}]")
    both = (prev >= 0) & (cur >= 0)
    P = sp.csr_matrix((np.ones(int(both.sum())), (cur[both], prev[both])),
                      shape=(int(n_current), U.shape[0]))
    P.sum_duplicates()
    counts = np.asarray(P.sum(axis=1)).ravel()
    P = sp.diags(np.where(counts > 0, 1.0 / np.maximum(counts, 1), 0.0)) @ P
    return np.asarray(P @ U)
