"""Global patterns for the page: each superpoint's value in the strongest graph eigenvectors.

The GFT grouper's patterns are the eigenvectors ``U`` of the normalised Laplacian of the
graph of a split's superpoints (:class:`logosp.grouping.GFTGrouper`, ``eigenvectors_``).
The pipeline does not keep them (only the labels they lead to), so the page fits the grouper
again on the same kind of input, the pooled features of the split's superpoints, as
:func:`logosp.evaluation.plot_store_patterns` does for its PNG.

A superpoint of the graph shows its own row of ``U``. A superpoint outside it (a held-out
scene) shows the affinity-weighted mean of the rows of its ``n_neighbors`` nearest graph
superpoints, with the graph's own weights ``exp(-gamma ||f - f_j||)``: the Nystrom extension
of an eigenvector on a kNN graph up to each pattern's scale (which the page's per-pattern
colour scale removes) and the degree normalisation (equal degrees assumed).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from logosp.exceptions import InputError

__all__ = ["superpoint_patterns"]


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(n, 1e-12)


def _nearest(graph: np.ndarray, query: np.ndarray, k: int, block: int = 4096):
    """Indices (q, k) and distances of the ``k`` nearest graph rows of each query row."""
    idx = np.empty((query.shape[0], k), np.int64)
    dist = np.empty((query.shape[0], k), np.float64)
    g2 = np.einsum("ij,ij->i", graph, graph)
    for s in range(0, query.shape[0], block):
        q = query[s:s + block]
        d2 = np.maximum(g2[None, :] - 2.0 * (q @ graph.T) + np.einsum("ij,ij->i", q, q)[:, None], 0)
        part = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < graph.shape[0] else \
            np.tile(np.arange(graph.shape[0]), (q.shape[0], 1))
        idx[s:s + block] = part
        dist[s:s + block] = np.sqrt(np.take_along_axis(d2, part, axis=1))
    return idx, dist


def superpoint_patterns(grouper, graph_features, scene_features=None, *,
                        scene_rows: Optional[np.ndarray] = None, n_show: int = 12,
                        n_neighbors: int = 10) -> tuple:
    """Fit ``grouper`` on the graph's superpoints; return the scene's superpoints' pattern
    values for the ``n_show`` patterns holding the most feature energy.

    Parameters
    ----------
    grouper : GFTGrouper
        Unfitted (or fitted on ``graph_features``) grouper; ``keep_eigenvectors`` is set.
    graph_features : ndarray of shape (n_graph, n_features), float
        Pooled features of the graph's superpoints (rows are L2-normalised here).
    scene_features : ndarray of shape (n_scene, n_features), float, optional
        Pooled features of the viewed scene's superpoints (row = superpoint id) when they
        are not graph rows; extended by kNN interpolation (see the module notes).
    scene_rows : ndarray of shape (n_scene,), int, optional
        Rows of ``graph_features`` that are the scene's superpoints (row = superpoint id),
        when the scene is part of the graph; -1 for a superpoint that is not.
    n_show : int, default=12
    n_neighbors : int, default=10
        Graph superpoints each out-of-graph superpoint is interpolated from.

    Returns
    -------
    values : ndarray of shape (n_scene, n_kept), dtype float32
    info : list of dict
        Per column: ``label``, ``eigenvalue``, ``energy`` (share of the nontrivial energy
        ``||U^T F||^2`` of the fitted patterns), ``rank`` (by energy), ``n_fitted``.
    summary : dict
        ``n_graph``, ``n_patterns`` (fitted), ``captured_energy``, ``extended`` (how many
        scene superpoints were interpolated).
    """
    F = np.asarray(graph_features, dtype=np.float64)
    if F.ndim != 2 or F.shape[0] < 3:
        raise InputError(f"graph_features: expected shape (n_graph >= 3, n_features), got "
                         f"{F.shape}")
    if scene_features is None and scene_rows is None:
        raise InputError("superpoint_patterns: give scene_features or scene_rows")
    if isinstance(n_show, bool) or not isinstance(n_show, (int, np.integer)) or n_show < 1:
        raise InputError(f"n_show: expected an int >= 1, got {n_show!r}")
    F = _unit(F)
    grouper.set_params(keep_eigenvectors=True)
    if getattr(grouper, "eigenvectors_", None) is None:
        grouper.fit(F.astype(np.float32))
    U = np.asarray(grouper.eigenvectors_, np.float64)          # (n_graph_used, p)
    used = np.asarray(grouper.graph_indices_, np.int64)
    Fg = F[used]
    energy = np.sum((U.T @ Fg) ** 2, axis=1)
    total = float(energy.sum()) or 1.0
    keep = np.argsort(-energy, kind="stable")[:int(n_show)]
    Uk = U[:, keep]
    row_of = np.full(F.shape[0], -1, np.int64)
    row_of[used] = np.arange(used.size)

    if scene_rows is not None:
        rows = np.asarray(scene_rows, np.int64)
        graph_row = np.where(rows >= 0, row_of[np.maximum(rows, 0)], -1)
    else:
        graph_row = None
    if scene_features is not None:
        Q = _unit(np.asarray(scene_features, dtype=np.float64))
        if Q.ndim != 2 or Q.shape[1] != F.shape[1]:
            raise InputError(f"scene_features: expected shape (n_scene, {F.shape[1]}), got "
                             f"{Q.shape}")
    else:
        Q = F[np.maximum(np.asarray(scene_rows, np.int64), 0)]
    n_scene = Q.shape[0]
    if graph_row is None:
        graph_row = np.full(n_scene, -1, np.int64)
    values = np.zeros((n_scene, keep.size), np.float64)
    inside = graph_row >= 0
    values[inside] = Uk[graph_row[inside]]
    # Without features, a scene superpoint that is not a graph row (no feature) stays 0.
    outside = np.flatnonzero(~inside) if scene_features is not None else np.zeros(0, np.int64)
    if outside.size:
        k = int(min(n_neighbors, Fg.shape[0]))
        idx, dist = _nearest(Fg, Q[outside], k)
        gamma = grouper.gamma if grouper.gamma != "auto" else 1.0 / F.shape[1]
        w = np.exp(-float(gamma) * dist)
        w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
        values[outside] = np.einsum("qk,qkp->qp", w, Uk[idx])
    lam = np.asarray(grouper.eigenvalues_, np.float64)[keep]
    info = [{"label": f"#{r + 1}: {100 * energy[keep[r]] / total:.1f} % energy, "
                      f"frequency {lam[r]:.3g}",
             "eigenvalue": float(lam[r]), "energy": float(energy[keep[r]] / total),
             "rank": r + 1, "n_fitted": int(U.shape[1])} for r in range(keep.size)]
    summary = {"n_graph": int(used.size), "n_patterns": int(U.shape[1]),
               "captured_energy": float(grouper.captured_energy_),
               "extended": int(outside.size)}
    return values.astype(np.float32), info, summary
