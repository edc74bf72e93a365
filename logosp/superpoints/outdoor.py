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

from logosp.exceptions import InputError
from logosp.superpoints._common import check_int, check_normals, check_positive, check_xyz
from logosp.superpoints.normals import estimate_normals
from logosp.utils.random import check_random_state

__all__ = ["absorb_fragments", "euclidean_clusters", "ground_and_clusters", "local_ground",
           "ransac_plane"]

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


def euclidean_clusters(xyz, *, radius: float = 0.2, normals=None,
                       normal_angle: float | None = None, curvature=None,
                       scatter_curvature: float = 0.05) -> np.ndarray:
    """Connected components of the graph joining points closer than ``radius`` (PCL's
    ``EuclideanClusterExtraction``; Open3D's DBSCAN with ``min_points=1``), optionally
    cutting the links between differently oriented surfaces.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
    radius : float, default=0.2
        Link distance (authors: 0.2 m).
    normals : array-like of shape (n_points, 3), optional
        Unit normals (NaN rows = unknown), for ``normal_angle``.
    normal_angle : float, optional
        When given, two close points stay linked only when both are flat and their
        (unsigned) normals differ by at most this many degrees, or when both are scattered
        (``curvature`` above ``scatter_curvature``: foliage, edges, whose normals are noise).
        This separates touching objects of different orientation or texture, such as a pole
        and the foliage behind it or a car and a hedge. None (the authors) links every
        close pair.
    curvature : array-like of shape (n_points,), optional
        Surface variation in [0, 1/3] (from :func:`~logosp.superpoints.estimate_normals`);
        needed with ``normal_angle``.
    scatter_curvature : float, default=0.05
        Surface variation above which a point counts as scattered.

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        Contiguous from 0, in order of each cluster's first point.
    """
    xyz = check_xyz(xyz)
    radius = check_positive("radius", radius)
    n = xyz.shape[0]
    gated = normal_angle is not None
    if gated:
        normal_angle = check_positive("normal_angle", normal_angle, allow_zero=True)
        scatter_curvature = check_positive("scatter_curvature", scatter_curvature,
                                           allow_zero=True)
        if normals is None or curvature is None:
            raise InputError("normal_angle: needs normals and curvature (see "
                             "logosp.superpoints.estimate_normals)")
        normals = check_normals(normals, n)
        curvature = np.asarray(curvature, dtype=np.float64).reshape(-1)
        if curvature.shape[0] != n:
            raise InputError(f"curvature: expected {n} values to match xyz, got "
                             f"{curvature.shape[0]}")
    if n == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(xyz).query_pairs(radius, output_type="ndarray")
    if gated and pairs.size:
        a, b = pairs[:, 0], pairs[:, 1]
        nrm = np.nan_to_num(normals, nan=0.0)
        same = np.abs(np.einsum("ij,ij->i", nrm[a], nrm[b])) >= np.cos(np.deg2rad(normal_angle))
        curv = np.nan_to_num(curvature, nan=np.inf)  # unknown normal: treat as scattered
        sa, sb = curv[a] > scatter_curvature, curv[b] > scatter_curvature
        # Scattered points link only to each other: a flat point beside foliage, or the two
        # sides of a fold (whose shared edge is scattered), stay apart.
        pairs = pairs[(same & ~sa & ~sb) | (sa & sb)]
    g = coo_matrix((np.ones(pairs.shape[0], np.int8), (pairs[:, 0], pairs[:, 1])),
                   shape=(n, n))
    _, comp = connected_components(g, directed=False)
    _, first = np.unique(comp, return_index=True)
    lut = np.empty(first.size, dtype=np.int64)
    lut[comp[np.sort(first)]] = np.arange(first.size)
    return lut[comp]


