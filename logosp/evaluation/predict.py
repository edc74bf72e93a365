"""Inference with a trained network: rebuild it from a checkpoint, predict per-point labels.

At test time there are no superpoints (DESIGN.md §2, step 7): every point takes the class
of the centroid closest in cosine to its network feature. :func:`predict_scene` does it for
one scene of a store and writes the outputs (what ``logosp predict`` and every job's predict
stage map over scenes, :mod:`logosp.distributed.predict`);  with an evaluation's
matching (:mod:`logosp.evaluation.matching`) its outputs hold class ids.
"""

from __future__ import annotations

import hashlib
import json
import numbers
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from logosp.config import config_from_dict
from logosp.data.clouds import write_labelled_ply
from logosp.data.store import SceneStore
from logosp.evaluation.export import write_label_ply
from logosp.exceptions import CorruptFileError, InputError, LogospError
from logosp.models.checkpoint import load_checkpoint
from logosp.models.network import make_network, point_features
from logosp.utils.atomic import atomic_path, atomic_write_text
from logosp.utils.fs import as_path, is_uri
from logosp.utils.hashing import file_sha256

__all__ = ["PREDICTION_KEY", "RECORD_NAME", "checkpoint_digest", "forget_models",
           "load_trained", "matching_for", "matching_key", "open_prediction_dir", "predict_labels",
           "predict_scene", "prediction_meta", "scene_names"]

_REQUIRED_KEYS = ("model", "config", "model_planes")


def checkpoint_digest(path) -> str:
    """First 16 hex digits of the SHA-256 of a checkpoint file: names the weights that made
    a prediction (stored with it, so a rerun with other weights recomputes)."""
    path = as_path(path)
    if not path.is_file():
        raise CorruptFileError(f"{path}: checkpoint not found")
    return file_sha256(path)[:16]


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
        A ``checkpoint.pt`` written by :func:`logosp.models.checkpoint.save_checkpoint`.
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
    path = as_path(checkpoint_path)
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
        The distillation voxel (``cfg.network.voxel_size``: 5 cm indoor, 15 cm nuScenes).
    input_mode : {"rgb", "xyz"}, default="rgb"

    Returns
    -------
    labels : ndarray of shape (n_points,), dtype int64, in ``[0, n_classes)``
    """
    c = _check_centroids(centroids, "centroids")
    f = point_features(model, xyz, rgb, voxel_size=voxel_size, input_mode=input_mode)
    if f.shape[1] != c.shape[1]:
        raise InputError(f"centroids: {c.shape[1]} features per centroid but the network "
                         f"outputs {f.shape[1]}")
    # argmax of cos(f, c) = argmax of f . c_hat for each point (|f| is a positive factor).
    return np.argmax(f @ c.T, axis=1).astype(np.int64)


def scene_names(store, names=None) -> list:
    """``names`` (default: every scene of ``store``), checked to be scenes of the store.

    Raises
    ------
    InputError
        No scene to process, or scenes the store does not have (the message names them).
    """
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
    return float(cfg.network.voxel_size), str(cfg.network.input)


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, array)


# ------------------------------------------------------------------- one scene at a time
#: The store array of a scene's predicted cluster ids (int64 (n_points,)).
PREDICTION_KEY = "prediction"
#: What a prediction folder was made with; a rerun resumes only a folder of the same.
RECORD_NAME = "predict.json"

_MODELS: dict = {}


def _cached_model(checkpoint: str, digest: str, device):
    """The checkpoint's model, loaded once per process (a Ray worker predicts many scenes)."""
    key = (str(checkpoint), digest, str(device))
    if key not in _MODELS:
        _MODELS.clear()
        # Centroids come with the task (the checkpoint's, or --centroids-from's).
        _MODELS[key] = load_trained(checkpoint, require_centroids=False, device=device)
    return _MODELS[key]


def forget_models() -> None:
    """Drop the models :func:`predict_scene` keeps loaded in this process."""
    _MODELS.clear()


