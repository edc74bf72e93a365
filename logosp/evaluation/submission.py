"""Predictions in the benchmarks' own formats, and the benchmarks' numbers on them.

:func:`export_split` writes a split's predictions (a folder of per-scene cluster ids, a
:class:`~logosp.evaluation.matching.Matching`) as one of :data:`FORMATS`:

``nuscenes``
    ``lidarseg/<eval_set>/<lidar_token>_lidarseg.bin``: uint8, one challenge class (1-16; 0,
    the ignored class, is never written) per point of the sweep; ``<eval_set>/submission.json``
    with the ``meta`` block, as the nuScenes-lidarseg challenge defines them (``eval_set`` is
    the devkit's split name: ``mini_val`` for ``val`` of v1.0-mini).
``semantickitti``
    ``sequences/NN/predictions/NNNNNN.label``: uint32, the raw label id of each point (the
    inverse ``learning_map`` of ``semantic-kitti.yaml``), as ``evaluate_semantics.py`` reads.
``scannet``
    ``<scene>.txt``: one NYU40 id of the 20 benchmark classes per vertex of
    ``<scene>_vh_clean_2.ply``, one per line, as ``evaluate_semantic_label.py`` reads.
``parquet``
    ``<split>.parquet``: one row per point: ``scene``, ``point`` (index in the file), ``x``,
    ``y``, ``z``, ``kept`` (False: a point the reader dropped), ``cluster``, ``class_id``,
    ``class_name``; readable by pandas, DuckDB or Spark.

Every file holds one label per point of the original file, in the file's order. Points the
reader dropped (your own scans: non-finite coordinates) take the label of the nearest kept
point: by a KD-tree on the file's coordinates where they are finite, else the nearest kept
point in file order.

:func:`benchmark_split` reads the exported files back and scores them as each benchmark's
evaluator does (``nuscenes``: the devkit's ``LidarSegEval``; the others reimplemented from
the benchmarks' scripts, see :func:`semantickitti_iou` and :func:`scannet_iou`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from logosp.data.classes import (
    NUSCENES_CLASSES,
    SCANNET_CLASSES,
    SCANNET_NYU40_IDS,
    SEMANTICKITTI_CLASSES,
)
from logosp.data.semantickitti import SEMANTICKITTI_LEARNING_MAP
from logosp.evaluation.matching import Matching
from logosp.exceptions import CorruptFileError, InputError
from logosp.utils.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from logosp.data.io import open_binary
from logosp.utils.fs import as_path, is_uri
from logosp.utils.progress import progress

__all__ = [
    "EXPORT_FILE",
    "FORMATS",
    "NUSCENES_META",
    "SEMANTICKITTI_LEARNING_MAP_INV",
    "benchmark_split",
    "export_split",
    "fill_dropped",
    "format_of_dataset",
    "match_split",
    "nuscenes_eval_set",
    "nuscenes_iou",
    "reader_from_source",
    "scannet_iou",
    "semantickitti_iou",
]

#: Export format -> the dataset whose classes it writes (None: any dataset).
FORMATS = {"nuscenes": "nuscenes", "semantickitti": "semantickitti", "scannet": "scannet",
           "parquet": None}
#: What an export folder says about itself (format, split, matching, counts).
EXPORT_FILE = "export.json"

#: The nuScenes-lidarseg challenge's ``meta`` block of ``submission.json``: LogoSP reads the
#: LiDAR and distils DINOv2 features of the cameras (pretrained on external data).
NUSCENES_META = {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": False,
                 "use_external": True}

#: ``learning_map_inv`` of semantic-kitti.yaml: learning id -> the raw id a prediction file holds.
SEMANTICKITTI_LEARNING_MAP_INV = {0: 0, 1: 10, 2: 11, 3: 15, 4: 18, 5: 20, 6: 30, 7: 31, 8: 32,
                                  9: 40, 10: 44, 11: 48, 12: 49, 13: 50, 14: 51, 15: 70,
                                  16: 71, 17: 72, 18: 80, 19: 81}
_KITTI_INV = np.array([SEMANTICKITTI_LEARNING_MAP_INV[i] for i in range(20)], np.uint32)
# As evaluate_semantics.py: raw id -> learning id, 100 spare entries for unknown ids (-> 0).
_KITTI_LUT = np.zeros(max(SEMANTICKITTI_LEARNING_MAP) + 100, np.int64)
_KITTI_LUT[list(SEMANTICKITTI_LEARNING_MAP)] = list(SEMANTICKITTI_LEARNING_MAP.values())


def format_of_dataset(dataset: str) -> str:
    """The export format a dataset's benchmark reads (``parquet`` for datasets without
    one)."""
    return dataset if dataset in FORMATS and FORMATS[dataset] == dataset else "parquet"


def reader_from_source(source: Mapping, *, root=None, benchmark: bool = False):
    """The dataset reader a matching's ``source`` names (``root`` replaces its root).

    Parameters
    ----------
    source : mapping
        ``dataset``, ``format``, ``root``, ``reader_options``
        (:attr:`~logosp.evaluation.matching.Matching.source`).
    root : str or PathLike, optional
    benchmark : bool, default=False
        Read as the benchmarks do: no camera frames, no range limit on the labels.

    Raises
    ------
    InputError
        The source names no dataset, or no root for a dataset that needs one.
    """
    from logosp.data.registry import get_dataset

    if not source.get("dataset"):
        raise InputError("matching: names no dataset the scenes came from; pass --root and "
                         "use a matching written by a job or `logosp evaluate` of a store "
                         "prepared by logosp")
    ds = get_dataset(source["dataset"])
    root = root if root is not None else source.get("root")
    if ds.needs_root and not root:
        raise InputError(f"{ds.name}: the matching does not say where the dataset lies; pass "
                         "--root DATASET_FOLDER")
    opts = dict(source.get("reader_options") or {})
    fmt = source.get("format")
    known = {o.name for o in ds.reader_options(fmt)} if fmt else set(opts)
    opts = {k: v for k, v in opts.items() if k in known}
    if benchmark:
        opts.update({k: v for k, v in (("load_frames", False), ("max_distance", None))
                     if k in known})
    return ds.reader(root, fmt, **opts)


def fill_dropped(values, xyz, kept) -> np.ndarray:
    """``values`` of the kept points spread to every point of the file.

    Parameters
    ----------
    values : ndarray of shape (n_kept,)
        One value per kept point, in file order.
    xyz : ndarray of shape (n_file, 3), float
        The file's coordinates (non-finite rows allowed).
    kept : ndarray of shape (n_file,), dtype bool

    Returns
    -------
    ndarray of shape (n_file,), dtype of ``values``
        A dropped point with finite coordinates takes the value of the nearest kept point
        (KD-tree on ``xyz``); one without takes that of the nearest kept point in file order
        (the earlier one on a tie).

    Examples
    --------
    >>> xyz = np.array([[0, 0, 0], [5, 0, 0], [0.4, 0, 0], [np.nan, 0, 0]])
    >>> fill_dropped(np.array([1, 2]), xyz, np.array([True, True, False, False])).tolist()
    [1, 2, 1, 2]
    """
    from scipy.spatial import cKDTree

    values = np.asarray(values)
    kept = np.asarray(kept, dtype=bool)
    xyz = np.asarray(xyz, dtype=np.float64)
    if values.shape[0] != int(kept.sum()) or xyz.shape != (kept.shape[0], 3):
        raise InputError(f"fill_dropped: {values.shape[0]} values for {int(kept.sum())} kept "
                         f"of {kept.shape[0]} points (xyz {xyz.shape})")
    if not kept.any():
        raise InputError("fill_dropped: no point is kept")
    out = np.empty(kept.shape[0], dtype=values.dtype)
    out[kept] = values
    dropped = np.flatnonzero(~kept)
    if dropped.size == 0:
        return out
    finite = np.isfinite(xyz[dropped]).all(axis=1)
    kept_idx = np.flatnonzero(kept)
    if finite.any():
        _, nn = cKDTree(xyz[kept_idx]).query(xyz[dropped[finite]], k=1)
        out[dropped[finite]] = values[nn]
    rest = dropped[~finite]
    if rest.size:
        pos = np.searchsorted(kept_idx, rest)
        before = kept_idx[np.clip(pos - 1, 0, kept_idx.size - 1)]
        after = kept_idx[np.clip(pos, 0, kept_idx.size - 1)]
        use_after = (pos == 0) | ((pos < kept_idx.size) & (after - rest < rest - before))
        src = np.where(use_after, after, before)
        out[rest] = out[src]
    return out


# --------------------------------------------------------------------------- reading inputs
def _prediction_record(pred_dir: Path) -> dict:
    path = pred_dir / "predict.json"
    if not path.is_file():
        return {}
    try:
        rec = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptFileError(f"{path}: unreadable prediction record ({exc})") from None
    return rec if isinstance(rec, dict) else {}


def _file_points(store, scene: str, reader, need_xyz: bool = True) -> tuple:
    """``(xyz, kept)`` of the scene's file: every point in file order (None when not
    ``need_xyz`` and the store keeps every point) and which of them the store keeps (all
    unless the reader maps scenes to files and dropped some)."""
    if reader is not None and hasattr(reader, "source_points"):
        cloud, _, kept = reader.source_points(scene)
        return np.asarray(cloud.xyz), np.asarray(kept, dtype=bool)
    n = int(store.info(scene)["n_points"])
    return (store.load(scene, frames=False).xyz if need_xyz else None), np.ones(n, dtype=bool)


def _scene_labels(pred_dir: Path, scene: str, n_stored: int, kept: np.ndarray) -> np.ndarray:
    """A scene's predicted ids per stored point, from ``<scene>.npy`` holding one per stored
    point or one per file point (-1 where the reader dropped the point)."""
    path = pred_dir / f"{scene}.npy"
    if not path.is_file():
        raise InputError(f"{path}: no prediction of scene {scene!r}")
    try:
        a = np.load(open_binary(path) if is_uri(path) else path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CorruptFileError(f"{path}: unreadable prediction ({exc})") from None
    if a.ndim != 1 or a.dtype.kind not in "iu":
        raise CorruptFileError(f"{path}: expected a 1-D integer array, got {a.dtype} {a.shape}")
    if a.shape[0] == n_stored:
        return a.astype(np.int64)
    if a.shape[0] == kept.shape[0]:
        return a[kept].astype(np.int64)
    raise InputError(f"{path}: {a.shape[0]} labels, but scene {scene!r} has {n_stored} stored "
                     f"points and its file {kept.shape[0]}; predict the split again")


def _check_predictions(pred_dir: Path, names: Sequence[str], matching: Matching) -> bool:
    """Refuse a folder without the split's predictions or of another cluster count; True
    when its files hold class ids of ``matching`` already (predicted with a matching)."""
    if not pred_dir.is_dir():
        raise InputError(f"{pred_dir}: no predictions folder; predict the split first "
                         "(`logosp predict CKPT --store STORE --split ... --out DIR`)")
    missing = [n for n in names if not (pred_dir / f"{n}.npy").is_file()]
    if missing:
        raise InputError(f"{pred_dir}: no predictions of {len(missing)} of the {len(names)} "
                         f"scenes (first: {missing[0]}); predict them with `logosp predict "
                         "CKPT --store STORE --out DIR` and pass --predictions DIR")
    rec = _prediction_record(pred_dir)
    n = rec.get("n_clusters")
    if isinstance(n, int) and n != matching.n_clusters:
        raise InputError(f"{pred_dir}: predicted by a checkpoint of {n} clusters, but the "
                         f"matching maps {matching.n_clusters} (checkpoint "
                         f"{matching.checkpoint or '?'}); use the matching.json of an "
                         "evaluation of that checkpoint")
    return bool(rec.get("matching"))


def match_split(pred_dir, store, names: Sequence[str], *, class_names: Sequence[str],
                split: str, reader=None, source: Mapping | None = None) -> Matching:
    """The matching of a split's predictions to its labels (for a run without
    ``matching.json``), completed to every cluster as an evaluation's.

    Parameters
    ----------
    pred_dir : str or PathLike
        ``<scene>.npy`` cluster ids (:func:`export_split`); its ``predict.json`` gives the
        checkpoint's cluster count (else the largest id plus one).
    store : SceneStore
        The scenes and their labels.
    names : sequence of str
    class_names : sequence of str
    split : str
    reader, source
        As :func:`export_split`; ``source`` is recorded in the matching.

    Raises
    ------
    InputError
        No scene of ``names`` has labels: nothing says which class a cluster is.
    """
    from logosp.evaluation.metrics import confusion_matrix, segmentation_metrics

    pred_dir = as_path(pred_dir)
    preds, gts, used = [], [], []
    for n in names:
        s = store.load(n, frames=False)
        if s.labels is None:
            continue
        _, kept = _file_points(store, n, reader, need_xyz=False)
        preds.append(_scene_labels(pred_dir, n, s.n_points, kept))
        gts.append(np.asarray(s.labels, dtype=np.int64))
        used.append(n)
    if not used:
        raise InputError(f"split {split!r}: no matching.json and none of its {len(names)} "
                         "scenes has labels, so nothing says which class a cluster is; pass "
                         "--matching with the matching.json of a labelled evaluation of the "
                         "checkpoint")
    rec = _prediction_record(pred_dir)
    p, g = np.concatenate(preds), np.concatenate(gts)
    n_clusters = rec.get("n_clusters") if isinstance(rec.get("n_clusters"), int) else (
        int(p.max(initial=0)) + 1)
    m = segmentation_metrics(p, g, len(class_names), class_names=class_names)
    m["cluster_confusion"] = confusion_matrix(p, g, n_clusters, len(class_names))
    return Matching.from_evaluation(m, n_clusters=n_clusters, class_names=class_names,
                                    split=split, scenes=used,
                                    checkpoint=str(rec.get("checkpoint") or ""),
                                    source=source)


# ---------------------------------------------------------------------------------- writers
def nuscenes_eval_set(reader, split: str) -> str:
    """The devkit's name of a split: ``mini_train`` / ``mini_val`` for ``train`` / ``val``
    of v1.0-mini, else the split's own name."""
    if getattr(reader, "version", None) == "v1.0-mini" and split in ("train", "val"):
        return f"mini_{split}"
    return str(split)


