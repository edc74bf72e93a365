"""Global frequency patterns of a trained network's superpoint features, as a PNG."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from logosp.evaluation.cross_dataset import superpoint_features
from logosp.evaluation.plots import plot_grouper_patterns
from logosp.exceptions import InputError
from logosp.grouping.superpoint_table import make_grouper

__all__ = ["plot_store_patterns"]


def plot_store_patterns(model, store, names: Sequence[str] | None, path, *, cfg,
                        method: str = "sparse", class_names: Sequence[str] | None = None,
                        grow_to="auto", random_state: int = 0,
                        show_progress: bool = True) -> dict:
    """Group a split's superpoint features in the graph-frequency domain and plot its global
    patterns (:func:`~logosp.evaluation.plot_grouper_patterns`) as PNG.

    The model's features are pooled per (grown) superpoint (:func:`superpoint_features`),
    grouped by a :class:`~logosp.grouping.GFTGrouper` built from ``cfg.grouper``
    (:func:`logosp.grouping.make_grouper`), and each class's frequency signature is
    drawn for the *true* classes (majority label of each superpoint) when the scenes have
    labels, else for the grouper's own classes.

    Parameters
    ----------
    model, store, names, cfg, grow_to, random_state, show_progress
        As :func:`superpoint_features`.
    path : str or PathLike
        PNG file.
    method : {"sparse", "dense"}, default="sparse"
        The grouper's path (the dense one costs O(S^3)).
    class_names : sequence of str, optional
        The store's classes (their count sizes the signature rows of the true classes).

    Returns
    -------
    info : dict
        ``path``, ``n_superpoints``, ``n_patterns``, ``captured_energy`` and ``signatures``
        (``"true classes"`` or ``"grouper classes"``).
    """
    if method not in ("sparse", "dense"):
        raise InputError(f"method: expected 'sparse' or 'dense' (a GFT grouper), got {method!r}")
    sp = superpoint_features(model, store, names, cfg=cfg, grow_to=grow_to,
                             random_state=random_state, show_progress=show_progress)
    X = sp["features"]
    est = make_grouper(method, cfg.grouper, X.shape[0])
    est.set_params(keep_eigenvectors=True)
    est.fit(X)
    labels = sp["labels"]
    truth = bool(np.any(labels >= 0))
    if truth:
        n_true = len(class_names) if class_names is not None else int(labels.max()) + 1
        names_shown = class_names
    else:
        labels, n_true, names_shown = None, int(cfg.grouper.n_classes), None
    title = (f"global patterns of {X.shape[0]} superpoints ({est.n_patterns_} patterns, "
             f"{100 * est.captured_energy_:.1f} % of the energy); signatures of the "
             f"{'true' if truth else 'grouper'} classes")
    plot_grouper_patterns(est, X, path, labels=labels, n_classes=n_true,
                          class_names=names_shown, title=title)
    return {"path": str(path), "n_superpoints": int(X.shape[0]),
            "n_patterns": int(est.n_patterns_), "captured_energy": float(est.captured_energy_),
            "signatures": "true classes" if truth else "grouper classes"}
