"""Smoothness-constrained region growing, as PCL's ``RegionGrowing``, and the authors' merge of
its regions with VCCS supervoxels.

PCL's algorithm visits points in increasing curvature; an unlabelled point starts a region that
floods through the k nearest neighbours of each member whose normals differ by less than the
smoothness angle; a member whose curvature exceeds the curvature threshold joins but does not
propagate. (PCL's residual test is off unless enabled, and the authors never enable it.)

It is computed here exactly, without a per-point queue. Let a directed edge ``i -> j`` join
``j`` in the kNN list of ``i`` with a smooth normal pair, kept only when ``i`` may propagate.
A region grown from seed ``s`` is what ``s`` reaches among unlabelled points; labelled points
only ever lead to labelled points (a finished region is closed under the edges), so it is simply
everything ``s`` reaches that is not yet labelled. Within a strongly connected component the
first seed reaches everything, so regions are unions of components: the component graph is a
DAG, walked in seed order in Python over components (not points), and a weakly connected piece
made of one strong component is one region outright. The result equals PCL's on the same
neighbour lists, whatever the visiting order of the queue.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from logosp.exceptions import InputError
from logosp.superpoints._common import (check_ids, check_int, check_points_and_normals,
                                        check_positive, check_rgb, relabel)

__all__ = ["merge_supervoxels_regions", "region_growing"]


def region_growing(xyz, normals, curvature=None, *, n_neighbors: int = 15,
                   smoothness_threshold: float = 5.0, curvature_threshold: float = 1.0,
                   min_cluster_size: int = 1, max_cluster_size: int | None = None,
                   rgb=None, color_threshold: float | None = None) -> np.ndarray:
    """Region growing on normals (PCL ``RegionGrowing``).

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates.
    normals : array-like of shape (n_points, 3)
        Unit normals; non-finite or zero rows are unknown and such points never join a
        smooth region (they end up as regions of their own).
    curvature : array-like of shape (n_points,), optional
        Surface variation (e.g. from :func:`~logosp.superpoints.estimate_normals`); orders the
        seeds and gates propagation. ``None`` treats every point as flat (all may propagate,
        seeds in index order).
    n_neighbors : int, default=15
        Neighbours per point, the point itself included as in PCL (authors: 15).
    smoothness_threshold : float, default=5.0
        Largest angle between normals, in degrees (authors: 5 ScanNet, 3 S3DIS).
    curvature_threshold : float, default=1.0
        Points above it join regions but do not grow them (authors: 1, which disables the
        test since surface variation is at most 1/3).
    min_cluster_size, max_cluster_size : int, default=1, None
        Regions outside these sizes are discarded (their points get -1), as in PCL.
    rgb : array-like of shape (n_points, 3), optional
        Colours 0..255, for ``color_threshold``.
    color_threshold : float, optional
        When given, two neighbours are also required to differ in colour by at most this
        Euclidean RGB distance (PCL ``RegionGrowingRGB``'s point colour test, without its
        region merging). The authors use plain region growing (None).

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        Region of every point, contiguous from 0 in seed order; -1 for discarded regions.

    Examples
    --------
    >>> import numpy as np
    >>> g = np.stack(np.meshgrid(np.arange(10.), np.arange(10.)), -1).reshape(-1, 2)
    >>> floor = np.c_[g, np.zeros(100)]
    >>> wall = np.c_[g[:, 0], np.full(100, 12.0), g[:, 1] + 1]
    >>> xyz = np.r_[floor, wall]
    >>> n = np.r_[np.tile([0, 0, 1.], (100, 1)), np.tile([0, 1, 0.], (100, 1))]
    >>> ids = region_growing(xyz, n)
    >>> int(ids.max()) + 1, bool((ids[:100] == ids[0]).all())
    (2, True)
    """
    xyz, normals, curvature, rgb, opts = _check_region_growing(
        xyz, normals, curvature, n_neighbors, smoothness_threshold, curvature_threshold,
        min_cluster_size, max_cluster_size, rgb, color_threshold)
    n = xyz.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    known = np.abs(normals).sum(axis=1) > 0
    can_grow, rank = _seed_order(curvature, known, opts["curvature_threshold"])
    src, dst = _smooth_edges(xyz, normals, known, opts["n_neighbors"],
                             opts["smoothness_threshold"], rgb, opts["color_threshold"])
    labels, starts = _grow_from_seeds(n, src, dst, can_grow, rank)
    labels, starts = _seed_the_rest(labels, starts, src, dst, rank)
    return _order_and_filter(labels, starts, opts["min_cluster_size"],
                             opts["max_cluster_size"])


_NO_RANK = np.iinfo(np.int64).max  # "no seed": sorts after every real rank


def _check_region_growing(xyz, normals, curvature, n_neighbors, smoothness_threshold,
                          curvature_threshold, min_cluster_size, max_cluster_size, rgb,
                          color_threshold):
    """Validate :func:`region_growing`'s inputs; returns the arrays and the options."""
    xyz, normals = check_points_and_normals(xyz, normals, "region growing")
    n = xyz.shape[0]
    if curvature is not None:
        curvature = np.asarray(curvature, dtype=np.float64).reshape(-1)
        if curvature.shape[0] != n:
            raise InputError(f"curvature: expected {n} values to match xyz, got "
                             f"{curvature.shape[0]}")
    theta = check_positive("smoothness_threshold", smoothness_threshold, allow_zero=True)
    if theta > 180:
        raise InputError(f"smoothness_threshold: an angle in degrees in [0, 180], got {theta}")
    opts = {
        "n_neighbors": check_int("n_neighbors", n_neighbors, minimum=1),
        "smoothness_threshold": theta,
        "curvature_threshold": check_positive("curvature_threshold", curvature_threshold,
                                              allow_zero=True),
        "min_cluster_size": check_int("min_cluster_size", min_cluster_size, minimum=1),
        "max_cluster_size": None if max_cluster_size is None else check_int(
            "max_cluster_size", max_cluster_size, minimum=1),
        "color_threshold": None,
    }
    if color_threshold is not None:
        opts["color_threshold"] = check_positive("color_threshold", color_threshold,
                                                 allow_zero=True)
        if rgb is None:
            raise InputError("color_threshold: needs rgb colours")
        rgb = check_rgb(rgb, n)
    return xyz, normals, curvature, rgb, opts


