"""Pseudo-labels of a segmentation round: grow, pool, group, label, write ``pseudo_r{r}.npz``.

Before round ``r`` trains, its pseudo-labels are made from the latest network: per-scene
superpoints grown to ``M_r`` on the network's features, all superpoints of the training split
grouped in the graph-frequency domain, points labelled from their superpoint.

Each scene's pooled superpoint features go to the round's superpoint grouping
(:func:`~logosp.training.spec.superpoint_grouping`) as soon as they are computed; this module
keeps only, per scene, the ids of the superpoints with a feature and the points' superpoint
ids, so that where the features are grouped (this process, or Ray workers with
``grouper="distributed"``) is the grouping's business.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np

from logosp.data.store import SceneStore
from logosp.evaluation import segmentation_metrics
from logosp.exceptions import InputError
from logosp.grouping.superpoint_table import pool_superpoint_features
from logosp.grouping.warm_start import transfer_eigenvectors
from logosp.models.checkpoint import latest_checkpoint, load_checkpoint
from logosp.models.network import point_features
from logosp.superpoints import grow_superpoints
from logosp.training.schedule import round_schedule
from logosp.training.spec import TrainSpec, build_model, superpoint_grouping, training_hash
from logosp.utils.atomic import atomic_path
from logosp.utils.fs import as_path, is_uri
from logosp.utils.random import derive_seed

__all__ = ["make_pseudo_labels", "pseudo_label_settings", "pseudo_label_path", "load_pseudo_labels"]


def pseudo_label_path(run_dir, r: int) -> Path:
    """``run_dir/pseudo_r{r}.npz``."""
    return as_path(run_dir) / f"pseudo_r{r}.npz"


def load_pseudo_labels(run_dir, r: int) -> tuple:
    """``(labels by scene name, centroids (C, D), info dict)`` of round ``r``."""
    path = pseudo_label_path(run_dir, r)
    with np.load(_readable(path), allow_pickle=False) as z:
        names = [str(x) for x in z["names"]]
        offsets = z["offsets"]
        flat = z["labels"]
        labels = {n: flat[offsets[i]:offsets[i + 1]] for i, n in enumerate(names)}
        return labels, z["centroids"], json.loads(str(z["info"]))


def _readable(path):
    """What ``np.load`` reads: a local path, or an object's bytes (``s3://`` run folders)."""
    return io.BytesIO(path.read_bytes()) if is_uri(path) else path


def pseudo_label_settings(cfg, r: int) -> dict:
    """Everything round ``r``'s pseudo-labels read from the config (besides ``cfg.grouper``,
    which goes to the round's superpoint grouping as it is): ``n_superpoints``
    per scene, ``grow``, the network's ``voxel_size`` and ``input_mode``, ``n_classes``,
    ``warm_start`` (the eigensolver starts from round ``r - 1``'s patterns)."""
    return {"n_superpoints": round_schedule(cfg)[r][0], "grow": bool(cfg.growing.grow),
            "voxel_size": cfg.network.voxel_size, "input_mode": cfg.network.input,
            "n_classes": cfg.grouper.n_classes, "seed": cfg.seed,
            "warm_start": bool(cfg.grouper.warm_start)}


def _latest_network(spec: TrainSpec, r: int):
    """The latest checkpoint's network, or None before any training without distillation."""
    run_dir = as_path(spec.run_dir)
    ck = latest_checkpoint(run_dir)
    if ck is not None:
        state = load_checkpoint(ck, expected_hash=training_hash(spec))
        model = build_model(spec)
        model.load_state_dict(state["model"])
        return model
    if spec.distill:
        raise InputError(f"{run_dir}: no checkpoint to make round {r}'s pseudo-labels from; "
                         "run distillation first")
    if spec.init_features == "network":  # no 2D features: the network as initialised
        return build_model(spec)
    return None