def _write_raw(path: Path, array: np.ndarray) -> None:
    atomic_write_bytes(path, np.ascontiguousarray(array).tobytes())


def _write_scene(fmt: str, out: Path, scene: str, classes: np.ndarray, reader, eval_set: str):
    if fmt == "nuscenes":
        if not hasattr(reader, "lidar_token"):
            raise InputError(f"nuscenes export: the {getattr(reader, 'format', '?')} reader "
                             "cannot name the LIDAR_TOP sample_data tokens")
        path = out / "lidarseg" / eval_set / f"{reader.lidar_token(scene)}_lidarseg.bin"
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_raw(path, (classes + 1).astype(np.uint8))
    elif fmt == "semantickitti":
        seq, _, frame = scene.partition("_")
        path = out / "sequences" / seq / "predictions" / f"{frame}.label"
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_raw(path, _KITTI_INV[classes + 1])
    elif fmt == "scannet":
        path = out / f"{scene}.txt"
        ids = np.asarray(SCANNET_NYU40_IDS, np.int64)[classes]
        atomic_write_text(path, "\n".join(map(str, ids.tolist())) + "\n")
    return path


def _check_classes(fmt: str, matching: Matching) -> None:
    want = {"nuscenes": NUSCENES_CLASSES, "semantickitti": SEMANTICKITTI_CLASSES,
            "scannet": SCANNET_CLASSES}[fmt]
    if tuple(matching.class_names) != tuple(want):
        raise InputError(f"--format {fmt}: the matching's classes are not the {fmt} "
                         f"benchmark's {len(want)} (it maps to {len(matching.class_names)} "
                         f"classes: {', '.join(matching.class_names[:4])}, ...); use --format "
                         "parquet")


