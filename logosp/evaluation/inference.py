"""Inference with a trained network: load a checkpoint, evaluate a store, predict labels.

At test time there are no superpoints (DESIGN.md §2, step 7): every point takes the class
of the centroid closest in cosine to its network feature, and clusters are matched to the
true classes by the Hungarian method over the whole evaluated split.

Cross-dataset evaluation (the paper's "ScanNet to S3DIS" protocol, Sec. 4.5): the model
trained on one dataset extracts superpoint features from *that* dataset's training split;
K-means clusters them into as many centroids as the *other* dataset has classes, and these
centroids classify the other dataset's points (:func:`centroids_from_features`).
"""

from __future__ import annotations

import hashlib
import numbers
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from logosp.exceptions import CorruptFileError, InputError, LogospError
from logosp.utils.atomic import atomic_path
from logosp.utils.progress import progress
from logosp.utils.random import derive_seed

__all__ = [
    "centroids_from_features",
    "checkpoint_digest",
    "evaluate_store",
    "load_trained",
    "plot_store_patterns",
    "predict_labels",
    "predict_store",
    "superpoint_features",
]

_REQUIRED_KEYS = ("model", "config", "model_planes")


def checkpoint_digest(path) -> str:
    """First 16 hex digits of the SHA-256 of a checkpoint file: names the weights that made
    a prediction (stored with it, so a rerun with other weights recomputes)."""
    path = Path(path)
    if not path.is_file():
        raise CorruptFileError(f"{path}: checkpoint not found")
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _resolve_device(device) -> torch.device:
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}"
                         ) from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device: {device!r} asked for but CUDA is not available here; use "
                         "'cpu' or 'auto'")
    return dev


def _check_centroids(centroids, where: str) -> np.ndarray:
    c = np.asarray(centroids)
    if c.ndim != 2 or c.shape[0] < 2 or c.dtype.kind != "f" or not np.all(np.isfinite(c)):
        raise InputError(f"{where}: expected finite float class centroids of shape "
                         f"(n_classes >= 2, n_features), got {c.dtype} {c.shape}")
    norms = np.linalg.norm(c.astype(np.float64), axis=1)
    if np.any(norms == 0):
        raise InputError(f"{where}: centroid {int(np.argmin(norms))} is all zeros")
    return (c / norms[:, None]).astype(np.float32)


def load_trained(checkpoint_path, *, require_centroids: bool = True, device="cpu",
                 return_info: bool = False):
    """Rebuild the trained network and its classifier from a training checkpoint.

    Parameters
    ----------
    checkpoint_path : str or PathLike
        A ``checkpoint.pt`` written by :func:`logosp.training.checkpoint.save_checkpoint`.
    require_centroids : bool, default=True
        Refuse a distillation-phase checkpoint (it has no class centroids). False returns
        ``centroids=None`` for it: the caller brings its own (e.g.
        :func:`centroids_from_features`, the "K-means on distilled features" ablation).
    device : str or torch.device, default="cpu"
        Where the model lives; ``"auto"`` picks CUDA when present.
    return_info : bool, default=False
        Also return a fifth item, ``info``: the checkpoint's ``phase``, ``round``, ``epoch``,
        ``grouper`` and ``config_hash``.

    Returns
    -------
    model : torch.nn.Module
        :class:`~logosp.models.Res16FPN18` with the checkpoint's weights, in eval mode.
    centroids : ndarray of shape (n_classes, n_features), dtype float32, or None
        Unit class centroids of the checkpoint's segmentation round.
    cfg : logosp.config.Config
        The run's configuration (voxel size, input mode, class count).
    class_names : list of str or None
        Class names of the training store, when it had them.

    Raises
    ------
    CorruptFileError
        Missing, unreadable or incomplete checkpoint (the message names the file).
    LogospError
        A distillation checkpoint while ``require_centroids``.
    ConfigError
        The stored configuration is not valid for this logosp.
    """
    from logosp.config import config_from_dict
    from logosp.training.checkpoint import load_checkpoint
    from logosp.training.method import make_network

    path = Path(checkpoint_path)
    state = load_checkpoint(path)
    missing = [k for k in _REQUIRED_KEYS if k not in state]
    if missing:
        raise CorruptFileError(f"{path}: checkpoint lacks {missing}; it was not written by "
                               "`logosp train` (or by an older logosp)")
    centroids = state.get("centroids")
    if centroids is None and require_centroids:
        raise LogospError(f"{path}: has no class centroids: it is a distillation checkpoint; "
                          "evaluate one from a segmentation round (or pass --centroids-from "
                          "STORE to cluster its features)")
    cfg = config_from_dict(state["config"])
    planes = state["model_planes"]
    if (not isinstance(planes, (list, tuple)) or len(planes) != 4
            or not all(isinstance(p, numbers.Integral) and p > 0 for p in planes)):
        raise CorruptFileError(f"{path}: model_planes must be 4 positive ints, got {planes!r}")
    model = make_network(tuple(int(p) for p in planes), 0)
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise CorruptFileError(f"{path}: weights do not fit a Res16FPN18 with planes "
                               f"{list(planes)} ({first})") from None
    model.to(_resolve_device(device)).eval()
    if centroids is not None:
        centroids = _check_centroids(
            centroids.detach().cpu().numpy() if isinstance(centroids, torch.Tensor) else centroids,
            f"{path}: centroids")
    names = state.get("class_names")
    names = list(names) if names else None
    if return_info:
        info = {k: state.get(k) for k in ("phase", "round", "epoch", "grouper", "config_hash")}
        return model, centroids, cfg, names, info
    return model, centroids, cfg, names