def prediction_meta(digest: str, centroids) -> dict:
    """What a scene's ``prediction`` array is keyed by: the weights and the centroids.

    Parameters
    ----------
    digest : str
        :func:`checkpoint_digest` of the checkpoint.
    centroids : ndarray of shape (n_clusters, n_features)
    """
    c = _check_centroids(centroids, "centroids")
    return {"checkpoint": str(digest), "n_clusters": int(c.shape[0]),
            "centroids": hashlib.sha256(np.ascontiguousarray(c).tobytes()).hexdigest()[:16]}


def matching_for(path, checkpoint, n_clusters: int):
    """The ``matching.json`` at ``path`` for the clusters of ``checkpoint``.

    Parameters
    ----------
    path : str or PathLike
    checkpoint : str or PathLike
    n_clusters : int
        The checkpoint's class centroids.

    Returns
    -------
    Matching

    Raises
    ------
    InputError
        No such file, a matching of another cluster count, or of another checkpoint (its
        cluster ids name other clusters).
    CorruptFileError
        Not a logosp matching file.
    """
    from logosp.evaluation.matching import load_matching

    m = load_matching(path)
    m.check_checkpoint(n_clusters, where=str(checkpoint))
    digest = checkpoint_digest(checkpoint)
    if m.checkpoint and not (m.checkpoint.startswith(digest) or digest.startswith(m.checkpoint)):
        raise InputError(f"{path}: the matching of checkpoint {m.checkpoint}, not of "
                         f"{checkpoint} ({digest}): its cluster ids name other clusters; "
                         "evaluate this checkpoint to get its matching.json")
    return m


def matching_key(matching) -> str | None:
    """A short digest of a :class:`~logosp.evaluation.matching.Matching`'s classes (None for
    none): what a prediction folder records of the matching it applied."""
    if matching is None:
        return None
    text = json.dumps([list(matching.classes), list(matching.class_names)])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def open_prediction_dir(out_dir, names: Sequence[str], record: dict, *,
                        overwrite: bool = False, owned: bool = False) -> Path:
    """Make ``out_dir`` ready for predictions made as ``record`` says.

    A folder whose ``predict.json`` names other settings (another checkpoint, centroids,
    matching or store), or any with ``overwrite``, first loses the outputs of ``names``
    (``<scene>.npy``, ``<scene>.ply``), then gets the new record (atomic): a run killed in
    between redoes the removal, so the files a rerun finds are always of ``record``.

    Parameters
    ----------
    out_dir : str or PathLike
    names : sequence of str
        Every scene whose outputs the folder may hold (the store's scenes).
    record : dict
        JSON-serialisable settings of the predictions.
    overwrite : bool, default=False
    owned : bool, default=False
        The folder is the caller's own (a job's ``OUT/pred``): outputs found without a record
        are redone rather than refused.

    Returns
    -------
    Path
        ``out_dir``.

    Raises
    ------
    InputError
        ``out_dir`` is a file, or holds outputs of these scenes but no ``predict.json`` (files
        that are not predictions, e.g. the source clouds: they are never replaced unless
        ``overwrite``).
    """
    out = as_path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    path = out / RECORD_NAME
    try:
        old = json.loads(path.read_text()) if path.is_file() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        old = {}  # unreadable: a record of other settings
    present = [out / f"{n}{suffix}" for n in names for suffix in (".npy", ".ply")
               if (out / f"{n}{suffix}").exists()]
    if old is None and present and not (overwrite or owned):
        raise InputError(f"{out}: holds {present[0].name} (and {len(present) - 1} more outputs' "
                         f"names) but no {RECORD_NAME}: not a prediction folder; choose an "
                         "empty --out (or --overwrite to replace them)")
    if old != record or overwrite:
        for p in present:
            p.unlink(missing_ok=True)
        atomic_write_text(path, json.dumps(record, indent=1, sort_keys=True) + "\n")
    return out