def export_split(pred_dir, matching: Matching, format: str, out_dir, *, store, names,
                 split: str, reader=None, meta: Mapping | None = None,
                 matching_path=None, show_progress: bool = True) -> dict:
    """Write a split's predictions in a benchmark's format (module docstring).

    Parameters
    ----------
    pred_dir : str or PathLike
        ``<scene>.npy`` of each scene: int cluster ids (or, with a ``predict.json`` naming a
        matching, class ids), one per stored point or one per point of the scene's file.
    matching : Matching
        Gives every cluster its class.
    format : {"nuscenes", "semantickitti", "scannet", "parquet"}
    out_dir : str or PathLike
        Created; ``export.json`` there says what was written.
    store : SceneStore
        The scenes' points (their count, and their coordinates for ``parquet``).
    names : sequence of str
        The split's scenes.
    split : str
        The split's name (``eval_set`` of nuScenes, the parquet file's name).
    reader : dataset reader, optional
        Needed for ``nuscenes`` (the LiDAR tokens) and for scans of your own (their files'
        points); default the one ``matching.source`` names.
    meta : mapping, optional
        Overrides of :data:`NUSCENES_META`.
    matching_path : str or PathLike, optional
        The ``matching.json`` the matching was read from (named in ``export.json``).
    show_progress : bool, default=True

    Returns
    -------
    summary : dict
        What ``export.json`` holds: ``format``, ``split``, ``eval_set``, ``folder``,
        ``matching`` (split, scenes, checkpoint), ``n_scenes``, ``n_points`` (written labels),
        ``n_filled`` (points the reader dropped, labelled from their neighbours), ``files``
        (scene -> path relative to ``out_dir``).

    Raises
    ------
    InputError
        Unknown format, classes of another dataset, missing predictions, predictions of
        another checkpoint.
    """
    if format not in FORMATS:
        raise InputError(f"format: expected one of {sorted(FORMATS)}, got {format!r}")
    names = list(names)
    if not names:
        raise InputError(f"split {split!r}: no scenes to export")
    if format != "parquet":
        _check_classes(format, matching)
    pred_dir, out = as_path(pred_dir), as_path(out_dir)
    as_classes = _check_predictions(pred_dir, names, matching)
    if reader is None and (format == "nuscenes" or matching.source.get("dataset") == "scans"):
        reader = reader_from_source(matching.source)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    eval_set = nuscenes_eval_set(reader, split) if format == "nuscenes" else str(split)
    files, tables, n_points, n_filled = {}, [], 0, 0
    for scene in progress(names, desc=f"export {format}", disable=None if show_progress else True):
        xyz, kept = _file_points(store, scene, reader, need_xyz=format == "parquet")
        n_stored = int(store.info(scene)["n_points"])
        if int(kept.sum()) != n_stored:
            raise InputError(f"scene {scene!r}: its file has {int(kept.sum())} points the reader "
                             f"keeps, the store {n_stored}: the file changed since it was "
                             "prepared")
        ids = _scene_labels(pred_dir, scene, n_stored, kept)
        if as_classes:
            bad = (ids < 0) | (ids >= len(matching.class_names))
            if bad.any():
                raise InputError(f"{pred_dir / (scene + '.npy')}: class ids outside the "
                                 f"matching's {len(matching.class_names)} classes")
            clusters, classes = np.full(ids.shape, -1, np.int64), ids
        else:
            clusters, classes = ids, matching.apply(ids)
        full_classes = classes if kept.all() else fill_dropped(classes, xyz, kept)
        n_filled += int((~kept).sum())
        n_points += int(kept.shape[0])
        if format == "parquet":
            full_clusters = clusters if kept.all() else fill_dropped(clusters, xyz, kept)
            tables.append(_parquet_table(scene, xyz, kept, full_clusters,
                                         full_classes, matching.class_names))
            continue
        files[scene] = _write_scene(format, out, scene, full_classes, reader,
                                    eval_set).relative_to(out).as_posix()
    if format == "parquet":
        files = {n: f"{split}.parquet" for n in names}
        _write_parquet(out / f"{split}.parquet", tables)
    if format == "nuscenes":
        (out / eval_set).mkdir(exist_ok=True)
        atomic_write_text(out / eval_set / "submission.json",
                          json.dumps({"meta": {**NUSCENES_META, **dict(meta or {})}}, indent=1))
    summary = {"format": format, "split": str(split), "eval_set": eval_set,
               "folder": str(out), "n_scenes": len(names), "n_points": n_points,
               "n_filled": n_filled,
               "matching": {"file": None if matching_path is None else str(matching_path),
                            "split": matching.split, "n_scenes": len(matching.scenes),
                            "checkpoint": matching.checkpoint,
                            "n_clusters": matching.n_clusters},
               "files": files}
    atomic_write_text(out / EXPORT_FILE, json.dumps(summary, indent=1))
    return summary


