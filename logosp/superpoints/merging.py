"""Adjacency-constrained, size-weighted Ward agglomeration of segments: merges the most
similar neighbouring superpoints until a target count remains.

The authors' pipeline fixes the count indirectly (seed resolution, then whatever region
growing joins). Cutting finer (smaller seeds, a colour test in region growing) and then merging
back up to a chosen count keeps boundaries the coarse grid misses (the count / purity frontier
is in benchmarks/README.md, "Superpoints", from ``benchmarks/superpoints.py --purity``).

Ward's criterion is used because it is size-aware: the cost of joining segments ``a`` and ``b``
is ``w_a w_b / (w_a + w_b) * |mu_a - mu_b|^2`` (the rise in within-segment variance of the
features), so small fragments are absorbed first and two large, different surfaces are joined
last. With positions, the rise in the union's squared distance to its best-fitting plane is
added (``planarity_weight`` times it): a curtain hanging a few centimetres in front of a wall
of the same colour, or a box on the floor, costs more to join than another piece of the same
flat surface. Merges only follow adjacency, so a superpoint stays spatially connected.
"""

from __future__ import annotations

import heapq
import math
import warnings
from dataclasses import dataclass

import numpy as np

from logosp.exceptions import InputError
from logosp.superpoints._common import check_int, relabel

__all__ = ["merge_adjacent", "surface_features"]


def surface_features(rgb=None, normals=None, *, color_weight: float = 1.0,
                     normal_weight: float = 0.5) -> np.ndarray:
    """Per-element features for :func:`merge_adjacent`: colour and an orientation-free normal.

    Parameters
    ----------
    rgb : ndarray of shape (n, 3), optional
        Colours on the 0..255 scale; scaled to [0, 1] and by ``color_weight``.
    normals : ndarray of shape (n, 3), optional
        Unit normals (zero rows = unknown). Encoded as the upper triangle of ``n n^T`` with the
        off-diagonal terms times sqrt(2), so that the Euclidean distance of two codes is the
        Frobenius distance of the projectors: ``n`` and ``-n`` get the same code.
    color_weight, normal_weight : float, default=1.0, 0.5
        Relative weights of the two parts (features on [0, 1] colour scale; a normal
        projector's code has norm 1, so 0.5 weighs a right-angle fold like a colour step of
        about 0.7).

    Returns
    -------
    features : ndarray of shape (n, 3 + 6), (n, 3) or (n, 6), dtype float64
    """
    parts = []
    if rgb is not None:
        parts.append(np.asarray(rgb, dtype=np.float64) / 255.0 * float(color_weight))
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        r2 = np.sqrt(2.0)
        parts.append(np.stack([nrm[:, 0] ** 2, r2 * nrm[:, 0] * nrm[:, 1],
                               r2 * nrm[:, 0] * nrm[:, 2], nrm[:, 1] ** 2,
                               r2 * nrm[:, 1] * nrm[:, 2], nrm[:, 2] ** 2], axis=1)
                     * float(normal_weight))
    if not parts:
        raise InputError("surface_features: give rgb, normals or both")
    return np.concatenate(parts, axis=1)


def _plane_sse(w, sx, sxx):
    """Weighted squared distance of a point set to its best plane, from its moments: ``w``
    times the smallest eigenvalue of the covariance, in closed form (Smith 1961's
    trigonometric solution for symmetric 3x3 matrices; the merge calls this once per
    candidate pair, where a LAPACK call costs several times more than the arithmetic)."""
    x, y, z = (float(t) / w for t in sx)
    (a, b, c), (_, d, e), (_, _, f) = sxx.tolist()
    a, d, f = a / w - x * x, d / w - y * y, f / w - z * z
    b, c, e = b / w - x * y, c / w - x * z, e / w - y * z
    q = (a + d + f) / 3.0
    a, d, f = a - q, d - q, f - q
    p2 = a * a + d * d + f * f + 2.0 * (b * b + c * c + e * e)
    if p2 <= 0.0:  # isotropic (or a single point): all eigenvalues equal q
        return w * max(q, 0.0)
    p = math.sqrt(p2 / 6.0)
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    r = max(-1.0, min(1.0, det / (2.0 * p ** 3)))
    smallest = q + 2.0 * p * math.cos(math.acos(r) / 3.0 + 2.0 * math.pi / 3.0)
    return w * max(smallest, 0.0)


