"""PNG plots: the confusion matrix of an evaluation and the global patterns of a grouping.

Figures are drawn with matplotlib's Agg canvas directly (no ``pyplot``, no display, no
change to the process's matplotlib backend) and written atomically.

The global patterns (DESIGN.md §2, step 5) are the eigenvectors ``u_k`` of the normalised
Laplacian of the superpoint graph, ordered by their eigenvalue (graph frequency). Two views
of them are drawn:

- the *energy* of each pattern, ``||u_k^T F||^2``, the squared norm of the frequency
  feature of pattern ``k`` (:func:`pattern_energy`): how much of the superpoint features
  the pattern carries;
- each class's *frequency signature* (:func:`pattern_signatures`): the energy, in each
  pattern, of the class's indicator mean, ``sig[c, k] = (u_k^T 1_c / |c|)^2``. A class
  whose superpoints share a low-frequency pattern's sign and magnitude has a large entry
  there; the signatures of well-separated classes peak on different patterns.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from logosp.exceptions import InputError
from logosp.utils.atomic import atomic_path

__all__ = [
    "pattern_energy",
    "pattern_signatures",
    "plot_confusion",
    "plot_global_patterns",
    "plot_grouper_patterns",
]

_NORMALIZE = ("rows", "columns", None)


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        # The temporary name ends in .tmp, so the format is given explicitly.
        fig.savefig(tmp, format="png", bbox_inches="tight")
    return path


def _check_names(class_names, n: int, what: str) -> list:
    if class_names is None:
        return [str(i) for i in range(n)]
    names = [str(c) for c in class_names]
    if len(names) != n:
        raise InputError(f"class_names: {len(names)} names for {n} {what}")
    return names


def plot_confusion(confusion, class_names: Sequence[str] | None, path, *,
                   normalize: str | None = "rows", title: str | None = None) -> Path:
    """Heat map of a confusion matrix as PNG.

    Parameters
    ----------
    confusion : array-like of shape (C, C), non-negative counts
        As :func:`~logosp.evaluation.segmentation_metrics` returns it: rows are the matched
        predicted classes, columns the true classes.
    class_names : sequence of str or None
        C names (None: ``0 .. C-1``).
    path : str or PathLike
        PNG file (written atomically; folders created).
    normalize : {"rows", "columns", None}, default="rows"
        ``"rows"``: each predicted class's row sums to 1 (where the points predicted as a
        class truly belong; the diagonal is the per-class precision). ``"columns"``: each
        true class sums to 1 (the diagonal is the per-class accuracy). ``None``: counts.
        An all-zero row or column stays zero.
    title : str, optional

    Returns
    -------
    Path
    """
    cm = np.asarray(confusion)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1] or cm.shape[0] < 1:
        raise InputError(f"confusion: expected a square (C, C) matrix, got shape {cm.shape}")
    if cm.dtype.kind not in "iuf" or not np.all(np.isfinite(cm)) or np.any(cm < 0):
        raise InputError("confusion: expected finite non-negative counts")
    if normalize not in _NORMALIZE:
        raise InputError(f"normalize: expected one of {_NORMALIZE}, got {normalize!r}")
    n = cm.shape[0]
    names = _check_names(class_names, n, "classes")
    m = cm.astype(np.float64)
    if normalize == "rows":
        s = m.sum(axis=1, keepdims=True)
        m = np.divide(m, s, out=np.zeros_like(m), where=s > 0)
    elif normalize == "columns":
        s = m.sum(axis=0, keepdims=True)
        m = np.divide(m, s, out=np.zeros_like(m), where=s > 0)
    size = max(4.0, 0.45 * n + 2.5)
    fig = _figure(size + 1.0, size)
    ax = fig.add_subplot(1, 1, 1)
    vmax = 1.0 if normalize else max(float(m.max()), 1.0)
    im = ax.imshow(m, cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest")
    ax.set_xticks(range(n))
    ax.set_xticklabels(names, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(n))
    ax.set_yticklabels(names, fontsize=8)
    ax.set_xlabel("true class")
    ax.set_ylabel("predicted class (Hungarian-matched)")
    if n <= 25:
        for i in range(n):
            for j in range(n):
                v = m[i, j]
                if v > 0:
                    text = f"{v:.2f}" if normalize else f"{round(v):d}"
                    ax.text(j, i, text, ha="center", va="center", fontsize=6,
                            color="black" if v > 0.6 * vmax else "white")
    label = {"rows": "share of the predicted class", "columns": "share of the true class",
             None: "points"}[normalize]
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label=label)
    ax.set_title(title or "confusion matrix")
    return _save_png(fig, path)


def _check_eigenvectors(eigenvectors) -> np.ndarray:
    U = np.asarray(eigenvectors)
    if U.ndim != 2 or U.shape[0] < 1 or U.shape[1] < 1 or U.dtype.kind != "f" \
            or not np.all(np.isfinite(U)):
        raise InputError(f"eigenvectors: expected a finite float (n_nodes, n_patterns) array, "
                         f"got {U.dtype} {U.shape}")
    return U.astype(np.float64, copy=False)


def pattern_energy(eigenvectors, features) -> np.ndarray:
    """Energy ``||u_k^T F||^2`` of each pattern in the node features.

    Parameters
    ----------
    eigenvectors : ndarray of shape (n_nodes, n_patterns)
        The patterns ``u_k`` as columns (e.g. ``GFTGrouper.eigenvectors_``).
    features : ndarray of shape (n_nodes, n_features)
        The graph's node features (e.g. ``X[GFTGrouper.graph_indices_]``).

    Returns
    -------
    ndarray of shape (n_patterns,), dtype float64
    """
    U = _check_eigenvectors(eigenvectors)
    F = np.asarray(features)
    if F.ndim != 2 or F.shape[0] != U.shape[0] or F.dtype.kind not in "iuf":
        raise InputError(f"features: expected a numeric ({U.shape[0]}, n_features) array "
                         f"matching the eigenvectors' rows, got {F.dtype} {F.shape}")
    P = U.T @ F.astype(np.float64)
    return np.einsum("ij,ij->i", P, P)


def pattern_signatures(eigenvectors, labels, n_classes: int) -> np.ndarray:
    """Frequency signature of each class: ``sig[c, k] = (u_k^T 1_c / |c|)^2``.

    The squared mean of pattern ``k`` over the nodes of class ``c`` (the energy, in pattern
    ``k``, of the class's normalised indicator), so each class gets one non-negative value
    per pattern.

    Parameters
    ----------
    eigenvectors : ndarray of shape (n_nodes, n_patterns)
    labels : ndarray of shape (n_nodes,), int
        Class of each node in ``[0, n_classes)``; ``-1`` nodes are left out.
    n_classes : int

    Returns
    -------
    ndarray of shape (n_classes, n_patterns), dtype float64
        NaN rows for classes without a node.

    Examples
    --------
    >>> U = np.array([[1.0, 0.5], [1.0, -0.5], [0.0, 1.0]])
    >>> pattern_signatures(U, np.array([0, 0, 1]), 2)
    array([[1., 0.],
           [0., 1.]])
    """
    U = _check_eigenvectors(eigenvectors)
    y = np.asarray(labels)
    if y.shape != (U.shape[0],) or y.dtype.kind not in "iu":
        raise InputError(f"labels: expected an integer array of shape ({U.shape[0]},), got "
                         f"{y.dtype} {y.shape}")
    if isinstance(n_classes, bool) or not isinstance(n_classes, (int, np.integer)) or n_classes < 1:
        raise InputError(f"n_classes: expected an int >= 1, got {n_classes!r}")
    y = y.astype(np.int64)
    if y.size and (y.min() < -1 or y.max() >= n_classes):
        raise InputError(f"labels: ids must lie in [-1, {n_classes}), got "
                         f"[{int(y.min())}, {int(y.max())}]")
    keep = y >= 0
    sums = np.zeros((n_classes, U.shape[1]), dtype=np.float64)
    np.add.at(sums, y[keep], U[keep])
    counts = np.bincount(y[keep], minlength=n_classes).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / counts[:, None]
    means[counts == 0] = np.nan
    return means ** 2


def plot_global_patterns(eigenvalues, pattern_energy, class_signatures, path, *,
                         class_names: Sequence[str] | None = None,
                         title: str | None = None) -> Path:
    """The global patterns over frequency: their energies and each class's signature (PNG).

    Patterns are drawn in ascending eigenvalue (graph frequency) order. Top panel: the
    energy ``||u_k^T F||^2`` of each pattern (log scale) with its eigenvalue on the right
    axis. Bottom panel: the class signatures (:func:`pattern_signatures`), each row scaled
    to its maximum so that every class's profile over frequency is visible.

    Parameters
    ----------
    eigenvalues : ndarray of shape (n_patterns,)
        Laplacian eigenvalue of each pattern (``GFTGrouper.eigenvalues_``).
    pattern_energy : ndarray of shape (n_patterns,)
        Energy of each pattern (:func:`pattern_energy`).
    class_signatures : ndarray of shape (n_classes, n_patterns)
        Non-negative; NaN rows (classes without nodes) are drawn blank.
    path : str or PathLike
        PNG file (atomic).
    class_names : sequence of str, optional
    title : str, optional

    Returns
    -------
    Path
    """
    lam = np.asarray(eigenvalues, dtype=np.float64).reshape(-1) if np.ndim(eigenvalues) else None
    if lam is None or lam.size < 1 or not np.all(np.isfinite(lam)):
        raise InputError("eigenvalues: expected a non-empty finite 1-D array")
    k = lam.size
    e = np.asarray(pattern_energy, dtype=np.float64)
    if e.shape != (k,) or not np.all(np.isfinite(e)) or np.any(e < 0):
        raise InputError(f"pattern_energy: expected {k} finite non-negative values (one per "
                         f"eigenvalue), got shape {e.shape}")
    sig = np.asarray(class_signatures, dtype=np.float64)
    if sig.ndim != 2 or sig.shape[1] != k or sig.shape[0] < 1:
        raise InputError(f"class_signatures: expected shape (n_classes, {k}), got {sig.shape}")
    if np.any(sig[np.isfinite(sig)] < 0) or np.any(np.isinf(sig)):
        raise InputError("class_signatures: expected non-negative values (NaN for empty classes)")
    names = _check_names(class_names, sig.shape[0], "class signature rows")
    order = np.argsort(lam, kind="stable")
    lam, e, sig = lam[order], e[order], sig[:, order]
    with np.errstate(invalid="ignore", divide="ignore"):
        peak = np.nanmax(np.where(np.isnan(sig), -np.inf, sig), axis=1, keepdims=True)
        shown = np.where(peak > 0, sig / peak, 0.0)
    shown[np.isnan(sig).all(axis=1)] = np.nan
    n_cls = sig.shape[0]
    fig = _figure(10.0, 3.0 + 0.25 * n_cls + 1.0)
    gs = fig.add_gridspec(2, 2, height_ratios=[3.0, max(1.5, 0.25 * n_cls)],
                          width_ratios=[40, 1], hspace=0.12, wspace=0.03)
    ax = fig.add_subplot(gs[0, 0])
    x = np.arange(k)
    floor = e[e > 0].min() * 0.5 if np.any(e > 0) else 1e-12
    ax.bar(x, np.maximum(e, floor), width=1.0, color="tab:blue", linewidth=0)
    ax.set_yscale("log")
    ax.set_xlim(-0.5, k - 0.5)
    ax.set_ylabel("pattern energy ||u_k^T F||^2")
    ax.tick_params(labelbottom=False)
    ax2 = ax.twinx()
    ax2.plot(x, lam, color="tab:red", linewidth=1.0)
    ax2.set_ylabel("eigenvalue (frequency)", color="tab:red")
    ax2.tick_params(axis="y", colors="tab:red")
    ax.set_title(title or f"global patterns ({k}, by ascending frequency)")
    axs = fig.add_subplot(gs[1, 0], sharex=ax)
    im = axs.imshow(np.ma.masked_invalid(shown), aspect="auto", cmap="magma", vmin=0.0,
                    vmax=1.0, interpolation="nearest", extent=(-0.5, k - 0.5, n_cls - 0.5, -0.5))
    axs.set_yticks(range(n_cls))
    axs.set_yticklabels(names, fontsize=7)
    axs.set_xlabel("pattern (ascending eigenvalue)")
    cax = fig.add_subplot(gs[1, 1])
    fig.colorbar(im, cax=cax, label="signature / class max")
    return _save_png(fig, path)


def plot_grouper_patterns(grouper, X, path, *, labels=None, n_classes: int | None = None,
                          class_names: Sequence[str] | None = None,
                          title: str | None = None) -> Path:
    """:func:`plot_global_patterns` of a fitted :class:`~logosp.grouping.GFTGrouper`.

    Parameters
    ----------
    grouper : GFTGrouper
        Fitted with ``keep_eigenvectors=True``.
    X : ndarray of shape (n_samples, n_features)
        The features it was fitted on (the graph rows are ``X[grouper.graph_indices_]``).
    path : str or PathLike
    labels : ndarray of shape (n_samples,), int, optional
        Class of every row for the signatures, e.g. the majority true class of each
        superpoint (``-1`` left out). Default: the grouper's own classes of the graph rows
        (``graph_labels_``).
    n_classes : int, optional
        Default: ``len(class_names)``, else ``grouper.n_classes``.
    class_names, title
        As :func:`plot_global_patterns`.

    Returns
    -------
    Path
    """
    U = getattr(grouper, "eigenvectors_", None)
    gidx = getattr(grouper, "graph_indices_", None)
    if U is None or gidx is None:
        raise InputError("grouper: expected a fitted GFTGrouper with keep_eigenvectors=True")
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[0] <= int(np.max(gidx, initial=-1)):
        raise InputError(f"X: expected the (n_samples, n_features) matrix the grouper was "
                         f"fitted on, got shape {X.shape}")
    if labels is None:
        y = np.asarray(grouper.graph_labels_)
    else:
        y = np.asarray(labels)
        if y.shape != (X.shape[0],):
            raise InputError(f"labels: expected shape ({X.shape[0]},), got {y.shape}")
        y = y[gidx]
    if n_classes is None:
        n_classes = len(class_names) if class_names is not None else int(grouper.n_classes)
    # The grouper L2-normalises the rows before building the graph; the energy is of those.
    Fg = X[gidx].astype(np.float64)
    norms = np.linalg.norm(Fg, axis=1, keepdims=True)
    energy = pattern_energy(U, Fg / np.maximum(norms, 1e-12))
    sig = pattern_signatures(U, y, n_classes)
    return plot_global_patterns(grouper.eigenvalues_, energy, sig, path,
                                class_names=class_names, title=title)
