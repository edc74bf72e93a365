"""What a viewer page shows: one scene's points and the colourings drawn over them.

:func:`make_view` checks the arrays once, matches predicted clusters to the true classes
(Hungarian, as the evaluation does) when there is ground truth, and returns a
:class:`ViewData` that :func:`logosp.viewer.render_view` turns into a page.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from logosp.exceptions import InputError
from logosp.utils.validation import integer_ids

__all__ = ["ViewData", "make_view"]


@dataclass
class ViewData:
    """The arrays and names of one page (build it with :func:`make_view`).

    Attributes
    ----------
    name : str
        Scene name (the page's title).
    xyz : ndarray of shape (n_points, 3), dtype float64
    rgb : ndarray of shape (n_points, 3), dtype uint8, or None
    prediction : ndarray of shape (n_points,), dtype int64, or None
        Ids into ``prediction_names`` (-1: no prediction). With ground truth, matched
        clusters carry their class id and unmatched ones follow the classes.
    prediction_names : list of str
    ground_truth : ndarray of shape (n_points,), dtype int64, or None
        Class ids into ``class_names`` (-1: unlabelled / ignored).
    class_names : list of str
    class_iou : dict of str to float or None, or None
        Per-class IoU of the prediction (after matching), when there is ground truth.
    metrics : dict or None
        ``OA``, ``mAcc``, ``mIoU`` of the prediction on this scene.
    superpoints : ndarray of shape (n_points,), dtype int64, or None
        Superpoint id of each point (-1: none).
    patterns : ndarray of shape (n_superpoints, n_patterns), dtype float32, or None
        Each superpoint's value in each shown global pattern (row = superpoint id).
    pattern_info : list of dict
        One dict per pattern column: ``label`` (str), ``eigenvalue``, ``energy`` (share of
        the graph's nontrivial feature energy).
    notes : list of str
        Lines shown under the title (where the data came from, how patterns were made).
    """

    name: str
    xyz: np.ndarray
    rgb: Optional[np.ndarray] = None
    prediction: Optional[np.ndarray] = None
    prediction_names: list = field(default_factory=list)
    ground_truth: Optional[np.ndarray] = None
    class_names: list = field(default_factory=list)
    class_iou: Optional[dict] = None
    metrics: Optional[dict] = None
    superpoints: Optional[np.ndarray] = None
    patterns: Optional[np.ndarray] = None
    pattern_info: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def n_points(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def modes(self) -> list:
        """Colour modes this view can show, in menu order."""
        out = []
        if self.rgb is not None:
            out.append("rgb")
        if self.prediction is not None:
            out.append("prediction")
        if self.ground_truth is not None:
            out.append("ground_truth")
        if self.superpoints is not None:
            out.append("superpoints")
            if self.patterns is not None and self.patterns.shape[1] > 0:
                out.append("patterns")
        if not out:
            out.append("height")
        return out


def _ids(name: str, a, n: int) -> Optional[np.ndarray]:
    if a is None:
        return None
    arr = np.asarray(a)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.shape != (n,):
        raise InputError(f"{name}: expected shape ({n},) (one id per point), got {arr.shape}")
    arr = integer_ids(name, arr)
    return np.where(arr < 0, -1, arr)


def _scene_metrics(pred: np.ndarray, gt: np.ndarray, names: list, matching=None) -> tuple:
    """``(matching, per-class IoU, {OA, mAcc, mIoU})`` of one scene by the evaluation's rule
    (:func:`logosp.evaluation.segmentation_metrics`: Hungarian matching on the confusion,
    unmatched clusters' points are misses, mIoU over classes with a non-empty union).

    The viewer sits in the evaluation's layer and so cannot import it; a test checks that
    both give the same numbers.
    """
    from scipy.optimize import linear_sum_assignment

    c = len(names)
    keep = (gt >= 0) & (gt < c)
    n_pred = int(pred.max(initial=-1)) + 1
    ok = keep & (pred >= 0)
    cm = np.bincount(pred[ok] * c + gt[ok], minlength=max(n_pred, 1) * c).reshape(-1, c)
    if matching is None:
        rows, cols = linear_sum_assignment(cm, maximize=True)
        matching = {int(r): int(k) for r, k in zip(rows, cols)}
    conf = np.zeros((c, c), np.int64)
    for r, k in matching.items():
        if r < cm.shape[0]:
            conf[k] += cm[r]
    tp = np.diag(conf).astype(np.float64)
    gt_count = np.bincount(gt[keep], minlength=c).astype(np.float64)
    union = gt_count + conf.sum(axis=1) - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, tp / union, np.nan)
        acc = np.where(gt_count > 0, tp / gt_count, np.nan)
    n_eval = max(int(keep.sum()), 1)
    metrics = {"OA": float(tp.sum() / n_eval), "mAcc": float(np.nanmean(acc[gt_count > 0])),
               "mIoU": float(np.nanmean(iou))}
    per_class = {names[i]: (None if np.isnan(iou[i]) else float(iou[i])) for i in range(c)}
    return matching, per_class, metrics


def make_view(name: str, xyz, rgb=None, *, prediction=None, ground_truth=None,
              class_names: Optional[Sequence[str]] = None, superpoints=None, patterns=None,
              pattern_info: Sequence[dict] = (), notes: Sequence[str] = (),
              match: bool = True) -> ViewData:
    """Check one scene's arrays and build the :class:`ViewData` of its page.

    Parameters
    ----------
    name : str
    xyz : array-like of shape (n_points, 3), float
    rgb : array-like of shape (n_points, 3), uint8 (0..255) or float in [0, 1], optional
    prediction : array-like of shape (n_points,), int, optional
        Cluster (or class) ids; negative = no prediction.
    ground_truth : array-like of shape (n_points,), int, optional
        Class ids in ``[0, len(class_names))``; negative = unlabelled.
    class_names : sequence of str, optional
        Default ``class 0``, ``class 1``, ... up to the largest id.
    superpoints : array-like of shape (n_points,), int, optional
    patterns : array-like of shape (n_superpoints, n_patterns), float, optional
        Row ``s`` = superpoint ``s``'s value in each pattern (needs ``superpoints``).
    pattern_info : sequence of dict
        One per pattern column (``label``, ``eigenvalue``, ``energy``).
    notes : sequence of str
    match : bool, default=True
        With both ``prediction`` and ``ground_truth``: relabel the predicted clusters by
        Hungarian matching to the classes (the evaluation's rule) and compute per-class IoU.
        False keeps the predicted ids as class ids (they were matched already).

    Returns
    -------
    ViewData
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] < 1:
        raise InputError(f"xyz: expected shape (n_points, 3) with n_points >= 1, got {xyz.shape}")
    if not np.all(np.isfinite(xyz)):
        raise InputError(f"xyz: {int((~np.isfinite(xyz)).any(1).sum())} points have "
                         "non-finite coordinates; drop them first")
    n = xyz.shape[0]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise InputError(f"rgb: expected shape ({n}, 3), got {rgb.shape}")
        if rgb.dtype.kind == "f":
            scale = 255.0 if float(np.nanmax(rgb, initial=0)) <= 1.0 else 1.0
            rgb = np.clip(np.nan_to_num(rgb) * scale, 0, 255).round()
        rgb = rgb.astype(np.uint8)
    pred = _ids("prediction", prediction, n)
    gt = _ids("ground_truth", ground_truth, n)
    sp = _ids("superpoints", superpoints, n)
    top = max([int(a.max(initial=-1)) for a in (gt,) if a is not None] + [-1]) + 1
    if class_names is None:
        n_cls = top if gt is not None else 0
        names = [f"class {i}" for i in range(n_cls)]
    else:
        names = [str(c) for c in class_names]
        if top > len(names):
            raise InputError(f"ground_truth: class id {top - 1} but only {len(names)} class "
                             "names")
    class_iou = metrics = None
    pred_names: list = []
    if pred is not None:
        n_pred = int(pred.max(initial=-1)) + 1
        if gt is not None and match and np.any(gt >= 0):
            matching, class_iou, metrics = _scene_metrics(pred, gt, names)
            # Matched clusters take their class's id (and colour); the others follow.
            lut = np.full(max(n_pred, 1), -1, np.int64)
            for p, c in matching.items():
                lut[p] = c
            extra = [p for p in range(n_pred) if lut[p] < 0 and np.any(pred == p)]
            for k, p in enumerate(extra):
                lut[p] = len(names) + k
            pred = np.where(pred >= 0, lut[np.maximum(pred, 0)], -1)
            pred_names = names + [f"cluster {p} (unmatched)" for p in extra]
        elif gt is not None and not match:
            if n_pred > len(names):
                raise InputError(f"prediction: id {n_pred - 1} but only {len(names)} classes "
                                 "(pass match=True to match clusters to classes)")
            pred_names = list(names)
            if np.any(gt >= 0):
                _, class_iou, metrics = _scene_metrics(pred, gt, names,
                                                       {c: c for c in range(len(names))})
        else:
            # Without ground truth the ids are clusters, not classes: say so.
            pred_names = [f"cluster {i}" for i in range(n_pred)]
    pat = None
    info = list(pattern_info)
    if patterns is not None:
        if sp is None:
            raise InputError("patterns: given without superpoints (each row is a superpoint's "
                             "values)")
        pat = np.asarray(patterns, dtype=np.float32)
        if pat.ndim != 2 or pat.shape[0] < int(sp.max(initial=-1)) + 1:
            raise InputError(f"patterns: expected shape (n_superpoints >= "
                             f"{int(sp.max(initial=-1)) + 1}, n_patterns), got {pat.shape}")
        if not np.all(np.isfinite(pat)):
            raise InputError("patterns: non-finite values")
        if len(info) != pat.shape[1]:
            info = info[:pat.shape[1]] + [{"label": f"pattern {k}"}
                                          for k in range(len(info), pat.shape[1])]
    return ViewData(name=str(name), xyz=xyz, rgb=rgb, prediction=pred,
                    prediction_names=pred_names, ground_truth=gt, class_names=names,
                    class_iou=class_iou, metrics=metrics, superpoints=sp, patterns=pat,
                    pattern_info=info, notes=[str(x) for x in notes])