def merge_adjacent(segment_ids, u, v, features, n_segments: int, weights=None,
                   positions=None, planarity_weight: float = 0.0,
                   min_weight: float = 0.0) -> np.ndarray:
    """Merge adjacent segments, cheapest Ward cost first, down to ``n_segments``.

    Parameters
    ----------
    segment_ids : array-like of shape (n,), int
        Segment of every element (e.g. voxel), -1 for none.
    u, v : array-like of shape (n_edges,), int
        Adjacent element pairs (either direction, duplicates allowed).
    features : array-like of shape (n, d), float
        Element features (see :func:`surface_features`); a segment is described by the
        weighted mean of its elements'.
    n_segments : int
        Segments of at least ``min_weight`` to keep. Fewer merges happen when the adjacency
        runs out first (pieces that touch nothing else are never joined), so the result may
        hold more.
    weights : array-like of shape (n,), optional
        Element weights, e.g. points per voxel (default 1 each).
    positions : array-like of shape (n, 3), optional
        Element positions, for the planarity term.
    planarity_weight : float, default=0.0
        Weight of the rise in squared plane-fit distance (in squared units of ``positions``,
        times the weights) added to the Ward cost; 0 turns it off. ``compute`` uses 0.5 on
        voxel-unit positions.
    min_weight : float, default=0.0
        Segments lighter than this do not count towards ``n_segments`` (``compute`` passes its
        ``min_points``, below which a superpoint is dropped afterwards): isolated fragments
        that can merge with nothing then do not force the connected ones to over-merge.

    Returns
    -------
    ids : ndarray of shape (n,), dtype int64
        Merged segments, contiguous from 0 in increasing order of each merged segment's
        smallest input id; -1 kept.

    Notes
    -----
    A lazy-deletion heap over segment pairs: O(E log E) for E segment adjacencies, seconds for
    tens of thousands of segments. Ties break on the segment ids, so the result is
    deterministic.

    Examples
    --------
    >>> ids = np.array([0, 1, 2, 3])
    >>> f = np.array([[0.0], [0.1], [5.0], [5.2]])
    >>> merge_adjacent(ids, [0, 1, 2], [1, 2, 3], f, n_segments=2).tolist()
    [0, 0, 1, 1]
    """
    ids, feats, u, v, n_segments, w, min_weight, lam, pos = _check_merge_inputs(
        segment_ids, u, v, features, n_segments, weights, positions, planarity_weight,
        min_weight)
    has = ids >= 0
    if not has.any():
        return ids.copy()
    seg = _segment_moments(ids, has, feats, w, pos)
    count = int(((seg.wsum > 0) & (seg.wsum >= min_weight)).sum())
    if count <= n_segments:
        return relabel(ids)
    pairs, neighbours = _segment_adjacency(ids, u, v, seg.wsum.size)
    parent, count = _ward_merges(seg, pairs, neighbours, lam, n_segments, count, min_weight)
    if count > n_segments:
        warnings.warn(f"merge_adjacent: the adjacency ran out with {count} segments left "
                      f"(asked for {n_segments}): every connected piece is now one segment. "
                      f"Link more elements (compute(..., merge_radius=3) for sparse clouds) "
                      f"or ask for more segments.", UserWarning, stacklevel=2)
    # Resolve chains of merges to their surviving root.
    root = parent.copy()
    while True:
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    out = np.where(has, root[np.maximum(ids, 0)], -1)
    return relabel(out)