def predict_scene(scene: str, *, store_path, checkpoint, meta: dict, out_dir, centroids,
                  matching=None, reader=None,
                  device="cpu", write_ply: bool = True, to_store: bool = True) -> dict:
    """Predict one scene of a store and write its outputs; skipped when they exist.

    Writes ``OUT_DIR/<scene>.npy`` (int64): the cluster id of every stored point, or with
    ``matching`` its class id; with ``reader``, one label
    per point of the scene's source file in file order (-1 for points the reader dropped).
    With ``write_ply``, ``<scene>.ply``: the points coloured by label (with ``reader``, every
    file point with its own colour and a ``label`` property). With ``to_store``, the cluster
    ids as the store array ``prediction`` (meta: ``meta``), written last.

    Parameters
    ----------
    scene : str
    store_path : str or PathLike
    checkpoint : str or PathLike
    meta : dict
        :func:`prediction_meta` of the checkpoint and ``centroids``.
    out_dir : str or PathLike
        Made ready by :func:`open_prediction_dir` (its files are of these settings).
    centroids : ndarray of shape (n_clusters, n_features)
        The classifier (the checkpoint's, from :func:`load_trained`, or others).
    matching : Matching, optional
        Cluster ids to class ids (:func:`~logosp.evaluation.matching.load_matching`).
    reader : object with ``source_points(scene)``, optional
        The dataset reader the store was prepared with (scans of your own).
    device : str, default="cpu"
    write_ply, to_store : bool, default=True

    Returns
    -------
    dict
        ``status`` ("computed" or "skipped"), ``n_points`` (labels written) and, when
        computed, ``counts`` (points per cluster, a list of ``n_clusters`` ints).
    """
    store = SceneStore(store_path, create=False)
    out = as_path(out_dir)
    npy, ply = out / f"{scene}.npy", out / f"{scene}.ply"
    if (npy.is_file() and (ply.is_file() or not write_ply)
            and (not to_store or store.has_array(scene, PREDICTION_KEY, meta))):
        if is_uri(npy):  # the header's shape, from the object's first bytes
            with npy.open("rb") as fh:
                shape = np.lib.format.read_array_header_1_0(fh)[0] if np.lib.format.read_magic(
                    fh) == (1, 0) else np.load(npy.open("rb")).shape
            return {"status": "skipped", "n_points": int(shape[0])}
        return {"status": "skipped", "n_points": int(np.load(npy, mmap_mode="r").shape[0])}
    model, _, cfg, _ = _cached_model(checkpoint, meta["checkpoint"], device)
    c = np.asarray(centroids)
    s = store.load(scene, frames=False)
    clusters = predict_labels(model, s.xyz, s.rgb, c, voxel_size=cfg.network.voxel_size,
                              input_mode=cfg.network.input)
    labels = clusters if matching is None else matching.apply(clusters)
    n_labels = int(c.shape[0]) if matching is None else len(matching.class_names)
    if reader is not None:
        cloud, rgb, kept = reader.source_points(scene)
        if int(kept.sum()) != s.n_points:
            raise InputError(f"{cloud.path}: the cloud has {int(kept.sum())} points now, the "
                             f"stored scene {s.n_points}; the file changed since it was "
                             "prepared (prepare it again into a new store)")
        full = np.full(cloud.n_points, -1, np.int64)
        full[kept] = labels
        _save_npy(npy, full)
        if write_ply:
            write_labelled_ply(ply, cloud.xyz, rgb, full)
        n = int(cloud.n_points)
    else:
        _save_npy(npy, labels)
        if write_ply:
            write_label_ply(ply, s.xyz, labels, n_labels=n_labels)
        n = int(labels.shape[0])
    if to_store:
        store.write_array(scene, PREDICTION_KEY, clusters, meta=meta)
    return {"status": "computed", "n_points": n,
            "counts": np.bincount(clusters, minlength=c.shape[0]).tolist()}