def predict_labels(model: torch.nn.Module, xyz, rgb, centroids, *, voxel_size: float = 0.05,
                   input_mode: str = "rgb") -> np.ndarray:
    """Per-point class of one scene: cosine argmax of the network features to the centroids.

    Parameters
    ----------
    model : torch.nn.Module
    xyz : ndarray of shape (n_points, 3), floating dtype
    rgb : ndarray of shape (n_points, 3), dtype uint8, optional
        Needed for ``input_mode="rgb"``.
    centroids : ndarray of shape (n_classes, n_features)
    voxel_size : float, default=0.05
        The distillation voxel (``cfg.distill.voxel_size``: 5 cm indoor, 15 cm nuScenes).
    input_mode : {"rgb", "xyz"}, default="rgb"

    Returns
    -------
    labels : ndarray of shape (n_points,), dtype int64, in ``[0, n_classes)``
    """
    from logosp.training.segment import point_features

    c = _check_centroids(centroids, "centroids")
    f = point_features(model, xyz, rgb, voxel_size=voxel_size, input_mode=input_mode)
    if f.shape[1] != c.shape[1]:
        raise InputError(f"centroids: {c.shape[1]} features per centroid but the network "
                         f"outputs {f.shape[1]}")
    # argmax of cos(f, c) = argmax of f . c_hat for each point (|f| is a positive factor).
    return np.argmax(f @ c.T, axis=1).astype(np.int64)


def _scene_names(store, names) -> list:
    all_names = store.names()
    if names is None:
        names = all_names
    names = list(names)
    if not names:
        raise InputError(f"{store.path}: no scenes to process (empty split or empty store)")
    known = set(all_names)
    missing = [n for n in names if n not in known]
    if missing:
        more = f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
        raise InputError(f"{store.path}: scene(s) {missing[:5]}{more} not in the store "
                         f"({len(all_names)} scenes)")
    return names


def _eval_settings(cfg):
    if cfg is None:
        raise InputError("cfg: the run's Config is needed (voxel size, input mode); "
                         "load_trained returns it")
    return float(cfg.distill.voxel_size), str(cfg.distill.input)


def evaluate_store(model, centroids, store, names: Sequence[str] | None = None, *, cfg,
                   class_names: Sequence[str] | None = None, matching: dict | None = None,
                   show_progress: bool = True) -> dict:
    """Hungarian-matched OA / mAcc / mIoU of ``model`` with ``centroids`` over a split.

    Parameters
    ----------
    model : torch.nn.Module
    centroids : ndarray of shape (n_clusters, n_features)
    store : SceneStore
    names : sequence of str, optional
        Scenes to evaluate (default: all of the store).
    cfg : Config
        Gives ``distill.voxel_size`` and ``distill.input``.
    class_names : sequence of str, optional
        The evaluated dataset's classes (their count is the number of evaluated classes).
        Default: ``n_clusters`` unnamed classes.
    matching : dict, optional
        A fixed ``{cluster: class}`` instead of matching on this split.
    show_progress : bool, default=True

    Returns
    -------
    metrics : dict
        What :func:`~logosp.evaluation.segmentation_metrics` returns over all evaluated
        points together (one matching for the split), plus ``n_scenes`` (evaluated),
        ``n_skipped`` and ``skipped`` (scenes without labels), ``n_clusters`` and
        ``per_scene`` (``{name: {"OA", "mIoU", "n_points"}}`` under the split's matching).
    """
    from logosp.evaluation.metrics import segmentation_metrics

    voxel, mode = _eval_settings(cfg)
    c = _check_centroids(centroids, "centroids")
    names = _scene_names(store, names)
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
        pred = predict_labels(model, s.xyz, s.rgb, c, voxel_size=voxel, input_mode=mode)
        # int32 halves the memory of a large split; ids are small.
        preds.append(pred.astype(np.int32))
        gts.append(gt.astype(np.int32))
        used.append(n)
    if not used:
        raise InputError(f"{store.path}: none of the {len(names)} scenes has labels; nothing "
                         "to evaluate (use `logosp predict` for unlabelled scenes)")
    m = segmentation_metrics(np.concatenate(preds), np.concatenate(gts), n_classes,
                             class_names=class_names, matching=matching)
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


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, array)


