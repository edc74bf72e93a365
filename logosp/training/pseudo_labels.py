"""Pseudo-labels of a segmentation round: grow, pool, group, label, write ``pseudo_r{r}.npz``.

Before round ``r`` trains, its pseudo-labels are made from the latest network: per-scene
superpoints grown to ``M_r`` on the network's features, all superpoints of the training split
grouped in the graph-frequency domain, points labelled from their superpoint.

Each scene's pooled superpoint features go to the round's superpoint grouping
(:func:`~logosp.training.spec.superpoint_grouping`) as soon as they are computed; this module
keeps only, per scene, the ids of the superpoints with a feature and the points' superpoint
ids, so that where the features are grouped (this process, or Ray workers with
``grouper="distributed"``) is the grouping's business.

Where each scene's network, growing and pooling run is ``TrainSpec.scene_map``'s: without
one, here, one scene after another; with one (Ray tasks, which the pipeline gives the
distributed grouping) each scene is a :class:`SceneTask` that loads the network from the
checkpoint's path itself and, for a grouping with a ``block_store``, writes its block to the
scene store, so this process runs no network and holds no feature.
"""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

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
from logosp.utils.hashing import file_sha256
from logosp.utils.random import derive_seed

__all__ = ["NetworkSource", "SceneSuperpoints", "SceneTask", "make_pseudo_labels",
           "pseudo_label_settings", "pseudo_label_path", "load_pseudo_labels",
           "scene_superpoints"]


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


@dataclass(frozen=True)
class NetworkSource:
    """Where a round's per-scene work gets the network it runs on each scene.

    Parameters
    ----------
    kind : {"checkpoint", "init", "none"}
        ``"checkpoint"``: the run's latest checkpoint, read from ``path`` (checked against
        the run's hash); ``"init"``: the network as initialised (:func:`build_model`, from the
        config's seed); ``"none"``: no network, the store's projected 2D features.
    path : str, optional
        The checkpoint (a local path or an object-store URI).
    sha256 : str, optional
        The checkpoint's digest: a worker process keeps the network it loaded for the next
        scene only while the path and this digest are the same.
    """

    kind: str
    path: Optional[str] = None
    sha256: Optional[str] = None


def _network_source(spec: TrainSpec, r: int) -> NetworkSource:
    """The latest checkpoint, or the network as initialised, or none (the projected 2D
    features) before any training without distillation; found, not loaded."""
    run_dir = as_path(spec.run_dir)
    ck = latest_checkpoint(run_dir)
    if ck is not None:
        return NetworkSource("checkpoint", str(ck), file_sha256(ck))
    if spec.distill:
        raise InputError(f"{run_dir}: no checkpoint to make round {r}'s pseudo-labels from; "
                         "run distillation first")
    if spec.init_features == "network":  # no 2D features: the network as initialised
        return NetworkSource("init")
    return NetworkSource("none")


def _load_network(spec: TrainSpec, source: NetworkSource):
    """The network of ``source`` (None for ``"none"``)."""
    if source.kind == "none":
        return None
    model = build_model(spec)
    if source.kind == "checkpoint":
        state = load_checkpoint(source.path, expected_hash=training_hash(spec))
        model.load_state_dict(state["model"])
    return model


@dataclass(frozen=True)
class SceneSuperpoints:
    """One scene's share of a round's pseudo-labels (:func:`scene_superpoints`).

    Attributes
    ----------
    keep : ndarray of shape (m,), int64
        Ids of the scene's superpoints with a feature: the rows it adds to the grouping,
        in order.
    n_superpoints : int
        The scene's superpoint count (grown).
    point_ids : ndarray of shape (n_points,), int64
        Each point's superpoint id (``-1``: none).
    rows0 : ndarray of shape (n_initial,), int64
        Per initial superpoint, the row among the scene's own ``m`` rows of the grown
        superpoint holding it (``-1``: none, or no feature); :func:`_initial_rows` with
        offset 0, the caller adds the scene's first row.
    width : int
        Feature width ``D``.
    block : ndarray of shape (m, D), float32, or None
        The pooled features of ``keep``; None when written to the store instead
        (:class:`SceneTask` with ``block_store``).
    """

    keep: np.ndarray
    n_superpoints: int
    point_ids: np.ndarray
    rows0: np.ndarray
    width: int
    block: Optional[np.ndarray]