def _grown_superpoints(spec: TrainSpec, store: SceneStore, model, r: int, st: dict,
                       grouping) -> tuple:
    """Grow, pool and hand each scene's superpoint features to ``grouping`` (``add``), one
    scene at a time; keeps no features.

    Returns
    -------
    kept : list of ndarray, int64
        Per scene, the ids of its superpoints with a feature: the rows it added, in order.
    n_superpoints : list of int
        Per scene, its superpoint count.
    point_ids : list of ndarray, int64
        Per scene, each point's superpoint id (``-1`` for none).
    rows0 : list of ndarray, int64
        Per scene, the grouping row of each initial superpoint (:func:`_initial_rows`).
    """
    kept, n_superpoints, point_ids, rows0 = [], [], [], []
    row = 0
    for n in spec.names:
        s = store.load(n, frames=False)
        if model is not None:
            feats = point_features(model, s.xyz, s.rgb, voxel_size=st["voxel_size"],
                                   input_mode=st["input_mode"])
            mask = np.ones(s.n_points, bool)
        else:
            feats = store.load_array(n, "features").astype(np.float32)
            mask = store.load_array(n, "feature_mask").astype(bool)
        ids0 = store.load_array(n, "superpoints")
        ids = (grow_superpoints(ids0, feats * mask[:, None], st["n_superpoints"],
                                random_state=derive_seed(st["seed"], "grow", r, n))
               if st["grow"] else ids0)
        pooled, counts, _ = pool_superpoint_features(ids, feats, mask)
        keep = np.flatnonzero(counts > 0).astype(np.int64)
        grouping.add(pooled[keep])
        rows0.append(_initial_rows(ids0, ids, keep, row))
        row += keep.size
        kept.append(keep)
        n_superpoints.append(int(pooled.shape[0]))
        point_ids.append(ids)
    return kept, n_superpoints, point_ids, rows0


def _initial_rows(ids0, ids, keep, offset) -> np.ndarray:
    """Per initial superpoint of a scene, the grouping row of the grown superpoint holding it
    (``-1``: none, or no feature). Grown superpoints are unions of initial ones, so this maps
    one round's rows to the next's through the initial superpoints, which every round shares
    (the warm start's :func:`~logosp.grouping.transfer_eigenvectors`)."""
    n0 = int(ids0.max()) + 1 if ids0.size and ids0.max() >= 0 else 0
    size = max(int(ids.max()) + 1 if ids.size else 0, int(keep.max()) + 1 if keep.size else 0)
    row_of = np.full(size, -1, np.int64)
    row_of[keep] = offset + np.arange(keep.size)
    out = np.full(n0, -1, np.int64)
    both = (ids0 >= 0) & (ids >= 0)
    out[ids0[both]] = row_of[ids[both]]
    return out


def _point_labels(sp_labels, kept, n_superpoints, point_ids) -> tuple:
    """Every point's class from its superpoint's (``-1`` without one); and the offsets."""
    labels, offsets, row = [], [0], 0
    for keep, m, ids in zip(kept, n_superpoints, point_ids):
        lab = np.full(m, -1, np.int64)
        lab[keep] = sp_labels[row:row + keep.size]
        row += keep.size
        pl = np.where(ids >= 0, lab[np.maximum(ids, 0)], -1)
        labels.append(pl)
        offsets.append(offsets[-1] + pl.shape[0])
    return labels, offsets


def _label_metrics(spec: TrainSpec, store: SceneStore, labels: list, n_classes: int) -> dict:
    """Hungarian-matched metrics of the pseudo-labels when every scene has true labels."""
    gts = [store.load(n, frames=False).labels for n in spec.names]
    if not all(g is not None for g in gts):
        return {}
    pred = np.concatenate(labels)
    m = segmentation_metrics(pred, np.concatenate(gts), n_classes,
                             class_names=store.attrs.get("class_names"))
    return {"metrics": {k: m[k] for k in ("OA", "mAcc", "mIoU", "per_class_iou")},
            "labelled_share": float((pred >= 0).mean())}