def _check_merge_inputs(segment_ids, u, v, features, n_segments, weights, positions,
                        planarity_weight, min_weight):
    """:func:`merge_adjacent`'s arguments checked and converted.

    Returns
    -------
    ids : ndarray of shape (n,), int64
    feats : ndarray of shape (n, d), float64
    u, v : ndarray of shape (n_edges,), int64
    n_segments : int
    w : ndarray of shape (n,), float64
        Weights (1 each by default).
    min_weight, lam : float
        ``min_weight`` and ``planarity_weight``.
    pos : ndarray of shape (n, 3), float64, or None
        Positions (None unless ``lam > 0``: only the planarity term reads them).
    """
    ids = np.asarray(segment_ids)
    if ids.ndim != 1 or ids.dtype.kind not in "iu":
        raise InputError(f"segment_ids: expected a 1-d integer array, got shape {ids.shape} "
                         f"dtype {ids.dtype}")
    ids = ids.astype(np.int64, copy=False)
    n = ids.shape[0]
    feats = np.asarray(features, dtype=np.float64)
    if feats.ndim != 2 or feats.shape[0] != n:
        raise InputError(f"features: expected shape ({n}, d) to match segment_ids, got "
                         f"{feats.shape}")
    if not np.all(np.isfinite(feats)):
        raise InputError("features: has NaN/inf values")
    u = np.asarray(u, dtype=np.int64).ravel()
    v = np.asarray(v, dtype=np.int64).ravel()
    if u.shape != v.shape:
        raise InputError(f"u, v: expected equal lengths, got {u.size} and {v.size}")
    if u.size and (min(u.min(), v.min()) < 0 or max(u.max(), v.max()) >= n):
        raise InputError(f"u, v: element indices must lie in [0, {n})")
    n_segments = check_int("n_segments", n_segments, minimum=1)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if w.shape != (n,) or not np.all(np.isfinite(w)) or (w <= 0).any():
        raise InputError(f"weights: expected {n} positive finite values")
    min_weight = float(min_weight)
    if not np.isfinite(min_weight) or min_weight < 0:
        raise InputError(f"min_weight: must be a finite number >= 0, got {min_weight}")
    lam = float(planarity_weight)
    if not np.isfinite(lam) or lam < 0:
        raise InputError(f"planarity_weight: must be a finite number >= 0, got {planarity_weight}")
    pos = None
    if lam > 0:
        if positions is None:
            raise InputError("planarity_weight > 0 needs positions")
        pos = np.asarray(positions, dtype=np.float64)
        if pos.shape != (n, 3) or not np.all(np.isfinite(pos)):
            raise InputError(f"positions: expected finite values of shape ({n}, 3), got "
                             f"{pos.shape}")
    return ids, feats, u, v, n_segments, w, min_weight, lam, pos


@dataclass
class _Segments:
    """Running sums per segment id (``m = max id + 1`` rows), updated in place as segments
    merge.

    Attributes
    ----------
    wsum : ndarray of shape (m,), float64
        Weight.
    fsum : ndarray of shape (m, d), float64
        Weighted feature sum.
    psum, ppsum, sse : ndarray of shape (m, 3), (m, 3, 3), (m,), float64, or None
        Plane-fit moments (weighted positions, centred on the cloud, and their outer
        products) and each segment's weighted squared distance to its best plane; None
        without the planarity term.
    """

    wsum: np.ndarray
    fsum: np.ndarray
    psum: np.ndarray | None = None
    ppsum: np.ndarray | None = None
    sse: np.ndarray | None = None


