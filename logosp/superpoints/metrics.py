"""Quality of superpoints against ground-truth labels: purity (two definitions), boundary recall,
and count/size statistics.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from logosp.exceptions import InputError
from logosp.superpoints._common import check_ids, check_int, check_positive, check_xyz

__all__ = ["boundary_recall", "majority_labels", "purity", "purity_miou", "superpoint_stats"]


def _check_labels(labels, n: int, ignore_index: int) -> np.ndarray:
    lab = np.asarray(labels)
    if lab.ndim == 2 and lab.shape[1] == 1:
        lab = lab[:, 0]  # SemanticKITTI-style (N, 1) columns
    if lab.ndim != 1 or lab.shape[0] != n:
        raise InputError(f"labels: expected shape ({n},) to match ids, got {lab.shape}")
    if lab.dtype.kind not in "iu":
        raise InputError(f"labels: expected integer class ids, got dtype {lab.dtype}")
    lab = lab.astype(np.int64)
    lab = np.where(lab == ignore_index, -1, lab)
    if lab.size and lab.min() < -1:
        raise InputError(f"labels: class ids must be >= 0 (or ignore_index={ignore_index}); "
                         f"got {lab.min()}")
    return lab


def _histogram(ids, lab):
    m = (ids >= 0) & (lab >= 0)
    if not m.any():
        return None, m
    n_sp = int(ids[m].max()) + 1
    n_cls = int(lab[m].max()) + 1
    h = np.bincount(ids[m] * n_cls + lab[m], minlength=n_sp * n_cls).reshape(n_sp, n_cls)
    return h, m


def purity(ids, labels, ignore_index: int = -1) -> float:
    """Share of labelled points whose superpoint's majority label is their own label.

    Parameters
    ----------
    ids : array-like of shape (n_points,)
        Superpoint ids, -1 for dropped points (not counted).
    labels : array-like of shape (n_points,)
        Ground-truth class ids; ``ignore_index`` marks unlabelled points (not counted, and not
        voting for the majority).
    ignore_index : int, default=-1

    Returns
    -------
    float
        In [0, 1]; NaN when no point is both labelled and in a superpoint.

    Examples
    --------
    >>> purity([0, 0, 0, 1, 1, -1], [3, 3, 4, 5, 5, 6])
    0.8
    """
    ids = check_ids(ids)
    lab = _check_labels(labels, ids.shape[0], ignore_index)
    h, _ = _histogram(ids, lab)
    if h is None:
        return float("nan")
    return float(h.max(axis=1).sum() / h.sum())


def majority_labels(ids, labels, ignore_index: int = -1) -> np.ndarray:
    """Every point takes its superpoint's majority label (ties: the smaller class id).

    Returns
    -------
    ndarray of shape (n_points,), dtype int64
        -1 for dropped points and for superpoints holding no labelled point.
    """
    ids = check_ids(ids)
    lab = _check_labels(labels, ids.shape[0], ignore_index)
    h, _ = _histogram(ids, lab)
    out = np.full(ids.shape, -1, dtype=np.int64)
    if h is None:
        return out
    major = np.where(h.sum(axis=1) > 0, h.argmax(axis=1), -1)
    has = (ids >= 0) & (ids < major.shape[0])
    out[has] = major[ids[has]]
    return out


def purity_miou(ids, labels, n_classes: int | None = None, ignore_index: int = -1) -> float:
    """Superpoint quality as the paper measures it: every point takes its superpoint's majority
    label, and the mIoU of those labels against the truth is reported (LogoSP, ScanNet val:
    76.8 at the initial resolution, 69.4 after growing to 40).

    Points without a superpoint are left out, as in the authors' script
    (``mask = sp2gt != -1``).

    Parameters
    ----------
    n_classes : int, optional
        Classes 0..n_classes-1 are scored (larger ids are ignored); default: all present.

    Returns
    -------
    float
        Mean IoU in [0, 1] over classes present in the truth or the prediction.
    """
    ids = check_ids(ids)
    lab = _check_labels(labels, ids.shape[0], ignore_index)
    pred = majority_labels(ids, lab)
    m = (pred >= 0) & (lab >= 0)
    if n_classes is None:
        n_classes = int(max(lab.max(initial=-1), pred.max(initial=-1))) + 1
    n_classes = check_int("n_classes", n_classes, minimum=1)
    m &= (lab < n_classes) & (pred < n_classes)
    if not m.any():
        return float("nan")
    conf = np.bincount(lab[m] * n_classes + pred[m], minlength=n_classes ** 2)
    conf = conf.reshape(n_classes, n_classes)
    tp = np.diag(conf).astype(np.float64)
    union = conf.sum(0) + conf.sum(1) - tp
    present = union > 0
    return float(np.mean(tp[present] / union[present]))


def boundary_recall(xyz, ids, labels, *, radius: float, ignore_index: int = -1) -> float:
    """Share of ground-truth boundary points that lie within ``radius`` of a superpoint boundary.

    A point is on a label (superpoint) boundary when one of its neighbours within ``radius``
    has another label (superpoint id). Unlabelled points neither make nor mark boundaries;
    dropped points (-1) count as a superpoint of their own.

    Returns
    -------
    float
        In [0, 1]; NaN when the labels have no boundary.
    """
    xyz = check_xyz(xyz)
    ids = check_ids(ids, n_points=xyz.shape[0])
    lab = _check_labels(labels, xyz.shape[0], ignore_index)
    radius = check_positive("radius", radius)
    pairs = cKDTree(xyz).query_pairs(radius, output_type="ndarray")
    if pairs.size == 0:
        return float("nan")
    i, j = pairs[:, 0], pairs[:, 1]
    n = xyz.shape[0]
    gt_edge = (lab[i] >= 0) & (lab[j] >= 0) & (lab[i] != lab[j])
    gt_b = np.zeros(n, dtype=bool)
    gt_b[i[gt_edge]] = True
    gt_b[j[gt_edge]] = True
    sp_edge = ids[i] != ids[j]
    sp_b = np.zeros(n, dtype=bool)
    sp_b[i[sp_edge]] = True
    sp_b[j[sp_edge]] = True
    if not gt_b.any():
        return float("nan")
    # "within radius of a superpoint boundary": the point itself or a neighbour is one.
    near = sp_b.copy()
    near[i[sp_b[j]]] = True
    near[j[sp_b[i]]] = True
    return float(near[gt_b].mean())


def superpoint_stats(ids) -> dict:
    """Count and size statistics of a superpoint labelling.

    Returns
    -------
    dict
        ``n_superpoints``, ``n_points``, ``coverage`` (share of points in a superpoint) and
        the ``min``/``median``/``mean``/``max`` superpoint size in points.
    """
    ids = check_ids(ids)
    valid = ids[ids >= 0]
    sizes = np.bincount(valid) if valid.size else np.zeros(0, np.int64)
    sizes = sizes[sizes > 0]
    out = {"n_superpoints": int(sizes.size), "n_points": int(ids.size),
           "coverage": float(valid.size / ids.size) if ids.size else float("nan")}
    if sizes.size:
        out.update(size_min=int(sizes.min()), size_median=float(np.median(sizes)),
                   size_mean=float(sizes.mean()), size_max=int(sizes.max()))
    else:
        out.update(size_min=0, size_median=float("nan"), size_mean=float("nan"), size_max=0)
    return out