def _seed_order(curvature, known, curvature_threshold):
    """Which points may propagate, and every point's seed rank (increasing curvature, ties by
    index; points without a normal last)."""
    n = known.shape[0]
    if curvature is None:
        curv = np.zeros(n)
    else:
        curv = np.where(np.isfinite(curvature), curvature, np.inf)
    curv = np.where(known, curv, np.inf)
    can_grow = curv <= curvature_threshold
    rank = np.empty(n, dtype=np.int64)
    rank[np.argsort(curv, kind="stable")] = np.arange(n)
    return can_grow, rank


def _smooth_edges(xyz, normals, known, n_neighbors, smoothness_threshold, rgb,
                  color_threshold):
    """Directed kNN edges ``src -> dst`` between points whose normals (and colours, with a
    threshold) agree: the edges a region may flood along."""
    n = xyz.shape[0]
    kk = min(n_neighbors, n)
    _, nbr = cKDTree(xyz).query(xyz, k=kk)
    src = np.repeat(np.arange(n), kk)
    dst = nbr.reshape(n, kk).reshape(-1)
    cos_thr = np.cos(np.deg2rad(smoothness_threshold))
    smooth = (src != dst) & known[src] & known[dst]
    smooth &= np.abs(np.einsum("ij,ij->i", normals[src], normals[dst])) >= cos_thr - 1e-12
    if color_threshold is not None:
        dc = rgb[src] - rgb[dst]
        smooth &= np.einsum("ij,ij->i", dc, dc) <= color_threshold ** 2
    return src[smooth], dst[smooth]


