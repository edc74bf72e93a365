"""Outdoor superpoints (nuScenes, SemanticKITTI): a RANSAC ground plane becomes one superpoint and
the rest is cut by Euclidean clustering, as the authors' scripts do with Open3D
(``segment_plane(distance_threshold=0.1, ransac_n=3, num_iterations=1000)`` then
``cluster_dbscan(eps=0.2, min_points=1)``, i.e. connected components of the 0.2 m radius graph).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from logosp.superpoints._common import check_int, check_positive, check_xyz
from logosp.utils.random import check_random_state

__all__ = ["euclidean_clusters", "ground_and_clusters", "ransac_plane"]

_CHUNK = 64  # hypotheses scored at once: bounds memory at _CHUNK x n_score floats


def ransac_plane(xyz, *, distance_threshold: float = 0.1, n_iterations: int = 1000,
                 max_tilt: float | None = None, n_score: int = 20000, random_state=None):
    """The plane with the most inliers among random 3-point hypotheses (Open3D's
    ``segment_plane``), vectorised.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
    distance_threshold : float, default=0.1
        Inlier distance to the plane (authors: 0.1 m).
    n_iterations : int, default=1000
        Hypotheses drawn (authors: 1000).
    max_tilt : float, optional
        When given, only planes whose normal is within this many degrees of +z are
        hypotheses (a ground prior for a level sensor; the authors use none).
    n_score : int, default=20000
        Hypotheses are ranked on a random subset of this many points (exact when the cloud is
        smaller); the winner's inliers are then taken over all points.
    random_state : None, int or Generator
        Seeds the hypotheses.

    Returns
    -------
    inliers : ndarray of shape (n_points,), dtype bool
        All False when no valid hypothesis exists (fewer than 3 points, all colinear).
    plane : ndarray of shape (4,), dtype float64
        ``(a, b, c, d)`` with unit normal ``(a, b, c)`` (``c >= 0``) and
        ``a x + b y + c z + d = 0``; NaN when no plane was found.
    """
    xyz = check_xyz(xyz)
    n = xyz.shape[0]
    thr = check_positive("distance_threshold", distance_threshold)
    n_iter = check_int("n_iterations", n_iterations, minimum=1)
    n_score = check_int("n_score", n_score, minimum=3)
    if max_tilt is not None:
        max_tilt = check_positive("max_tilt", max_tilt, allow_zero=True)
    rng = check_random_state(random_state)
    no_plane = (np.zeros(n, dtype=bool), np.full(4, np.nan))
    if n < 3:
        return no_plane
    centre = xyz.mean(axis=0)
    pts = xyz - centre
    score_pts = pts if n <= n_score else pts[rng.choice(n, n_score, replace=False)]
    tri = rng.integers(0, n, size=(n_iter, 3))
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    nrm = np.cross(b - a, c - a)
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-9 * max(np.abs(pts).max(), 1.0) ** 2
    nrm[ok] /= length[ok, None]
    nrm[nrm[:, 2] < 0] *= -1.0
    if max_tilt is not None:
        ok &= nrm[:, 2] >= np.cos(np.deg2rad(max_tilt))
    if not ok.any():
        return no_plane
    nrm, a = nrm[ok], a[ok]
    d = -np.einsum("ij,ij->i", nrm, a)
    best, best_count = -1, -1
    for s in range(0, nrm.shape[0], _CHUNK):
        dist = np.abs(score_pts @ nrm[s:s + _CHUNK].T + d[s:s + _CHUNK])
        counts = (dist <= thr).sum(axis=0)
        j = int(np.argmax(counts))  # first maximum: ties keep the earlier hypothesis
        if counts[j] > best_count:
            best, best_count = s + j, int(counts[j])
    normal, offset = nrm[best], d[best]
    inliers = np.abs(pts @ normal + offset) <= thr
    plane = np.r_[normal, offset - normal @ centre]
    return inliers, plane


def euclidean_clusters(xyz, *, radius: float = 0.2) -> np.ndarray:
    """Connected components of the graph joining points closer than ``radius`` (PCL's
    ``EuclideanClusterExtraction``; Open3D's DBSCAN with ``min_points=1``).

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        Contiguous from 0, in order of each cluster's first point.
    """
    xyz = check_xyz(xyz)
    radius = check_positive("radius", radius)
    n = xyz.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(xyz).query_pairs(radius, output_type="ndarray")
    g = coo_matrix((np.ones(pairs.shape[0], np.int8), (pairs[:, 0], pairs[:, 1])),
                   shape=(n, n))
    _, comp = connected_components(g, directed=False)
    _, first = np.unique(comp, return_index=True)
    lut = np.empty(first.size, dtype=np.int64)
    lut[comp[np.sort(first)]] = np.arange(first.size)
    return lut[comp]


def ground_and_clusters(xyz, *, distance_threshold: float = 0.1, cluster_radius: float = 0.2,
                        n_iterations: int = 1000, max_tilt: float | None = None,
                        random_state=None):
    """Ground superpoint by RANSAC plus Euclidean clusters of the rest.

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        The ground plane's inliers share one id (the last one, as in the authors' script);
        the other points carry their Euclidean cluster id.
    ground : ndarray of shape (n_points,), dtype bool
        The ground inliers.
    plane : ndarray of shape (4,)
    """
    xyz = check_xyz(xyz)
    if xyz.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, bool), np.full(4, np.nan)
    ground, plane = ransac_plane(xyz, distance_threshold=distance_threshold,
                                 n_iterations=n_iterations, max_tilt=max_tilt,
                                 random_state=random_state)
    ids = np.empty(xyz.shape[0], dtype=np.int64)
    rest = ~ground
    ids[rest] = euclidean_clusters(xyz[rest], radius=cluster_radius)
    n_rest = int(ids[rest].max()) + 1 if rest.any() else 0
    ids[ground] = n_rest
    return ids, ground, plane

