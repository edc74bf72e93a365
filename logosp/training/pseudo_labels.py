"""Pseudo-labels of a segmentation round: grow, pool, group, label, write ``pseudo_r{r}.npz``.

Before round ``r`` trains, its pseudo-labels are made from the latest network: per-scene
superpoints grown to ``M_r`` on the network's features, all superpoints of the training split
grouped in the graph-frequency domain, points labelled from their superpoint.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from logosp.data.store import SceneStore
from logosp.evaluation import segmentation_metrics
from logosp.exceptions import InputError
from logosp.grouping.superpoint_table import (build_superpoint_table, group_superpoints,
                                              pool_superpoint_features)
from logosp.models.checkpoint import latest_checkpoint, load_checkpoint
from logosp.models.network import point_features
from logosp.superpoints import grow_superpoints
from logosp.training.schedule import round_schedule
from logosp.training.spec import TrainSpec, build_model, training_hash
from logosp.utils.atomic import atomic_path
from logosp.utils.random import derive_seed

__all__ = ["make_pseudo_labels", "pseudo_label_settings", "pseudo_label_path", "load_pseudo_labels"]


def pseudo_label_path(run_dir, r: int) -> Path:
    """``run_dir/pseudo_r{r}.npz``."""
    return Path(run_dir) / f"pseudo_r{r}.npz"


def load_pseudo_labels(run_dir, r: int) -> tuple:
    """``(labels by scene name, centroids (C, D), info dict)`` of round ``r``."""
    path = pseudo_label_path(run_dir, r)
    with np.load(path, allow_pickle=False) as z:
        names = [str(x) for x in z["names"]]
        offsets = z["offsets"]
        flat = z["labels"]
        labels = {n: flat[offsets[i]:offsets[i + 1]] for i, n in enumerate(names)}
        return labels, z["centroids"], json.loads(str(z["info"]))


def pseudo_label_settings(cfg, r: int) -> dict:
    """Everything round ``r``'s pseudo-labels read from the config (besides ``cfg.grouper``,
    which goes to :func:`~logosp.grouping.group_superpoints` as it is): ``n_superpoints``
    per scene, ``grow``, the network's ``voxel_size`` and ``input_mode``, ``n_classes``."""
    return {"n_superpoints": round_schedule(cfg)[r][0], "grow": bool(cfg.growing.grow),
            "voxel_size": cfg.network.voxel_size, "input_mode": cfg.network.input,
            "n_classes": cfg.grouper.n_classes, "seed": cfg.seed}


def _latest_network(spec: TrainSpec, r: int):
    """The latest checkpoint's network, or None before any training without distillation."""
    run_dir = Path(spec.run_dir)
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


def _grown_superpoints(spec: TrainSpec, store: SceneStore, model, r: int, st: dict) -> tuple:
    """Per scene: the pooled superpoint features and the point ids of the grown superpoints."""
    per_scene, point_ids = [], []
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
        per_scene.append(pool_superpoint_features(ids, feats, mask))
        point_ids.append(ids)
    return per_scene, point_ids


def _point_labels(table, sp_labels, per_scene, point_ids) -> tuple:
    """Every point's class from its superpoint's (``-1`` without one); and the offsets."""
    labels, offsets = [], [0]
    for i in range(len(per_scene)):
        rows = table.rows_of(i)
        lab = np.full(per_scene[i][0].shape[0], -1, np.int64)
        lab[table.local_id[rows]] = sp_labels[rows]
        ids = point_ids[i]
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


def make_pseudo_labels(spec: TrainSpec, r: int, *, evaluate: bool = True) -> dict:
    """Pseudo-labels of round ``r`` from the latest checkpoint (or, without distillation and
    before any training, from the projected 2D features); written to ``pseudo_r{r}.npz``.

    Returns
    -------
    info : dict
        ``n_superpoints``, grouping info and, when ``evaluate`` and the scenes have labels,
        ``metrics`` of the pseudo-labels against them (Hungarian-matched).
    """
    store = SceneStore(spec.store, create=False)
    st = pseudo_label_settings(spec.cfg, r)
    model = _latest_network(spec, r)
    per_scene, point_ids = _grown_superpoints(spec, store, model, r, st)
    table = build_superpoint_table(per_scene, spec.names)
    sp_labels, centroids, ginfo = group_superpoints(spec.grouper, table.features, spec.cfg.grouper)
    labels, offsets = _point_labels(table, sp_labels, per_scene, point_ids)
    info = {"round": r, "n_superpoints_per_scene": st["n_superpoints"], "n_superpoints": len(table),
            "grouping": ginfo}
    if evaluate:
        info.update(_label_metrics(spec, store, labels, st["n_classes"]))
    with atomic_path(pseudo_label_path(spec.run_dir, r)) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, names=np.array(list(spec.names)), offsets=np.array(offsets),
                     labels=np.concatenate(labels), centroids=centroids,
                     info=np.array(json.dumps(info)))
    return info