def _segment_moments(ids, has, feats, w, pos) -> _Segments:
    """Per-segment weights and feature sums of the elements ``has`` (and plane-fit moments
    when ``pos`` is given)."""
    m = int(ids.max()) + 1
    wsum = np.bincount(ids[has], weights=w[has], minlength=m)
    fsum = np.stack([np.bincount(ids[has], weights=w[has] * feats[has, k], minlength=m)
                     for k in range(feats.shape[1])], axis=1)
    if pos is None:
        return _Segments(wsum, fsum)
    # Plane-fit moments per segment, centred on the cloud to keep the sums well scaled.
    pc = pos[has] - pos[has].mean(axis=0)
    wh = w[has]
    psum = np.stack([np.bincount(ids[has], weights=wh * pc[:, k], minlength=m)
                     for k in range(3)], axis=1)
    ppsum = np.stack([np.bincount(ids[has], weights=wh * pc[:, k] * pc[:, q], minlength=m)
                      for k in range(3) for q in range(3)], axis=1).reshape(m, 3, 3)
    sse = np.array([_plane_sse(wsum[x], psum[x], ppsum[x]) if wsum[x] > 0 else 0.0
                    for x in range(m)])
    return _Segments(wsum, fsum, psum, ppsum, sse)


def _segment_adjacency(ids, u, v, m: int) -> tuple[np.ndarray, list]:
    """Adjacent segment pairs: ``(pairs, neighbours)``, the distinct pairs ``x < y`` of
    segments joined by an element edge, int64 (n_pairs, 2), and each of the ``m`` segment
    ids' set of neighbours."""
    a, b = ids[u], ids[v]
    keep = (a >= 0) & (b >= 0) & (a != b)
    pairs = np.unique(np.sort(np.c_[a[keep], b[keep]], axis=1), axis=0)
    neighbours = [set() for _ in range(m)]
    for x, y in pairs.tolist():
        neighbours[x].add(y)
        neighbours[y].add(x)
    return pairs, neighbours


def _ward_merges(seg: _Segments, pairs, neighbours: list, lam: float, n_segments: int,
                 count: int, min_weight: float) -> tuple[np.ndarray, int]:
    """Merge the cheapest adjacent pair until ``count`` (segments of at least
    ``min_weight``) reaches ``n_segments`` or no pair is left; ``seg`` and ``neighbours``
    are updated in place.

    Returns
    -------
    parent : ndarray of shape (m,), int64
        Segment each id was merged into (itself if never).
    count : int
        Segments of at least ``min_weight`` left.
    """
    wsum, fsum, psum, ppsum, sse = seg.wsum, seg.fsum, seg.psum, seg.ppsum, seg.sse

    def cost(x, y):
        d = fsum[x] / wsum[x] - fsum[y] / wsum[y]
        c = wsum[x] * wsum[y] / (wsum[x] + wsum[y]) * float(d @ d)
        if lam > 0:
            union = _plane_sse(wsum[x] + wsum[y], psum[x] + psum[y], ppsum[x] + ppsum[y])
            c += lam * (union - sse[x] - sse[y])
        return c

    m = wsum.size
    version = [0] * m
    heap = [(cost(x, y), x, y, 0, 0) for x, y in pairs.tolist()]
    heapq.heapify(heap)
    parent = np.arange(m)
    while heap and count > n_segments:
        _, x, y, vx, vy = heapq.heappop(heap)
        if version[x] != vx or version[y] != vy:
            continue  # a stale pair: one side has merged (or grown) since it was pushed
        # Keep the smaller id as the survivor (deterministic, and ids stay in scene order).
        count -= int(wsum[x] >= min_weight) + int(wsum[y] >= min_weight)
        count += int(wsum[x] + wsum[y] >= min_weight)
        fsum[x] += fsum[y]
        wsum[x] += wsum[y]
        if lam > 0:
            psum[x] += psum[y]
            ppsum[x] += ppsum[y]
            sse[x] = _plane_sse(wsum[x], psum[x], ppsum[x])
        parent[y] = x
        version[x] += 1
        version[y] += 1
        for z in neighbours[y]:
            neighbours[z].discard(y)
            if z != x:
                neighbours[z].add(x)
                neighbours[x].add(z)
        neighbours[x].discard(y)
        neighbours[y] = set()
        for z in neighbours[x]:
            lo, hi = (x, z) if x < z else (z, x)
            heapq.heappush(heap, (cost(lo, hi), lo, hi, version[lo], version[hi]))
    return parent, count
