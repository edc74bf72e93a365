"""Felzenszwalb-Huttenlocher graph segmentation of a point cloud, as ScanNet's mesh
segmentator does it, and a reader for the segments ScanNet ships (``*.segs.json``).

The segmentator sorts the graph's edges by weight and merges the two components an edge joins
when its weight is at most each component's internal variation plus ``threshold / size``
(Felzenszwalb & Huttenlocher, IJCV 2004); then it merges every pair of components an edge
joins while one of them is smaller than ``min_size``. ScanNet runs it on the mesh edges with the
weight ``1 - n_i . n_j`` (``kThresh = 0.01``, ``segMinVerts = 20``); here the graph is the kNN
graph of the points (meshes are not always available), the weight uses ``|n_i . n_j|`` so that
unoriented normals work, and an optional colour term can be added.
"""

from __future__ import annotations

import json
import os

import numpy as np
from scipy.spatial import cKDTree

from logosp.exceptions import CorruptFileError, InputError
from logosp.superpoints._common import (check_int, check_points_and_normals, check_positive,
                                        check_rgb, relabel)

__all__ = ["felzenszwalb", "felzenszwalb_graph", "read_segs_json"]


def _knn_edges(xyz: np.ndarray, n_neighbors: int):
    n = xyz.shape[0]
    k = min(n_neighbors + 1, n)
    _, nbr = cKDTree(xyz).query(xyz, k=k)
    nbr = nbr.reshape(n, k)
    u = np.repeat(np.arange(n), k)
    v = nbr.reshape(-1)
    keep = u != v
    u, v = u[keep], v[keep]
    a, b = np.minimum(u, v), np.maximum(u, v)
    pairs = np.unique(np.stack([a, b], axis=1), axis=0)
    return pairs[:, 0], pairs[:, 1]


def _merge_pass(us: list, vs: list, ws: list, parent: list, size: list, *,
                internal: list | None = None, c: float = 0.0, min_size: int = 0) -> None:
    """One pass over the weight-sorted edges, merging union-find components in place.

    With ``internal`` (the segmentation pass), an edge merges the components it joins when
    its weight is at most both ``internal`` values (``Int(C) + c / |C|``, updated on each
    merge); without it (the clean-up pass), when either component is smaller than
    ``min_size``. Plain lists and one loop: the pass is pure Python, once per edge.
    """
    segmenting = internal is not None
    for a, b, wt in zip(us, vs, ws):
        while parent[a] != a:  # find, with path halving
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a == b:
            continue
        if segmenting:
            if wt > internal[a] or wt > internal[b]:
                continue
        elif size[a] >= min_size and size[b] >= min_size:
            continue
        if size[a] < size[b]:
            a, b = b, a
        parent[b] = a
        size[a] += size[b]
        if segmenting:
            internal[a] = wt + c / size[a]


def felzenszwalb_graph(n_nodes: int, u, v, weights, *, threshold: float = 0.01,
                       min_size: int = 20) -> np.ndarray:
    """Felzenszwalb-Huttenlocher segmentation of any weighted graph.

    Parameters
    ----------
    n_nodes : int
    u, v : array-like of shape (n_edges,)
        Edge end points (each undirected edge once).
    weights : array-like of shape (n_edges,)
        Dissimilarities (smaller merges first).
    threshold : float, default=0.01
        The scale ``k`` of the method: larger gives larger segments (ScanNet: 0.01).
    min_size : int, default=20
        Components smaller than this are merged into a neighbour along the lightest edges
        (ScanNet: 20 vertices).

    Returns
    -------
    ids : ndarray of shape (n_nodes,), dtype int64
        Contiguous from 0, in order of each segment's smallest node index.
    """
    n_nodes = check_int("n_nodes", n_nodes)
    u = np.asarray(u, dtype=np.int64).reshape(-1)
    v = np.asarray(v, dtype=np.int64).reshape(-1)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if not (u.shape == v.shape == w.shape):
        raise InputError(f"u, v, weights: expected equal lengths, got {u.shape[0]}, "
                         f"{v.shape[0]}, {w.shape[0]}")
    if u.size and (min(u.min(), v.min()) < 0 or max(u.max(), v.max()) >= n_nodes):
        raise InputError(f"u, v: node ids must lie in [0, {n_nodes}), got "
                         f"[{min(u.min(), v.min())}, {max(u.max(), v.max())}]")
    if not np.all(np.isfinite(w)):
        raise InputError("weights: has NaN/inf values")
    c = check_positive("threshold", threshold, allow_zero=True)
    min_size = check_int("min_size", min_size, minimum=1)
    order = np.argsort(w, kind="stable")
    us, vs, ws = u[order].tolist(), v[order].tolist(), w[order].tolist()
    parent = list(range(n_nodes))
    size = [1] * n_nodes
    internal = [c] * n_nodes  # Int(C) + k / |C|, updated on every merge
    _merge_pass(us, vs, ws, parent, size, internal=internal, c=c)
    if min_size > 1:
        _merge_pass(us, vs, ws, parent, size, min_size=min_size)
    roots = np.asarray(parent, dtype=np.int64)
    # Final path compression, vectorised.
    while True:
        nxt = roots[roots]
        if np.array_equal(nxt, roots):
            break
        roots = nxt
    _, first = np.unique(roots, return_index=True)
    lut = np.full(n_nodes, -1, dtype=np.int64)
    lut[roots[np.sort(first)]] = np.arange(first.size)
    return lut[roots]


