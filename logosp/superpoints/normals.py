"""Surface normals and curvature by PCA of each point's neighbourhood (as PCL's
``NormalEstimation``), fully vectorised.

The normal is the eigenvector of the smallest eigenvalue of the neighbourhood covariance; the
curvature ("surface variation") is ``l0 / (l0 + l1 + l2)``, between 0 (a plane) and 1/3
(isotropic). Normals are flipped towards a viewpoint so that neighbouring normals agree in sign.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from logosp.exceptions import InputError
from logosp.superpoints._common import check_int, check_positive, check_xyz

__all__ = ["estimate_normals"]


def _moments_from_pairs(n: int, i: np.ndarray, j: np.ndarray, xyz: np.ndarray):
    """Neighbour count, sum of offsets and sum of offset outer products per point, from an
    undirected pair list (each pair counted for both ends, plus the point itself)."""
    d = xyz[j] - xyz[i]
    rows = np.concatenate([i, j])
    dd = np.concatenate([d, -d])
    count = np.bincount(rows, minlength=n).astype(np.float64) + 1.0  # + the point itself
    s = np.stack([np.bincount(rows, weights=dd[:, a], minlength=n) for a in range(3)], axis=1)
    ss = np.empty((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            v = np.bincount(rows, weights=dd[:, a] * dd[:, b], minlength=n)
            ss[:, a, b] = v
            ss[:, b, a] = v
    return count, s, ss


def estimate_normals(xyz, *, radius: float | None = None, n_neighbors: int | None = None,
                     viewpoint=(0.0, 0.0, 0.0)):
    """Per-point normals and curvature from the covariance of a radius or kNN neighbourhood.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates (any unit; ``radius`` is in the same unit).
    radius : float, optional
        Neighbourhood radius (the authors: 3 voxel units at 5 cm). Exactly one of ``radius``
        and ``n_neighbors`` must be given.
    n_neighbors : int, optional
        Neighbourhood size including the point itself (>= 3).
    viewpoint : array-like of shape (3,) or None, default=(0, 0, 0)
        Normals are flipped to face this point (PCL's ``flipNormalTowardsViewpoint``), so
        that neighbouring normals agree in sign. ``None`` leaves the signs as the solver gives.

    Returns
    -------
    normals : ndarray of shape (n_points, 3), dtype float32
        Unit normals; NaN rows where the neighbourhood has fewer than 3 points or is
        degenerate (all neighbours identical), as PCL does.
    curvature : ndarray of shape (n_points,), dtype float32
        Surface variation in [0, 1/3]; NaN where the normal is NaN. Colinear neighbourhoods
        give a normal perpendicular to the line (its sign and in-plane direction arbitrary).

    Examples
    --------
    >>> import numpy as np
    >>> g = np.stack(np.meshgrid(np.arange(10.), np.arange(10.)), -1).reshape(-1, 2)
    >>> xyz = np.c_[g, np.zeros(100)]
    >>> n, c = estimate_normals(xyz, radius=1.5, viewpoint=(0, 0, 5))
    >>> bool(np.allclose(n, [0, 0, 1], atol=1e-6)), float(c.max()) < 1e-9
    (True, True)
    """
    xyz = check_xyz(xyz)
    n = xyz.shape[0]
    if (radius is None) == (n_neighbors is None):
        raise InputError("estimate_normals: give exactly one of radius= and n_neighbors=")
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    # Work relative to the centroid: the covariance is translation invariant and this keeps
    # float rounding small for georeferenced coordinates.
    centre = xyz.mean(axis=0)
    xyz = xyz - centre
    tree = cKDTree(xyz)
    if radius is not None:
        radius = check_positive("radius", radius)
        pairs = tree.query_pairs(radius, output_type="ndarray")
        count, s, ss = _moments_from_pairs(n, pairs[:, 0], pairs[:, 1], xyz)
    else:
        k = check_int("n_neighbors", n_neighbors, minimum=3)
        k = min(k, n)
        _, idx = tree.query(xyz, k=k)
        idx = idx.reshape(n, k)
        d = xyz[idx] - xyz[:, None, :]
        count = np.full(n, float(k))
        s = d.sum(axis=1)
        ss = np.einsum("nki,nkj->nij", d, d)
    mean = s / count[:, None]
    cov = ss / count[:, None, None] - mean[:, :, None] * mean[:, None, :]
    evals, evecs = np.linalg.eigh(cov)
    normals = evecs[:, :, 0].copy()
    evals = np.clip(evals, 0.0, None)
    total = evals.sum(axis=1)
    scale = np.maximum(np.abs(xyz).max(), 1.0)
    bad = (count < 3) | (total <= (1e-12 * scale) ** 2)
    curvature = np.where(bad, np.nan, evals[:, 0] / np.where(bad, 1.0, total))
    normals[bad] = np.nan
    if viewpoint is not None:
        vp = np.asarray(viewpoint, dtype=np.float64).reshape(-1)
        if vp.shape != (3,) or not np.all(np.isfinite(vp)):
            raise InputError(f"viewpoint: expected 3 finite numbers or None, got {viewpoint!r}")
        # xyz was centred: move the viewpoint with it.
        flip = np.einsum("ni,ni->n", normals, (vp - centre) - xyz) < 0
        normals[flip] *= -1.0
    return normals.astype(np.float32), curvature.astype(np.float32)
