"""Feature arrays for scenes without frames, so that they train with the others.

A scene with no posed images has no 2D features to project. Two cases, one per ``mode``:

- ``"no_target"``: other scenes of the split have frames and are distilled; this scene gets
  zero features and an all-False ``feature_mask`` (no distillation target), and is labelled
  from the distilled network's features like every scene in the rounds;
- ``"points"``: no scene of the split has frames, so training runs without distillation;
  the features are the points' own colour and normal descriptors
  (:func:`logosp.features.points.point_descriptors`), which make the first round's
  pseudo-labels (later rounds use the network's features).

The arrays are the ones :mod:`logosp.distributed.features` writes (``features``,
``feature_views``, ``feature_mask``, the mask last), with a meta naming the mode, so a rerun
skips finished scenes and the training stage reads every scene alike.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from logosp.data.store import SceneStore
from logosp.distributed.features import FEATURE_KEYS
from logosp.distributed.scenes import map_scenes
from logosp.exceptions import InputError

__all__ = ["FRAMELESS_MODES", "frameless_meta", "store_frameless_features"]

#: What a scene without frames gets (module docstring).
FRAMELESS_MODES = ("no_target", "points")
_FORMAT = 1


def frameless_meta(mode: str, *, dim: int = 384, voxel_size: float = 0.05,
                   normal_radius: float = 3.0) -> dict:
    """The meta stored with (and compared on resume against) a frameless scene's arrays."""
    if mode not in FRAMELESS_MODES:
        raise InputError(f"mode: expected one of {FRAMELESS_MODES}, got {mode!r}")
    meta = {"format": _FORMAT, "dtype": "float16", "encoder": f"frameless:{mode}",
            "dim": int(dim)}
    if mode == "points":
        meta.update(voxel_size=float(voxel_size), normal_radius=float(normal_radius))
    return meta


def _frameless_one(name: str, *, store_path: str, meta: dict, overwrite: bool) -> dict:
    from logosp.features.points import point_descriptors

    store = SceneStore(store_path, create=False)
    if not overwrite and all(store.has_array(name, k, meta) for k in FEATURE_KEYS):
        return {"status": "skipped", "n_points": int(store.info(name)["n_points"])}
    scene = store.load(name, frames=False)
    n, dim = scene.n_points, meta["dim"]
    if meta["encoder"] == "frameless:points":
        feats = point_descriptors(scene.xyz, scene.rgb, voxel_size=meta["voxel_size"],
                                  normal_radius=meta["normal_radius"], dim=dim)
        mask = np.ones(n, bool)
    else:
        feats = np.zeros((n, dim), np.float32)
        mask = np.zeros(n, bool)
    store.write_array(name, "features", feats.astype(np.float16), meta=meta)
    store.write_array(name, "feature_views", np.zeros(n, np.int32), meta=meta)
    store.write_array(name, "feature_mask", mask, meta=meta)
    return {"status": "computed", "n_points": n}


def store_frameless_features(store, names: Sequence[str], *, mode: str, dim: int = 384,
                             voxel_size: float = 0.05, normal_radius: float = 3.0,
                             num_workers: int = 1, use_ray: bool = True,
                             overwrite: bool = False) -> list:
    """Write the feature arrays of frameless scenes (module docstring), one task per scene.

    Parameters
    ----------
    store : SceneStore or str or PathLike
    names : sequence of str
        Scenes without frames.
    mode : {"no_target", "points"}
    dim : int, default=384
        Feature width (the network's output: 384 for ViT-S/14 targets).
    voxel_size, normal_radius : float
        Normal neighbourhood ``normal_radius * voxel_size`` of the ``"points"`` descriptors.
    num_workers, use_ray, overwrite
        As in :func:`logosp.distributed.features.extract_store_features`.

    Returns
    -------
    list of TaskResult
        ``value``: ``{"status": "computed" | "skipped", "n_points"}``.

    Raises
    ------
    InputError
        A scene not in the store, or one that has frames.
    """
    store = store if isinstance(store, SceneStore) else SceneStore(store, create=False)
    meta = frameless_meta(mode, dim=dim, voxel_size=voxel_size, normal_radius=normal_radius)
    names = list(names)
    for n in names:
        if not store.has(n):
            raise InputError(f"names: scene {n!r} is not in the store {store.path}")
        if store.info(n)["n_frames"]:
            raise InputError(f"scene {n!r} has {store.info(n)['n_frames']} frames; project its "
                             "2D features instead (extract_store_features)")
    fn = functools.partial(_frameless_one, store_path=str(store.path), meta=meta,
                           overwrite=overwrite)
    from logosp.distributed.superpoints import TASK_MEMORY_BASE, TASK_MEMORY_PER_POINT

    # The descriptors estimate normals on the voxels as the superpoints do: their request.
    points = {n: int(store.info(n)["n_points"]) for n in names}
    return map_scenes(fn, names, num_workers=num_workers, desc=f"features ({mode})",
                      use_ray=use_ray, memory_per_task=lambda n: (
                          TASK_MEMORY_BASE + TASK_MEMORY_PER_POINT * points[n]))
