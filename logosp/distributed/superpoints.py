"""Initial superpoints of every scene of a store, one Ray task per scene.

Each task loads its scene, runs :func:`logosp.superpoints.compute` and writes the ids as the
scene's ``"superpoints"`` array (atomically, with the settings as its meta). A rerun with the
same settings skips scenes whose array is there with matching meta; a failing scene is reported
by name and the others go on. The seed of a scene derives from ``(seed, scene name)``, so ids
do not depend on the number of workers or the order of scenes.
"""

from __future__ import annotations

import functools
import time

from logosp.exceptions import InputError
from logosp.utils.random import derive_seed

__all__ = ["SUPERPOINTS_KEY", "build_superpoints", "settings_meta", "superpoint_meta",
           "superpoints_for_scene"]

SUPERPOINTS_KEY = "superpoints"
_META_VERSION = 1

#: Ray memory request of a scene's task: a base for the worker process and the loaded scene,
#: plus bytes per point. Measured with the scannet-paper settings on 80k points of the real
#: ScanNet scan and on the scan tiled to 320k points: 1.4 kB per point above a process of
#: about 200 MiB, at both sizes; the request leaves about 40 % above that.
TASK_MEMORY_BASE = 512 << 20
TASK_MEMORY_PER_POINT = 2 << 10


def superpoint_meta(method: str, voxel_size: float, params: dict | None, min_points: int,
                    seed: int) -> dict:
    """The settings recorded with a scene's superpoints (the resume key): method, voxel size,
    every method parameter with its default filled in, minimum size and seed."""
    from logosp.superpoints import DEFAULT_PARAMS

    if method not in DEFAULT_PARAMS:
        raise InputError(f"method: expected one of {tuple(DEFAULT_PARAMS)}, got {method!r}")
    params = dict(params or {})
    unknown = sorted(set(params) - set(DEFAULT_PARAMS[method]))
    if unknown:
        raise InputError(f"method {method!r}: unknown parameter(s) {unknown}; accepted: "
                         f"{sorted(DEFAULT_PARAMS[method])}")
    full = {**DEFAULT_PARAMS[method], **params}
    return {"version": _META_VERSION, "method": method, "voxel_size": float(voxel_size),
            "params": full, "min_points": int(min_points), "seed": int(seed)}


def superpoints_for_scene(name: str, *, store_path: str, meta: dict, overwrite: bool = False,
                          verify: str = "size") -> dict:
    """Compute and store one scene's superpoints (the body of a task).

    Returns
    -------
    dict
        ``scene``, ``skipped`` and, when computed, ``seconds``, the statistics of
        :func:`~logosp.superpoints.superpoint_stats` and ``purity`` when the scene has labels.
    """
    from logosp.data.store import SceneStore
    from logosp.superpoints import compute, purity, superpoint_stats

    store = SceneStore(store_path, create=False, verify=verify)
    if not overwrite and store.has_array(name, SUPERPOINTS_KEY, meta):
        return {"scene": name, "skipped": True}
    scene = store.load(name, frames=False)
    t0 = time.perf_counter()
    ids = compute(scene.xyz, scene.rgb, scene.normals, method=meta["method"],
                  voxel_size=meta["voxel_size"], min_points=meta["min_points"],
                  random_state=derive_seed(meta["seed"], name), **meta["params"])
    seconds = time.perf_counter() - t0
    store.write_array(name, SUPERPOINTS_KEY, ids, meta=meta)
    out = {"scene": name, "skipped": False, "seconds": seconds, **superpoint_stats(ids)}
    if scene.labels is not None:
        out["purity"] = purity(ids, scene.labels)
    return out


def settings_meta(settings=None, seed: int = 0) -> dict:
    """:func:`superpoint_meta` of a config's ``superpoints`` section.

    Parameters
    ----------
    settings : SuperpointConfig or mapping, optional
        The section (:class:`~logosp.config.SuperpointConfig`), or what its ``params()``
        returns (``method``, ``voxel_size``, ``min_points`` and the method's parameters).
        Default: ``SuperpointConfig()``.
    seed : int, default=0
    """
    if settings is None:
        from logosp.config import SuperpointConfig

        settings = SuperpointConfig()
    sp = dict(settings.params() if hasattr(settings, "params") else settings)
    try:
        method, voxel, min_points = sp.pop("method"), sp.pop("voxel_size"), sp.pop("min_points")
    except KeyError as exc:
        raise InputError(f"superpoint settings: {exc.args[0]!r} missing (expected method, "
                         "voxel_size, min_points and the method's parameters)") from None
    return superpoint_meta(method, voxel, sp, min_points, seed)


def build_superpoints(store, settings=None, *, seed: int = 0, names=None, num_workers: int = 1,
                      use_ray: bool = True, overwrite: bool = False) -> list:
    """Superpoints for the scenes of ``store``, as Ray tasks (``num_workers`` in flight).

    Parameters
    ----------
    store : SceneStore or path
    settings : SuperpointConfig or mapping, optional
        The config's ``superpoints`` section (:func:`settings_meta`); default
        ``SuperpointConfig()``.
    seed : int, default=0
        Dataset seed; scene ``s`` uses ``derive_seed(seed, s)``.
    names : list of str, optional
        Scenes to process (default: all finished scenes of the store).
    num_workers : int or "auto", default=1
        Scenes processed at once (:func:`~logosp.distributed.scenes.map_scenes`); each
        task asks for one CPU and :data:`TASK_MEMORY_BASE` + :data:`TASK_MEMORY_PER_POINT`
        bytes per point of its scene.
    use_ray : bool, default=True
        False runs in this process.
    overwrite : bool, default=False
        Recompute scenes whose superpoints already match the settings.

    Returns
    -------
    list of TaskResult
        One per scene, in order; ``value`` is the dict of :func:`superpoints_for_scene`.
    """
    from logosp.data.store import SceneStore
    from logosp.distributed.scenes import map_scenes

    if not isinstance(store, SceneStore):
        store = SceneStore(store, create=False)
    meta = settings_meta(settings, seed)
    names = store.names() if names is None else list(names)
    missing = [n for n in names if not store.has(n)]
    if missing:
        raise InputError(f"names: not in the store {store.path}: {missing[:5]}"
                         f"{' ...' if len(missing) > 5 else ''}")
    fn = functools.partial(superpoints_for_scene, store_path=str(store.path), meta=meta,
                           overwrite=overwrite, verify=store.verify)
    sizes = {n: int(store.info(n)["n_points"]) for n in names} if use_ray else {}
    return map_scenes(fn, names, num_workers=num_workers, desc="superpoints", use_ray=use_ray,
                      progress_dir=store.path, memory_per_task=lambda n: (
                          TASK_MEMORY_BASE + TASK_MEMORY_PER_POINT * sizes[n]))