def predict_store(model, centroids, store, names: Sequence[str] | None = None, *, cfg,
                  out_dir=None, checkpoint_hash: str = "", to_store: bool = True,
                  write_ply: bool = True, overwrite: bool = False,
                  show_progress: bool = True) -> dict:
    """Predict per-point labels of every scene; write them to the store and ``out_dir``.

    Parameters
    ----------
    model : torch.nn.Module
    centroids : ndarray of shape (n_classes, n_features)
    store : SceneStore
    names : sequence of str, optional
        Default: all scenes of the store.
    cfg : Config
        Gives ``distill.voxel_size`` and ``distill.input``.
    out_dir : str or PathLike, optional
        Writes ``<scene>.npy`` (int64 labels) and, with ``write_ply``, ``<scene>.ply``
        (points coloured by label, :func:`~logosp.evaluation.write_label_ply`).
    checkpoint_hash : str, default=""
        Names the weights (:func:`checkpoint_digest`); stored in the array's meta.
    to_store : bool, default=True
        Also write the labels as the store array ``prediction`` (int64 (N,)).
    write_ply : bool, default=True
    overwrite : bool, default=False
        Recompute scenes whose outputs already exist with the same meta (by default a rerun
        skips them, so a killed run resumes).
    show_progress : bool, default=True

    Returns
    -------
    summary : dict
        ``n_scenes``, ``n_computed``, ``n_skipped``, ``n_points``, ``meta`` (what the
        ``prediction`` arrays carry), ``label_counts`` (points per class over computed
        scenes).
    """
    voxel, mode = _eval_settings(cfg)
    c = _check_centroids(centroids, "centroids")
    names = _scene_names(store, names)
    if out_dir is None and not to_store:
        raise InputError("predict_store: nothing to write (no out_dir and to_store=False)")
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        if out.exists() and not out.is_dir():
            raise InputError(f"{out}: exists and is not a directory")
        out.mkdir(parents=True, exist_ok=True)
    meta = {"checkpoint": str(checkpoint_hash), "voxel_size": voxel, "input": mode,
            "n_classes": int(c.shape[0]),
            "centroids": hashlib.sha256(np.ascontiguousarray(c).tobytes()).hexdigest()[:16]}
    counts = np.zeros(c.shape[0], dtype=np.int64)
    computed = skipped = n_points = 0
    for n in progress(names, desc="predict", disable=None if show_progress else True):
        targets = []
        if out is not None:
            targets.append(out / f"{n}.npy")
            if write_ply:
                targets.append(out / f"{n}.ply")
        # Only the store's array carries the meta that says which weights and centroids
        # made a prediction, so a scene is skipped only when that array matches.
        done = (not overwrite and to_store and store.has_array(n, "prediction", meta)
                and all(t.is_file() for t in targets))
        if done:
            skipped += 1
            continue
        s = store.load(n, frames=False)
        labels = predict_labels(model, s.xyz, s.rgb, c, voxel_size=voxel, input_mode=mode)
        if to_store:
            store.write_array(n, "prediction", labels, meta=meta)
        if out is not None:
            _save_npy(out / f"{n}.npy", labels)
            if write_ply:
                from logosp.evaluation.export import write_label_ply

                write_label_ply(out / f"{n}.ply", s.xyz, labels, n_labels=c.shape[0])
        counts += np.bincount(labels, minlength=c.shape[0])
        computed += 1
        n_points += labels.shape[0]
    return {"n_scenes": len(names), "n_computed": computed, "n_skipped": skipped,
            "n_points": n_points, "meta": meta, "label_counts": counts.tolist()}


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
        ``distill.voxel_size``, ``distill.input`` and ``growing.m_last``.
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
    from logosp.pipeline.grouping import normalize_rows, pool_superpoint_features
    from logosp.superpoints import grow_superpoints
    from logosp.training.segment import point_features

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
    names = _scene_names(store, names)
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
    from logosp.grouping import kmeans
    from logosp.pipeline.grouping import normalize_rows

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


def plot_store_patterns(model, store, names: Sequence[str] | None, path, *, cfg,
                        method: str = "sparse", class_names: Sequence[str] | None = None,
                        grow_to="auto", random_state: int = 0,
                        show_progress: bool = True) -> dict:
    """Group a split's superpoint features in the graph-frequency domain and plot its global
    patterns (:func:`~logosp.evaluation.plot_grouper_patterns`) as PNG.

    The model's features are pooled per (grown) superpoint (:func:`superpoint_features`),
    grouped by a :class:`~logosp.grouping.GFTGrouper` built from ``cfg.grouper``
    (:func:`logosp.pipeline.grouping.make_grouper`), and each class's frequency signature is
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
    from logosp.evaluation.plots import plot_grouper_patterns
    from logosp.pipeline.grouping import make_grouper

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