def local_ground(xyz, inliers, plane, *, band: float, radius: float = 2.0,
                 n_neighbors: int = 16) -> np.ndarray:
    """Points near the local ground level: the height profile of the plane's inliers.

    One plane misses sloped terrain, kerbs and sidewalks a few centimetres above the road.
    The local ground level of a point is the median height above ``plane`` of its
    ``n_neighbors`` nearest inliers in the plane's own 2-d coordinates, among those within
    ``radius``; a point within ``band`` of it is ground.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
    inliers : array-like of shape (n_points,), bool
        The plane's inliers (e.g. from :func:`ransac_plane`).
    plane : array-like of shape (4,)
        ``(a, b, c, d)`` with a unit normal.
    band : float
        Largest distance to the local ground level, in the unit of ``xyz``.
    radius : float, default=2.0
        Only inliers this close (horizontally) define a point's ground level; points with
        none stay off the ground.
    n_neighbors : int, default=16

    Returns
    -------
    near : ndarray of shape (n_points,), dtype bool
        The inliers and every point within ``band`` of its local ground level.
    """
    xyz = check_xyz(xyz)
    inliers = np.asarray(inliers, dtype=bool).reshape(-1)
    if inliers.shape[0] != xyz.shape[0]:
        raise InputError(f"inliers: expected {xyz.shape[0]} values to match xyz, got "
                         f"{inliers.shape[0]}")
    band = check_positive("ground_band", band, allow_zero=True)
    radius = check_positive("ground_radius", radius)
    k = check_int("n_neighbors", n_neighbors, minimum=1)
    gi = np.nonzero(inliers)[0]
    if gi.size == 0 or not np.all(np.isfinite(plane)):
        return inliers.copy()
    normal = np.asarray(plane[:3], dtype=np.float64)
    height = xyz @ normal + float(plane[3])
    # Two axes spanning the plane: horizontal coordinates for the neighbour search.
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    flat = np.c_[xyz @ e1, xyz @ e2]
    k = min(k, gi.size)
    dist, nb = cKDTree(flat[gi]).query(flat, k=k, distance_upper_bound=radius)
    dist, nb = dist.reshape(-1, k), nb.reshape(-1, k)
    found = np.isfinite(dist)
    h = np.where(found, height[gi][np.minimum(nb, gi.size - 1)], np.nan)
    has = found.any(axis=1)
    # Row medians over the found neighbours: NaN sorts last, so the middle of each row's
    # first c entries (np.nanmedian's masked arrays are several times slower).
    hs = np.sort(h[has], axis=1)
    c = found[has].sum(axis=1)
    lo = np.take_along_axis(hs, ((c - 1) // 2)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(hs, (c // 2)[:, None], axis=1)[:, 0]
    level = np.zeros(xyz.shape[0])
    level[has] = 0.5 * (lo + hi)
    return inliers | (has & (np.abs(height - level) <= band))


def absorb_fragments(xyz, ids, *, radius: float, min_weight: float, weights=None) -> np.ndarray:
    """Give every element of a too-light segment the segment of its nearest element in a kept
    one, when that is within ``radius``.

    Sparse returns far from the sensor, and the edges that :func:`euclidean_clusters` cuts
    between surfaces, leave fragments too small to keep; most lie right beside the object they
    belong to.

    Parameters
    ----------
    xyz : array-like of shape (n, 3)
    ids : array-like of shape (n,), int
        Segment ids, -1 for none (left as they are).
    radius : float
        Largest distance to the nearest kept element.
    min_weight : float
        Segments whose total weight is below this are fragments.
    weights : array-like of shape (n,), optional
        Element weights (e.g. points per voxel), default 1 each.

    Returns
    -------
    ids : ndarray of shape (n,), dtype int64
        The fragments' elements relabelled where a kept segment was near enough; ids are not
        renumbered (emptied segments leave gaps).
    """
    xyz = check_xyz(xyz)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    if ids.shape[0] != xyz.shape[0]:
        raise InputError(f"ids: expected {xyz.shape[0]} values to match xyz, got {ids.shape[0]}")
    radius = check_positive("absorb_radius", radius)
    w = np.ones(ids.shape[0]) if weights is None else np.asarray(weights, np.float64).ravel()
    has = ids >= 0
    if not has.any():
        return ids.copy()
    total = np.bincount(ids[has], weights=w[has])
    small = has.copy()
    small[has] = total[ids[has]] < min_weight
    kept = has & ~small
    out = ids.copy()
    if not small.any() or not kept.any():
        return out
    dist, j = cKDTree(xyz[kept]).query(xyz[small], distance_upper_bound=radius)
    hit = np.isfinite(dist)
    out[np.nonzero(small)[0][hit]] = ids[kept][j[hit]]
    return out


def ground_and_clusters(xyz, *, distance_threshold: float = 0.1, cluster_radius: float = 0.2,
                        n_iterations: int = 1000, max_tilt: float | None = None,
                        ground_band: float | None = None, ground_radius: float = 2.0,
                        ground_slope: float | None = None, normal_angle: float | None = None,
                        scatter_curvature: float = 0.05, n_normal_neighbors: int = 16,
                        random_state=None):
    """Ground superpoint by RANSAC plus Euclidean clusters of the rest.

    With the defaults this is the authors' procedure. Three optional steps refine it:

    1. ``ground_band``: points within that distance of the local ground level (the height
       profile of the plane's inliers, :func:`local_ground`) join the ground;
    2. ``ground_slope``: ground points whose normal leans more than that many degrees from
       the plane's leave it (low foliage, car sides and trunk bases near the road);
    3. ``normal_angle``: the clustering cuts links between differently oriented surfaces
       (see :func:`euclidean_clusters`).

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates in metres.
    distance_threshold, n_iterations, max_tilt
        Of :func:`ransac_plane` (authors: 0.1 m, 1000; the paper: 0.2 m).
    cluster_radius : float, default=0.2
        Link distance of the clustering (authors: 0.2 m).
    ground_band : float, optional
        Metres; see :func:`local_ground`. None: the plane's inliers only (the authors).
    ground_radius : float, default=2.0
        Metres; how far an inlier may be to define a point's ground level.
    ground_slope : float, optional
        Degrees. None: no normal test (the authors).
    normal_angle : float, optional
        Degrees. None: plain Euclidean clusters (the authors).
    scatter_curvature : float, default=0.05
        See :func:`euclidean_clusters`.
    n_normal_neighbors : int, default=16
        Neighbourhood of the PCA normals (computed only when ``ground_slope`` or
        ``normal_angle`` is set).
    random_state : None, int or Generator
        Seeds RANSAC.

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        The ground points share one id (the last one, as in the authors' script); the other
        points carry their cluster id.
    ground : ndarray of shape (n_points,), dtype bool
        The ground points.
    plane : ndarray of shape (4,)
    """
    xyz = check_xyz(xyz)
    # Checked before RANSAC runs, not after it.
    if ground_band is not None:
        ground_band = check_positive("ground_band", ground_band, allow_zero=True)
    ground_radius = check_positive("ground_radius", ground_radius)
    if ground_slope is not None:
        ground_slope = check_positive("ground_slope", ground_slope, allow_zero=True)
    if normal_angle is not None:
        normal_angle = check_positive("normal_angle", normal_angle, allow_zero=True)
    scatter_curvature = check_positive("scatter_curvature", scatter_curvature, allow_zero=True)
    k = check_int("n_normal_neighbors", n_normal_neighbors, minimum=3)
    if xyz.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, bool), np.full(4, np.nan)
    ground, plane = ransac_plane(xyz, distance_threshold=distance_threshold,
                                 n_iterations=n_iterations, max_tilt=max_tilt,
                                 random_state=random_state)
    if ground_band is not None:
        ground = local_ground(xyz, ground, plane, band=ground_band, radius=ground_radius)
    normals = curvature = None
    if ground_slope is not None or normal_angle is not None:
        if xyz.shape[0] >= 3:
            normals, curvature = estimate_normals(xyz, n_neighbors=min(k, xyz.shape[0]),
                                                  viewpoint=None)
        else:  # too few points for a plane: unknown normals (never flat, always scattered)
            normals = np.full(xyz.shape, np.nan)
            curvature = np.full(xyz.shape[0], np.nan)
    if ground_slope is not None and np.all(np.isfinite(plane)):
        lean = np.abs(np.nan_to_num(normals, nan=0.0) @ plane[:3])
        ground &= lean >= np.cos(np.deg2rad(ground_slope))
    ids = np.empty(xyz.shape[0], dtype=np.int64)
    rest = ~ground
    ids[rest] = euclidean_clusters(
        xyz[rest], radius=cluster_radius, normal_angle=normal_angle,
        normals=None if normals is None else normals[rest],
        curvature=None if curvature is None else curvature[rest],
        scatter_curvature=scatter_curvature)
    n_rest = int(ids[rest].max()) + 1 if rest.any() else 0
    ids[ground] = n_rest
    return ids, ground, plane