def _grow_from_seeds(n, src, dst, can_grow, rank):
    """Phase 1: the regions grown from seeds that may propagate, computed on the strong
    components of the propagation graph (see the module docstring).

    Returns the labels (-1 where no region reached) and every region's seed rank."""
    labels = np.full(n, -1, dtype=np.int64)
    grow = can_grow[src]
    gs, gd = src[grow], dst[grow]
    graph = coo_matrix((np.ones(gs.size, np.int8), (gs, gd)), shape=(n, n)).tocsr()
    n_scc, scc = connected_components(graph, directed=True, connection="strong")
    n_wcc, wcc = connected_components(graph, directed=True, connection="weak")
    # Rank of the first seed of each strong component (only components holding a point
    # allowed to propagate can start a region here).
    scc_rank = np.full(n_scc, _NO_RANK)
    np.minimum.at(scc_rank, scc[can_grow], rank[can_grow])
    scc_per_wcc = np.bincount(wcc[np.unique(scc, return_index=True)[1]], minlength=n_wcc)
    simple_wcc = scc_per_wcc == 1
    starts = _label_simple_components(labels, wcc, scc, scc_rank, simple_wcc, rank)
    complex_pt = ~simple_wcc[wcc]
    if complex_pt.any():
        starts += _walk_component_dag(labels, scc, n_scc, scc_rank, complex_pt, gs, gd,
                                      next_id=len(starts))
    return labels, starts


def _label_simple_components(labels, wcc, scc, scc_rank, simple_wcc, rank):
    """A weak component made of one strong component is one region outright; labels them in
    place and returns their seed ranks."""
    simple_pt = simple_wcc[wcc] & (scc_rank[scc] < _NO_RANK)
    if not simple_pt.any():
        return []
    comp_ids, local = np.unique(wcc[simple_pt], return_inverse=True)
    labels[simple_pt] = local
    first = np.full(comp_ids.size, _NO_RANK)
    np.minimum.at(first, local, rank[simple_pt])
    return first.tolist()


def _walk_component_dag(labels, scc, n_scc, scc_rank, complex_pt, gs, gd, next_id):
    """The other weak components: walk the DAG of their strong components in seed order, each
    unlabelled start flooding what it reaches. Labels in place from ``next_id``; returns the
    new regions' seed ranks."""
    cs, cd = scc[gs], scc[gd]
    cross = (cs != cd) & complex_pt[gs]
    pairs = np.unique(np.stack([cs[cross], cd[cross]], axis=1), axis=0)
    # CSR of the condensed DAG, as Python lists: the walk is over components, not points.
    dag_ptr = np.zeros(n_scc + 1, dtype=np.int64)
    np.add.at(dag_ptr, pairs[:, 0] + 1, 1)
    dag_ptr = np.cumsum(dag_ptr).tolist()
    dag_dst = pairs[:, 1].tolist()
    in_complex = np.zeros(n_scc, dtype=bool)
    in_complex[scc[complex_pt]] = True
    seeds = np.nonzero(in_complex & (scc_rank < _NO_RANK))[0]
    seeds = seeds[np.argsort(scc_rank[seeds], kind="stable")]
    lab = [-1] * n_scc
    starts = []
    for s in seeds.tolist():
        if lab[s] != -1:
            continue
        rid = next_id + len(starts)
        starts.append(int(scc_rank[s]))
        lab[s] = rid
        queue = deque([s])
        while queue:
            c = queue.popleft()
            for j in range(dag_ptr[c], dag_ptr[c + 1]):
                t = dag_dst[j]
                if lab[t] == -1:
                    lab[t] = rid
                    queue.append(t)
    labels[complex_pt] = np.asarray(lab, dtype=np.int64)[scc[complex_pt]]
    return starts


