"""Segmentation metrics with Hungarian matching of predicted clusters to classes.

Unsupervised predictions carry cluster ids, not class ids. As GrowSP and LogoSP evaluate,
the confusion matrix between clusters and classes is matched one-to-one by the Hungarian
method (maximising the matched points), predictions are relabelled, and OA, mAcc, mIoU and
per-class IoU are computed over the evaluated classes. With more clusters than classes the
unmatched clusters count as wrong for every class (their points are false negatives).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from logosp.exceptions import InputError
from logosp.utils.validation import integer_ids

__all__ = ["confusion_matrix", "hungarian_match", "segmentation_metrics"]


def _check_labels(name: str, a) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 1:
        arr = arr.reshape(-1) if arr.ndim == 2 and 1 in arr.shape else arr
    if arr.ndim != 1:
        raise InputError(f"{name}: expected a 1-D array of ids, got shape {np.shape(a)}")
    return integer_ids(name, arr)


def confusion_matrix(pred, gt, n_pred: int, n_classes: int, ignore_index: int = -1) -> np.ndarray:
    """Counts ``C[p, g]`` of points predicted ``p`` with true class ``g``.

    Parameters
    ----------
    pred : ndarray of shape (N,), int
        Predicted ids in ``[0, n_pred)``; negative ids count as "no prediction".
    gt : ndarray of shape (N,), int
        True class ids in ``[0, n_classes)``; ``ignore_index`` is skipped.

    Returns
    -------
    cm : ndarray of shape (n_pred, n_classes), dtype int64
        Points with a negative prediction are not in ``cm``; they still count as misses in
        :func:`segmentation_metrics`.
    """
    pred = _check_labels("pred", pred)
    gt = _check_labels("gt", gt)
    keep = (gt != ignore_index) & (pred >= 0)
    if np.any(pred[keep] >= n_pred):
        raise InputError(f"pred: id {pred[keep].max()} >= n_pred={n_pred}")
    if np.any((gt[keep] < 0) | (gt[keep] >= n_classes)):
        bad = gt[keep][(gt[keep] < 0) | (gt[keep] >= n_classes)][0]
        raise InputError(f"gt: class id {bad} outside [0, {n_classes}) and not the ignore "
                         f"index {ignore_index}")
    flat = pred[keep] * n_classes + gt[keep]
    return np.bincount(flat, minlength=n_pred * n_classes).reshape(n_pred, n_classes)


def hungarian_match(cm: np.ndarray) -> dict:
    """One-to-one matching of predicted ids (rows) to classes (columns) maximising the
    matched count. Returns ``{pred_id: class_id}`` for the matched rows; with more rows
    than columns some predicted ids stay unmatched."""
    rows, cols = linear_sum_assignment(cm, maximize=True)
    return {int(r): int(c) for r, c in zip(rows, cols)}


def segmentation_metrics(pred, gt, num_classes: int, ignore_index: int = -1,
                         class_names: Optional[Sequence[str]] = None,
                         matching: Optional[dict] = None) -> dict:
    """OA, mAcc, mIoU and per-class IoU after Hungarian matching.

    Parameters
    ----------
    pred : ndarray of shape (N,), int
        Cluster ids (any count >= 1; need not be contiguous). Negative ids mean "no
        prediction" and count as wrong.
    gt : ndarray of shape (N,), int
        Class ids in ``[0, num_classes)`` or ``ignore_index``.
    num_classes : int
        Number of evaluated classes.
    ignore_index : int, default=-1
        Ground-truth id excluded from every metric.
    class_names : sequence of str, optional
        Keys of ``per_class_iou``; default ``"0"``, ``"1"``, ...
    matching : dict, optional
        A fixed ``{pred_id: class_id}`` (e.g. from the training split) instead of matching
        on this data.

    Returns
    -------
    metrics : dict
        ``OA``, ``mAcc``, ``mIoU`` (fractions in [0, 1]; mAcc averages over the classes
        present in ``gt``, mIoU over the classes with a non-empty union, as GrowSP's
        evaluation does, so a class predicted but absent counts as 0), ``per_class_iou`` (name -> IoU, NaN for a class absent
        from both ``gt`` and the matched predictions), ``per_class_acc``, ``matching``
        (pred id -> class id), ``confusion`` (num_classes x num_classes, rows = matched
        prediction), ``n_points`` evaluated.

    Examples
    --------
    >>> m = segmentation_metrics([1, 1, 0, 0, 2], [0, 0, 1, 1, 1], num_classes=2)
    >>> round(m["OA"], 2), m["matching"]
    (0.8, {0: 1, 1: 0})
    """
    pred = _check_labels("pred", pred)
    gt = _check_labels("gt", gt)
    if pred.shape != gt.shape:
        raise InputError(f"pred and gt: lengths differ ({pred.shape[0]} vs {gt.shape[0]})")
    if num_classes < 1:
        raise InputError(f"num_classes: must be >= 1, got {num_classes}")
    names = list(class_names) if class_names is not None else [str(i) for i in range(num_classes)]
    if len(names) != num_classes:
        raise InputError(f"class_names: {len(names)} names for {num_classes} classes")
    valid = gt != ignore_index
    if not np.any(valid):
        raise InputError("gt: every point is ignored; nothing to evaluate")
    uniq, remapped = np.unique(np.where(pred >= 0, pred, -1), return_inverse=True)
    # Compact cluster ids so large or sparse ids (e.g. superpoint ids) stay cheap.
    has_none = uniq[0] < 0
    compact = remapped - (1 if has_none else 0)
    ids = uniq[1:] if has_none else uniq
    cm = confusion_matrix(compact, gt, max(len(ids), 1), num_classes, ignore_index)
    if matching is None:
        match_c = hungarian_match(cm)
        matching_out = {int(ids[r]): c for r, c in match_c.items()}
    else:
        matching_out = {int(k): int(v) for k, v in matching.items()}
        match_c = {int(np.searchsorted(ids, k)): v for k, v in matching_out.items()
                   if k in set(ids.tolist())}
    # Confusion over classes: matched rows moved to their class; unmatched rows dropped,
    # so their points are false negatives of their true class.
    conf = np.zeros((num_classes, num_classes), dtype=np.int64)
    for r, c in match_c.items():
        conf[c] += cm[r]
    n_eval = int(valid.sum())
    tp = np.diag(conf).astype(np.float64)
    gt_count = np.bincount(gt[valid], minlength=num_classes).astype(np.float64)
    pred_count = conf.sum(axis=1).astype(np.float64)
    union = gt_count + pred_count - tp
    present = gt_count > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, tp / union, np.nan)
        acc = np.where(gt_count > 0, tp / gt_count, np.nan)
    return {
        "OA": float(tp.sum() / n_eval),
        "mAcc": float(np.nanmean(acc[present])),
        "mIoU": float(np.nanmean(iou)),
        "per_class_iou": {names[i]: (None if np.isnan(iou[i]) else float(iou[i]))
                          for i in range(num_classes)},
        "per_class_acc": {names[i]: (None if np.isnan(acc[i]) else float(acc[i]))
                          for i in range(num_classes)},
        "matching": matching_out,
        "confusion": conf.tolist(),
        "n_points": n_eval,
    }
