"""Inference with a trained network: rebuild it from a checkpoint, predict per-point labels.

At test time there are no superpoints (DESIGN.md §2, step 7): every point takes the class
of the centroid closest in cosine to its network feature.
"""

from __future__ import annotations

import hashlib
import numbers
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from logosp.config import config_from_dict
from logosp.evaluation.export import write_label_ply
from logosp.exceptions import CorruptFileError, InputError, LogospError
from logosp.models.checkpoint import load_checkpoint
from logosp.models.network import make_network, point_features
from logosp.utils.atomic import atomic_path
from logosp.utils.hashing import file_sha256
from logosp.utils.progress import progress

__all__ = ["checkpoint_digest", "load_trained", "predict_labels", "predict_store"]

_REQUIRED_KEYS = ("model", "config", "model_planes")


def checkpoint_digest(path) -> str:
    """First 16 hex digits of the SHA-256 of a checkpoint file: names the weights that made
    a prediction (stored with it, so a rerun with other weights recomputes)."""
    path = Path(path)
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
    return float(cfg.network.voxel_size), str(cfg.network.input)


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
        Gives ``network.voxel_size`` and ``network.input``.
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
                write_label_ply(out / f"{n}.ply", s.xyz, labels, n_labels=c.shape[0])
        counts += np.bincount(labels, minlength=c.shape[0])
        computed += 1
        n_points += labels.shape[0]
    return {"n_scenes": len(names), "n_computed": computed, "n_skipped": skipped,
            "n_points": n_points, "meta": meta, "label_counts": counts.tolist()}