def _seed_the_rest(labels, starts, src, dst, rank):
    """Phase 2: points still unlabelled cannot propagate; each, in seed order, starts a region
    holding itself and its unlabelled smooth neighbours (PCL expands an initial seed even when
    its own curvature is too high)."""
    n = labels.shape[0]
    rest = np.nonzero(labels == -1)[0]
    if not rest.size:
        return labels, starts
    rest = rest[np.argsort(rank[rest], kind="stable")]
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(ptr, src + 1, 1)
    ptr = np.cumsum(ptr)
    nb = dst[np.argsort(src, kind="stable")]
    starts = list(starts)
    for s in rest.tolist():
        if labels[s] != -1:
            continue
        rid = len(starts)
        starts.append(int(rank[s]))
        labels[s] = rid
        cand = nb[ptr[s]:ptr[s + 1]]
        if cand.size:
            cand = cand[labels[cand] == -1]
            labels[cand] = rid
    return labels, starts


def _order_and_filter(labels, starts, min_size, max_size):
    """Region ids in seed order, then PCL's size limits (regions outside them become -1)."""
    n_regions = len(starts)
    remap = np.empty(n_regions, dtype=np.int64)
    remap[np.argsort(np.asarray(starts, dtype=np.int64), kind="stable")] = np.arange(n_regions)
    labels = remap[labels]
    sizes = np.bincount(labels, minlength=n_regions)
    bad = sizes < min_size
    if max_size is not None:
        bad |= sizes > max_size
    if bad.any():
        labels = relabel(np.where(bad[labels], -1, labels))
    return labels


def merge_supervoxels_regions(supervoxel_ids, region_ids, *, min_share: float = 0.5) -> np.ndarray:
    """The authors' merge: a supervoxel takes its dominant region when that region covers more
    than ``min_share`` of it, else it stays a superpoint of its own.

    Parameters
    ----------
    supervoxel_ids, region_ids : array-like of shape (n_points,)
        Integer ids, -1 for none. The dominant value is the mode of the region ids inside the
        supervoxel, -1 included (as ``scipy.stats.mode`` in the authors' script; ties go to the
        smaller id), so a supervoxel mostly outside any region is dropped.
    min_share : float, default=0.5
        Strict lower bound on the dominant region's share.

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        Contiguous from 0; -1 for points without a supervoxel.

    Examples
    --------
    >>> sv = [0, 0, 0, 1, 1, 1, 1]
    >>> rg = [5, 5, 6, 5, 6, 6, 7]
    >>> merge_supervoxels_regions(sv, rg).tolist()   # sv 0 -> region 5; sv 1 is 50 %: kept
    [0, 0, 0, 1, 1, 1, 1]
    """
    sv = check_ids(supervoxel_ids, "supervoxel_ids")
    rg = check_ids(region_ids, "region_ids", n_points=sv.shape[0])
    share = check_positive("min_share", min_share, allow_zero=True)
    if share >= 1:
        raise InputError(f"min_share: must be in [0, 1), got {min_share}")
    out = np.full(sv.shape, -1, dtype=np.int64)
    has = sv >= 0
    if not has.any():
        return out
    n_rg = int(rg.max()) + 2  # region ids shifted by one so that -1 is a value
    key = sv[has] * n_rg + (rg[has] + 1)
    uk, cnt = np.unique(key, return_counts=True)
    k_sv, k_rg = uk // n_rg, uk % n_rg - 1
    # Per supervoxel: largest count, ties to the smaller region id.
    order = np.lexsort((k_rg, -cnt, k_sv))
    first = np.ones(order.size, dtype=bool)
    first[1:] = k_sv[order][1:] != k_sv[order][:-1]
    dom = order[first]
    size = np.bincount(sv[has], minlength=int(sv.max()) + 1)
    dom_sv, dom_rg, dom_cnt = k_sv[dom], k_rg[dom], cnt[dom]
    wins = dom_cnt > share * size[dom_sv]
    n_regions = int(rg.max()) + 1
    target = np.full(int(sv.max()) + 1, -1, dtype=np.int64)
    # Regions keep ids 0..n_regions-1; kept supervoxels follow, as in the authors' offset.
    target[dom_sv] = np.where(wins, dom_rg, dom_sv + n_regions)
    out[has] = target[sv[has]]
    return relabel(out)
