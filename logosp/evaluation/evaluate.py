"""Hungarian-matched evaluation of a trained network over a split of a scene store.

Clusters are matched to the true classes by the Hungarian method over the whole evaluated
split at once (one matching for the split, as the paper evaluates).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from logosp.evaluation.metrics import confusion_matrix, segmentation_metrics
from logosp.evaluation.predict import _check_centroids, _eval_settings, scene_names, predict_labels
from logosp.exceptions import InputError
from logosp.utils.progress import progress

__all__ = ["evaluate_store"]


def evaluate_store(model, centroids, store, names: Sequence[str] | None = None, *, cfg,
                   class_names: Sequence[str] | None = None, matching: dict | None = None,
                   show_progress: bool = True, allow_unlabelled: bool = False,
                   predictions: Callable[[str], np.ndarray] | None = None) -> dict:
    """Hungarian-matched OA / mAcc / mIoU of ``model`` with ``centroids`` over a split.

    Parameters
    ----------
    model, store, names, cfg
        The network and its run's Config (:func:`~logosp.evaluation.load_trained`), a
        :class:`~logosp.data.store.SceneStore` and the scenes to evaluate (default: all).
    centroids : ndarray of shape (n_clusters, n_features)
    class_names : sequence of str, optional
        The evaluated dataset's classes (their count is the number of evaluated classes).
        Default: ``n_clusters`` unnamed classes.
    matching : dict, optional
        A fixed ``{cluster: class}`` instead of matching on this split.
    show_progress : bool, default=True
    predictions : callable, optional
        ``predictions(name)`` -> the scene's cluster ids, shape (n_points,), int: labels
        already predicted by ``model`` (e.g. the store's ``prediction`` arrays), used instead
        of predicting again.
    allow_unlabelled : bool, default=False
        When no scene has labels, return ``{"n_scenes": 0, "n_skipped", "skipped"}`` with
        every metric None instead of raising (a job on scans of your own without labels).

    Returns
    -------
    metrics : dict
        What :func:`~logosp.evaluation.segmentation_metrics` returns over all evaluated
        points together (one matching for the split), plus ``n_scenes`` (evaluated),
        ``n_skipped`` and ``skipped`` (scenes without labels), ``n_clusters`` and
        ``per_scene`` (``{name: {"OA", "mIoU", "n_points"}}`` under the split's matching) and
        ``cluster_confusion`` (n_clusters x n_classes labelled points, nested lists).
    """
    voxel, mode = _eval_settings(cfg)
    c = _check_centroids(centroids, "centroids")
    names = scene_names(store, names)
    n_classes = len(class_names) if class_names is not None else c.shape[0]
    preds, gts, used, skipped = [], [], [], []
    for n in progress(names, desc="evaluate", disable=None if show_progress else True):
        s = store.load(n, frames=False)
        if s.labels is None:
            skipped.append(n)
            continue
        gt = np.asarray(s.labels, dtype=np.int64)
        if gt.size and gt.max() >= n_classes:
            raise InputError(f"{store.path}: scene {n!r} has class id {int(gt.max())} but "
                             f"{n_classes} classes are evaluated; give the store's class_names")
        pred = (predict_labels(model, s.xyz, s.rgb, c, voxel_size=voxel, input_mode=mode)
                if predictions is None else np.asarray(predictions(n)))
        if pred.shape != gt.shape:
            raise InputError(f"{store.path}: scene {n!r} has {gt.shape[0]} points but its "
                             f"prediction {pred.shape[0]} labels")
        # int32 halves the memory of a large split; ids are small.
        preds.append(pred.astype(np.int32))
        gts.append(gt.astype(np.int32))
        used.append(n)
    if not used and allow_unlabelled:
        return {"OA": None, "mAcc": None, "mIoU": None, "per_class_iou": None,
                "per_class_acc": None, "matching": None, "n_scenes": 0,
                "n_skipped": len(skipped), "skipped": skipped}
    if not used:
        raise InputError(f"{store.path}: none of the {len(names)} scenes has labels; nothing "
                         "to evaluate (use `logosp predict` for unlabelled scenes)")
    pred_all, gt_all = np.concatenate(preds), np.concatenate(gts)
    m = segmentation_metrics(pred_all, gt_all, n_classes, class_names=class_names,
                             matching=matching)
    # Every cluster's labelled points per class: what completes the one-to-one matching
    # to every cluster in matching.json (logosp.evaluation.matching).
    m["cluster_confusion"] = confusion_matrix(pred_all, gt_all, int(c.shape[0]),
                                              n_classes).tolist()
    per_scene = {}
    for n, p, g in zip(used, preds, gts):
        if np.all(g < 0):
            per_scene[n] = {"OA": None, "mIoU": None, "n_points": 0}
            continue
        ms = segmentation_metrics(p, g, n_classes, matching=m["matching"])
        per_scene[n] = {"OA": ms["OA"], "mIoU": ms["mIoU"], "n_points": ms["n_points"]}
    m.update(n_scenes=len(used), n_skipped=len(skipped), skipped=skipped,
             n_clusters=int(c.shape[0]), per_scene=per_scene)
    return m