def felzenszwalb(xyz, normals, rgb=None, *, n_neighbors: int = 10, threshold: float = 0.01,
                 min_size: int = 20, color_weight: float = 0.0) -> np.ndarray:
    """Felzenszwalb-Huttenlocher segments of a point cloud on its kNN graph.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
    normals : array-like of shape (n_points, 3)
        Unit normals (orientation is ignored); unknown (non-finite) rows give the largest
        normal weight, 1, on all their edges.
    rgb : array-like of shape (n_points, 3), optional
        Colours 0..255, used when ``color_weight > 0``.
    n_neighbors : int, default=10
        Neighbours per point in the graph (the graph is symmetrised).
    threshold : float, default=0.01
        Felzenszwalb's ``k`` (ScanNet's ``kThresh``).
    min_size : int, default=20
        Smallest segment, in points (ScanNet's ``segMinVerts``).
    color_weight : float, default=0.0
        Edge weight ``(1 - |n_i . n_j|) + color_weight * |c_i - c_j| / (255 sqrt 3)``.

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        Contiguous from 0.

    Examples
    --------
    >>> import numpy as np
    >>> g = np.stack(np.meshgrid(np.arange(10.), np.arange(10.)), -1).reshape(-1, 2)
    >>> xyz = np.r_[np.c_[g, np.zeros(100)], np.c_[g[:, 0], np.zeros(100), g[:, 1] + 1]]
    >>> nrm = np.r_[np.tile([0, 0, 1.], (100, 1)), np.tile([0, 1, 0.], (100, 1))]
    >>> ids = felzenszwalb(xyz, nrm, n_neighbors=6, min_size=5)
    >>> int(ids.max()) + 1, bool((ids[:100] == 0).all())
    (2, True)
    """
    xyz, normals = check_points_and_normals(xyz, normals, "Felzenszwalb segmentation")
    n = xyz.shape[0]
    rgb = check_rgb(rgb, n)
    n_neighbors = check_int("n_neighbors", n_neighbors, minimum=1)
    color_weight = check_positive("color_weight", color_weight, allow_zero=True)
    if color_weight > 0 and rgb is None:
        raise InputError("color_weight: > 0 needs rgb colours")
    if n == 0:
        return np.zeros(0, np.int64)
    if n == 1:
        return np.zeros(1, np.int64)
    u, v = _knn_edges(xyz, n_neighbors)
    w = 1.0 - np.abs(np.einsum("ij,ij->i", normals[u], normals[v]))
    if color_weight > 0:
        w = w + color_weight * np.linalg.norm(rgb[u] - rgb[v], axis=1) / (255.0 * np.sqrt(3.0))
    return felzenszwalb_graph(n, u, v, w, threshold=threshold, min_size=min_size)


def read_segs_json(path, n_points: int | None = None) -> np.ndarray:
    """Read ScanNet's shipped mesh segments (``<scene>_vh_clean_2.0.010000.segs.json``).

    Parameters
    ----------
    path : str or PathLike
        The JSON file; its ``segIndices`` list gives a segment id per mesh vertex.
    n_points : int, optional
        Expected number of vertices; a mismatch raises.

    Returns
    -------
    ids : ndarray of shape (n_vertices,), dtype int64
        Segment ids made contiguous from 0 (ScanNet's ids are sparse).

    Raises
    ------
    CorruptFileError
        When the file is not JSON or has no integer ``segIndices`` list.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            doc = json.loads(fh.read())
    except FileNotFoundError:
        raise
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: not valid JSON ({exc})") from None
    seg = doc.get("segIndices") if isinstance(doc, dict) else None
    if not isinstance(seg, list):
        raise CorruptFileError(f"{path}: no 'segIndices' list (not a ScanNet *.segs.json file)")
    arr = np.asarray(seg)
    if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
        raise CorruptFileError(f"{path}: 'segIndices' must be a flat list of integers")
    arr = arr.astype(np.int64)
    if arr.size and arr.min() < 0:
        raise CorruptFileError(f"{path}: 'segIndices' has negative ids")
    if n_points is not None and arr.shape[0] != n_points:
        raise CorruptFileError(f"{path}: {arr.shape[0]} segment indices for {n_points} "
                               f"vertices (is it the segmentation of another mesh?)")
    return relabel(arr)