def scene_superpoints(store: SceneStore, name: str, model, r: int, st: dict) -> SceneSuperpoints:
    """One scene's superpoints of round ``r``: the network's features (or the projected
    ones when ``model`` is None), the initial superpoints grown to ``st["n_superpoints"]``
    (seeded by round and scene), their pooled features.

    Parameters
    ----------
    store : SceneStore
    name : str
    model : torch.nn.Module or None
    r : int
    st : dict
        :func:`pseudo_label_settings` of the round.

    Returns
    -------
    SceneSuperpoints
        With ``block``.
    """
    s = store.load(name, frames=False)
    if model is not None:
        feats = point_features(model, s.xyz, s.rgb, voxel_size=st["voxel_size"],
                               input_mode=st["input_mode"])
        mask = np.ones(s.n_points, bool)
    else:
        feats = store.load_array(name, "features").astype(np.float32)
        mask = store.load_array(name, "feature_mask").astype(bool)
    ids0 = store.load_array(name, "superpoints")
    ids = (grow_superpoints(ids0, feats * mask[:, None], st["n_superpoints"],
                            random_state=derive_seed(st["seed"], "grow", r, name))
           if st["grow"] else ids0)
    pooled, counts, _ = pool_superpoint_features(ids, feats, mask)
    keep = np.flatnonzero(counts > 0).astype(np.int64)
    return SceneSuperpoints(keep=keep, n_superpoints=int(pooled.shape[0]), point_ids=ids,
                            rows0=_initial_rows(ids0, ids, keep, 0),
                            width=int(pooled.shape[1]), block=pooled[keep])


#: One network per worker process, by (spec hash, source): the next scene's task in the
#: same process reuses it instead of reading the checkpoint again.
_NETWORKS: dict = {}


class SceneTask:
    """:func:`scene_superpoints` of one named scene, loading the store and the network
    itself: the body of a per-scene task (``TrainSpec.scene_map``); picklable, it carries
    the checkpoint's path, never a network.

    Parameters
    ----------
    spec : TrainSpec
    r : int
    st : dict
        :func:`pseudo_label_settings` of the round.
    source : NetworkSource
    block_store : (str, str), optional
        ``(store path, array key)``: each scene's pooled features (when it has any) are
        written there as that scene's array (atomically, as the store writes) instead of
        returned, so that they never pass through the caller.
    """

    def __init__(self, spec: TrainSpec, r: int, st: dict, source: NetworkSource,
                 block_store: Optional[tuple] = None):
        self.spec, self.r, self.st, self.source = spec, r, st, source
        self.block_store = block_store

    def _network(self):
        key = (training_hash(self.spec), self.source)
        if key not in _NETWORKS:
            _NETWORKS.clear()  # one at a time: the previous round's is done with
            _NETWORKS[key] = _load_network(self.spec, self.source)
        return _NETWORKS[key]

    def __call__(self, name: str) -> SceneSuperpoints:
        out = scene_superpoints(SceneStore(self.spec.store, create=False), name,
                                self._network(), self.r, self.st)
        if self.block_store is None:
            return out
        if out.keep.size:
            path, key = self.block_store
            SceneStore(path, create=False).write_array(name, key, out.block,
                                                       meta={"rows": int(out.keep.size)})
        return dataclasses.replace(out, block=None)


def _grown_superpoints(spec: TrainSpec, store: SceneStore, source: NetworkSource, r: int,
                       st: dict, grouping) -> tuple:
    """Grow, pool and hand each scene's superpoint features to ``grouping``; keeps no
    features.

    Without ``spec.scene_map``, one scene after another in this process, each block handed
    to ``grouping.add``. With it, the scenes go to ``spec.scene_map`` as :class:`SceneTask`
    s; when ``grouping`` has a ``block_store`` (the distributed grouping writing to the
    scene store) the tasks write their blocks there themselves and ``grouping.add_written``
    counts them, else their blocks come back and go to ``grouping.add``. Either way the
    rows are in ``spec.names`` order and the same bit for bit (the same function of each
    scene, at the same torch thread count).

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
    if spec.scene_map is None:
        model = _load_network(spec, source)
        results = (scene_superpoints(store, n, model, r, st) for n in spec.names)
    else:
        task = SceneTask(spec, r, st, source, getattr(grouping, "block_store", None))
        results = spec.scene_map(task, list(spec.names), desc=f"pseudo-labels r{r}")
    kept, n_superpoints, point_ids, rows0 = [], [], [], []
    row = 0
    for res in results:  # in spec.names order
        if res.block is None:
            grouping.add_written(int(res.keep.size), res.width)
        else:
            grouping.add(res.block)
        rows0.append(np.where(res.rows0 >= 0, res.rows0 + row, -1))
        row += res.keep.size
        kept.append(res.keep)
        n_superpoints.append(res.n_superpoints)
        point_ids.append(res.point_ids)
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
    they are computed; ``spec.scene_map`` decides where each scene's network, growing and
    pooling run (:func:`_grown_superpoints`).

    Returns
    -------
    info : dict
        ``n_superpoints``, grouping info and, when ``evaluate`` and the scenes have labels,
        ``metrics`` of the pseudo-labels against them (Hungarian-matched).
    """
    store = SceneStore(spec.store, create=False)
    st = pseudo_label_settings(spec.cfg, r)
    grouping = superpoint_grouping(spec)
    source = _network_source(spec, r)
    kept, n_superpoints, point_ids, rows0 = _grown_superpoints(spec, store, source, r, st,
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