def _parquet_table(scene, xyz, kept, clusters, classes, class_names):
    import pyarrow as pa

    xyz = np.asarray(xyz, dtype=np.float32)
    names = pa.array(list(class_names), pa.string())
    return pa.table({
        "scene": pa.DictionaryArray.from_arrays(np.zeros(len(kept), np.int32),
                                                pa.array([scene], pa.string())),
        "point": pa.array(np.arange(len(kept), dtype=np.int64)),
        "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
        "kept": pa.array(kept),
        "cluster": pa.array(clusters.astype(np.int32)),
        "class_id": pa.array(classes.astype(np.int16)),
        "class_name": pa.DictionaryArray.from_arrays(classes.astype(np.int32), names),
    })


def _write_parquet(path: Path, tables: list) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    # One dictionary per column over all scenes (scene and class names stay categorical).
    table = pa.concat_tables(tables).unify_dictionaries()
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


# ----------------------------------------------------------------------------- benchmarks
def nuscenes_iou(conf) -> tuple:
    """mIoU and per-class IoU as the nuScenes-lidarseg devkit computes them.

    From ``nuscenes.eval.lidarseg.utils.ConfusionMatrix`` (nuscenes-devkit 1.2.0, Apache
    2.0): the row and column of class 0 (ignore) are zeroed, ``IoU = TP / (GT + P - TP)``
    with the union cast to float32, and the mean is ``nanmean`` over the 17 indices, so index
    0 and classes with neither ground truth nor prediction are left out.

    Parameters
    ----------
    conf : array-like of shape (17, 17), int
        Points of ground-truth challenge class (rows) predicted as class (columns).

    Returns
    -------
    miou : float
    iou : ndarray of shape (17,), float64
        NaN where the union is empty (always at index 0).
    """
    c = np.array(conf, dtype=np.int64)
    c[0, :] = 0
    c[:, 0] = 0
    tp = np.diagonal(c)
    union = c.sum(axis=1) + c.sum(axis=0) - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = tp / union.astype(np.float32)
    return float(np.nanmean(iou)), iou