def patterns_path(run_dir, r: int) -> Path:
    """``run_dir/patterns_r{r}.npz``: round ``r``'s grouping patterns, for round ``r + 1``'s
    warm start."""
    return as_path(run_dir) / f"patterns_r{r}.npz"


def _save_patterns(spec: TrainSpec, r: int, rows0: list, eigenvectors: np.ndarray) -> None:
    """Round ``r``'s patterns (S x k float32) and each initial superpoint's row, atomically."""
    with atomic_path(patterns_path(spec.run_dir, r)) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, names=np.array(list(spec.names)),
                     counts=np.array([x.size for x in rows0], np.int64),
                     rows=np.concatenate(rows0).astype(np.int64),
                     eigenvectors=np.asarray(eigenvectors, np.float32))


def _carried_patterns(spec: TrainSpec, r: int, rows0: list, n_rows: int):
    """The previous round's patterns on this round's rows (None: round 0, no file, or a file
    of other scenes or superpoints, e.g. from a run before warm starts)."""
    path = patterns_path(spec.run_dir, r - 1)
    if r == 0 or not path.exists():
        return None
    try:
        with np.load(_readable(path), allow_pickle=False) as z:
            names, counts = [str(x) for x in z["names"]], z["counts"]
            prev_rows, U = z["rows"], z["eigenvectors"]
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: unreadable warm-start patterns ({exc}); delete the file "
                         f"to start round {r}'s eigensolver cold") from exc
    cur = np.concatenate(rows0).astype(np.int64)
    if names != list(spec.names) or list(counts) != [x.size for x in rows0] \
            or prev_rows.shape != cur.shape or U.ndim != 2 \
            or (prev_rows.size and prev_rows.max() >= U.shape[0]):
        return None
    return transfer_eigenvectors(U, prev_rows, cur, n_rows)


def make_pseudo_labels(spec: TrainSpec, r: int, *, evaluate: bool = True) -> dict:
    """Pseudo-labels of round ``r`` from the latest checkpoint (or, without distillation and
    before any training, from the projected 2D features); written to ``pseudo_r{r}.npz``.

    The superpoints are grouped by ``spec.grouping`` (see
    :class:`~logosp.training.spec.TrainSpec`), which receives each scene's pooled features as
    they are computed.

    Returns
    -------
    info : dict
        ``n_superpoints``, grouping info and, when ``evaluate`` and the scenes have labels,
        ``metrics`` of the pseudo-labels against them (Hungarian-matched).
    """
    store = SceneStore(spec.store, create=False)
    st = pseudo_label_settings(spec.cfg, r)
    grouping = superpoint_grouping(spec)
    model = _latest_network(spec, r)
    kept, n_superpoints, point_ids, rows0 = _grown_superpoints(spec, store, model, r, st,
                                                               grouping)
    warm = st["warm_start"] and getattr(grouping, "supports_warm_start", False)
    init = _carried_patterns(spec, r, rows0, grouping.n_rows) if warm else None
    sp_labels, centroids, ginfo = (grouping.group() if init is None else
                                   grouping.group(init_eigenvectors=init))
    if warm and getattr(grouping, "eigenvectors", None) is not None:
        _save_patterns(spec, r, rows0, grouping.eigenvectors)
    labels, offsets = _point_labels(sp_labels, kept, n_superpoints, point_ids)
    info = {"round": r, "n_superpoints_per_scene": st["n_superpoints"],
            "n_superpoints": int(sum(k.size for k in kept)), "grouping": ginfo}
    if evaluate:
        info.update(_label_metrics(spec, store, labels, st["n_classes"]))
    with atomic_path(pseudo_label_path(spec.run_dir, r)) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, names=np.array(list(spec.names)), offsets=np.array(offsets),
                     labels=np.concatenate(labels), centroids=centroids,
                     info=np.array(json.dumps(info)))
    return info
