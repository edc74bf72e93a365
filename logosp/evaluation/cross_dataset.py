"""Cross-dataset evaluation: class centroids from another dataset's features.

The paper's "ScanNet to S3DIS" protocol (Sec. 4.5): the model trained on one dataset
extracts superpoint features from *that* dataset's training split; K-means clusters them into
as many centroids as the *other* dataset has classes, and these centroids classify the other
dataset's points (:func:`centroids_from_features`).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import numpy as np

from logosp.evaluation.predict import _eval_settings, scene_names
from logosp.exceptions import CorruptFileError, InputError
from logosp.grouping.kmeans import kmeans
from logosp.grouping.superpoint_table import normalize_rows, pool_superpoint_features
from logosp.models.network import point_features
from logosp.superpoints import grow_superpoints
from logosp.utils.progress import progress
from logosp.utils.random import derive_seed

__all__ = ["superpoint_features", "centroids_from_features"]


def superpoint_features(model, store, names: Sequence[str] | None = None, *, cfg,
                        grow_to="auto", points_per_scene: int = 2000, random_state=0,
                        show_progress: bool = True) -> dict:
    """The network's unit features per superpoint (or per sampled point) of a split.

    Parameters
    ----------
    model : torch.nn.Module
    store : SceneStore
    names : sequence of str, optional
        Default: all scenes.
    cfg : Config
        ``network.voxel_size``, ``network.input`` and ``growing.m_last``.
    grow_to : "auto", int or None, default="auto"
        Scenes with a ``superpoints`` array: grow them on the network's features to this
        many per scene (:func:`~logosp.superpoints.grow_superpoints`, as the training
        rounds do); ``"auto"`` = ``cfg.growing.m_last`` (the last round's count), ``None``
        = use the stored superpoints as they are.
    points_per_scene : int, default=2000
        Scenes without superpoints contribute this many random points (all when fewer).
    random_state : int, default=0
        Seeds the growing K-means and the point sample (per scene, from ``(seed, name)``).
    show_progress : bool, default=True

    Returns
    -------
    dict
        ``features`` (S, D) float32 unit rows; ``labels`` (S,) int64, the majority true
        class of each superpoint or the sampled point's class (``-1`` unlabelled);
        ``scene`` (S,) int64 index into ``names``; ``names``; ``n_superpoint_scenes`` and
        ``n_point_scenes``.
    """
    voxel, mode = _eval_settings(cfg)
    if grow_to == "auto":
        grow_to = int(cfg.growing.m_last)
    if grow_to is not None and (isinstance(grow_to, bool) or not isinstance(grow_to, numbers.Integral)
                                or grow_to < 1):
        raise InputError(f"grow_to: expected 'auto', None or an int >= 1, got {grow_to!r}")
    if isinstance(points_per_scene, bool) or not isinstance(points_per_scene, numbers.Integral) \
            or points_per_scene < 1:
        raise InputError(f"points_per_scene: expected an int >= 1, got {points_per_scene!r}")
    if isinstance(random_state, bool) or not isinstance(random_state, numbers.Integral):
        raise InputError(f"random_state: expected an int seed, got {random_state!r}")
    names = scene_names(store, names)
    feats, labels, scene = [], [], []
    n_sp = n_pt = 0
    for i, n in enumerate(progress(names, desc="superpoint features",
                                   disable=None if show_progress else True)):
        s = store.load(n, frames=False)
        f = point_features(model, s.xyz, s.rgb, voxel_size=voxel, input_mode=mode)
        gt = (np.asarray(s.labels, np.int64) if s.labels is not None
              else np.full(s.n_points, -1, np.int64))
        if store.has_array(n, "superpoints"):
            ids = np.asarray(store.load_array(n, "superpoints"), dtype=np.int64)
            if ids.shape != (s.n_points,):
                raise CorruptFileError(f"{store.path}: scene {n!r} has {ids.shape[0]} superpoint "
                                       f"ids for {s.n_points} points")
            if grow_to is not None and np.any(ids >= 0):
                ids = grow_superpoints(ids, f, grow_to,
                                       random_state=derive_seed(random_state, "grow", n))
            pooled, cnt, _ = pool_superpoint_features(ids, f)
            keep = cnt > 0
            # Majority true class of each superpoint over its labelled points.
            m = pooled.shape[0]
            lab = np.full(m, -1, np.int64)
            ok = (ids >= 0) & (gt >= 0)
            if ok.any():
                n_cls = int(gt.max()) + 1
                tab = np.bincount(ids[ok] * n_cls + gt[ok], minlength=m * n_cls).reshape(m, n_cls)
                has = tab.sum(1) > 0
                lab[has] = tab[has].argmax(1)
            feats.append(pooled[keep])
            labels.append(lab[keep])
            n_sp += 1
        else:
            rng = np.random.default_rng(derive_seed(random_state, "sample", n))
            take = (np.arange(s.n_points) if s.n_points <= points_per_scene
                    else np.sort(rng.choice(s.n_points, points_per_scene, replace=False)))
            feats.append(normalize_rows(f[take]))
            labels.append(gt[take])
            n_pt += 1
        scene.append(np.full(feats[-1].shape[0], i, np.int64))
    F = np.concatenate(feats).astype(np.float32)
    return {"features": F, "labels": np.concatenate(labels), "scene": np.concatenate(scene),
            "names": names, "n_superpoint_scenes": n_sp, "n_point_scenes": n_pt}


def centroids_from_features(model, store, names: Sequence[str] | None, n_classes: int,
                            random_state: int = 0, *, cfg, grow_to="auto",
                            points_per_scene: int = 2000, n_init: int = 10,
                            show_progress: bool = True) -> np.ndarray:
    """Class centroids by K-means of the model's features of one dataset's training split.

    The paper's cross-dataset protocol (Sec. 4.5): "we use the well-trained model on ScanNet
    to extract superpoint features from the ScanNet training set and cluster them into 12
    centroids via K-means; these centroids serve as a classifier for S3DIS". Scenes with a
    ``superpoints`` array give one row per (grown) superpoint, others a point sample
    (:func:`superpoint_features`).

    Parameters
    ----------
    model : torch.nn.Module
    store : SceneStore
        The dataset whose features make the centroids (the model's training dataset).
    names : sequence of str or None
        Its training split (None: all scenes).
    n_classes : int
        Centroids to make: the class count of the dataset that will be classified.
    random_state : int, default=0
        K-means seed (the authors: ``random_state=0``) and the sampling seed.
    cfg : Config
    grow_to, points_per_scene
        As :func:`superpoint_features`.
    n_init : int, default=10
        K-means restarts.
    show_progress : bool, default=True

    Returns
    -------
    centroids : ndarray of shape (n_classes, n_features), dtype float32, unit rows
    """
    if isinstance(n_classes, bool) or not isinstance(n_classes, numbers.Integral) or n_classes < 2:
        raise InputError(f"n_classes: expected an int >= 2, got {n_classes!r}")
    if isinstance(n_init, bool) or not isinstance(n_init, numbers.Integral) or n_init < 1:
        raise InputError(f"n_init: expected an int >= 1, got {n_init!r}")
    sp = superpoint_features(model, store, names, cfg=cfg, grow_to=grow_to,
                             points_per_scene=points_per_scene, random_state=random_state,
                             show_progress=show_progress)
    X = sp["features"]
    if X.shape[0] < n_classes:
        raise InputError(f"{store.path}: {X.shape[0]} superpoint features for {n_classes} "
                         "centroids; use more scenes or more points per scene")
    _, centers = kmeans(X, int(n_classes), n_init=int(n_init), random_state=int(random_state))
    return normalize_rows(centers)