def semantickitti_iou(conf) -> tuple:
    """mIoU and per-class IoU as SemanticKITTI's ``evaluate_semantics.py`` computes them.

    Reimplemented from semantic-kitti-api (``auxiliary/np_ioueval.py``, ``iouEval``; MIT
    licence, University of Bonn): the confusion of learning ids has predictions as
    rows and ground truth as columns; the ground-truth column of class 0 (unlabelled, the
    ``learning_ignore`` class) is zeroed; ``IoU = TP / (TP + FP + FN + 1e-15)`` and the mean
    is over all 19 classes, so a class absent from ground truth and predictions counts 0.

    Parameters
    ----------
    conf : array-like of shape (20, 20), int
        Points predicted as learning id (rows) of true learning id (columns).

    Returns
    -------
    miou : float
    iou : ndarray of shape (19,), float64
        Classes 1..19.
    """
    c = np.array(conf, dtype=np.int64)
    c[:, 0] = 0
    tp = np.diag(c)
    fp = c.sum(axis=1) - tp
    fn = c.sum(axis=0) - tp
    iou = tp / (tp + fp + fn + 1e-15)
    return float(iou[1:].mean()), iou[1:]


def scannet_iou(conf) -> tuple:
    """mIoU and per-class IoU as ScanNet's ``evaluate_semantic_label.py`` computes them.

    Reimplemented from the ScanNet benchmark scripts (``BenchmarkScripts/3d_evaluation/
    evaluate_semantic_label.py``, MIT-style licence, A. Dai et al.): only vertices whose ground truth
    is one of the 20 valid NYU40 ids count; for class ``l``, FN are its vertices predicted as
    anything else (any id), FP the vertices of the other valid classes predicted ``l``;
    ``IoU = TP / (TP + FP + FN)``, undefined (NaN) where that is 0. The script prints per-class
    IoU only; the mean is over the classes where it is defined (the benchmark's table averages
    its 20 classes, all present in its test scenes).

    Parameters
    ----------
    conf : array-like of shape (41, 41), int
        Vertices of true NYU40 id (rows) predicted as NYU40 id (columns).

    Returns
    -------
    miou : float
    iou : ndarray of shape (20,), float64
        In the order of :data:`~logosp.data.classes.SCANNET_NYU40_IDS`.
    """
    c = np.asarray(conf, dtype=np.int64)
    valid = np.asarray(SCANNET_NYU40_IDS)
    iou = np.full(len(valid), np.nan)
    for i, lab in enumerate(valid):
        tp = c[lab, lab]
        fn = c[lab, :].sum() - tp
        fp = c[valid[valid != lab], lab].sum()
        if tp + fp + fn:
            iou[i] = tp / (tp + fp + fn)
    return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan"), iou


def _read_export(fmt: str, out: Path, rel: str) -> np.ndarray:
    # Read whole (a local file or an object in the bucket): np.fromfile needs a local path.
    data = as_path(out).joinpath(rel).read_bytes()
    if fmt == "nuscenes":
        return np.frombuffer(data, dtype=np.uint8).astype(np.int64)
    if fmt == "semantickitti":
        return _KITTI_LUT[np.frombuffer(data, dtype=np.int32) & 0xFFFF]
    return np.loadtxt(data.decode("ascii").splitlines(), dtype=np.int64, ndmin=1)


def _benchmark_gt(fmt: str, labels: np.ndarray) -> np.ndarray:
    """Our class ids (-1 ignore) as the benchmark's ground-truth ids."""
    if fmt == "scannet":
        return np.where(labels >= 0, np.asarray(SCANNET_NYU40_IDS)[np.maximum(labels, 0)], 0)
    return labels + 1  # nuScenes challenge index / SemanticKITTI learning id; -1 -> 0


def benchmark_split(summary: Mapping, reader) -> dict | None:
    """The benchmark's mIoU and per-class IoU on an export's files (:func:`export_split`'s
    ``summary``), against the labels of the original files.

    Parameters
    ----------
    summary : mapping
        What :func:`export_split` returned (or its ``export.json``).
    reader : dataset reader
        Reads the ground truth as the benchmark does (:func:`reader_from_source` with
        ``benchmark=True``: every point of the file, no range limit).

    Returns
    -------
    dict or None
        ``format``, ``folder``, ``eval_set``, ``mIoU``, ``per_class_iou`` (class name ->
        IoU, None where the benchmark leaves the class out), ``n_scenes`` (with labels),
        ``n_points``; None for ``parquet`` or when no scene has labels.
    """
    fmt, out = summary["format"], as_path(summary["folder"])
    if fmt == "parquet":
        return None
    size = {"nuscenes": 17, "semantickitti": 20, "scannet": 41}[fmt]
    conf = np.zeros((size, size), dtype=np.int64)
    n_scenes = n_points = 0
    for scene, rel in summary["files"].items():
        labels = reader.read(scene).labels
        if labels is None:
            continue
        gt = _benchmark_gt(fmt, np.asarray(labels, dtype=np.int64))
        pred = _read_export(fmt, out, rel)
        if pred.shape != gt.shape:
            raise CorruptFileError(f"{out / rel}: {pred.shape[0]} labels for the "
                                   f"{gt.shape[0]} points of scene {scene!r}")
        if fmt == "semantickitti":
            np.add.at(conf, (pred, gt), 1)
        else:
            keep = gt > 0 if fmt == "scannet" else slice(None)
            np.add.at(conf, (gt[keep], pred[keep]), 1)
        n_scenes += 1
        n_points += int(gt.shape[0])
    if not n_scenes:
        return None
    if fmt == "nuscenes":
        miou, iou = nuscenes_iou(conf)
        per, names = iou[1:], NUSCENES_CLASSES
    elif fmt == "semantickitti":
        miou, per = semantickitti_iou(conf)
        names = SEMANTICKITTI_CLASSES
    else:
        miou, per = scannet_iou(conf)
        names = SCANNET_CLASSES
    return {"format": fmt, "folder": str(out), "eval_set": summary.get("eval_set"),
            "mIoU": miou,
            "per_class_iou": {n: (None if np.isnan(v) else float(v)) for n, v in zip(names, per)},
            "n_scenes": n_scenes, "n_points": n_points}
