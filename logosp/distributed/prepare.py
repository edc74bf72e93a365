"""Read a dataset into a scene store, one Ray task per scene, resumable.

A task reads one scene with the dataset reader and writes it with
:meth:`SceneStore.write <logosp.data.store.SceneStore.write>`, whose shards are renamed into
place and whose completion marker is written last. A rerun therefore skips every scene the
store reports finished (:meth:`~logosp.data.store.SceneStore.has`) and rewrites only those
that were in flight when a run was killed; nothing is lost or written twice. A scene whose
read fails is reported by name and the others go on.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Optional

import numpy as np

from logosp.data.store import SceneStore
from logosp.distributed.scenes import init_ray, map_scenes
from logosp.exceptions import ConfigError, InputError
from logosp.utils.fs import as_path

__all__ = ["TASK_MEMORY", "store_conflict", "prepare_dataset", "prepare_scene"]

#: Ray memory request of one scene's task, in bytes. A scene's size is not known before it is
#: read, so the request is flat: a process reading a 3,000-point ScanNet sample with three
#: 1296 x 968 frames peaks at about 210 MiB, and published scans hold up to about 100 times
#: the points.
TASK_MEMORY = 1 << 30


def _stats(scene, n_classes: int, skipped: bool) -> dict:
    hist = None
    if scene.labels is not None:
        # Slot 0 counts ignored points (-1), slot c + 1 class c.
        hist = np.bincount(scene.labels + 1, minlength=n_classes + 1).tolist()
    return {"scene": scene.name, "n_points": scene.n_points, "n_frames": len(scene.frames),
            "histogram": hist, "skipped": skipped}


def prepare_scene(scene_id: str, *, reader, store_path: str, overwrite: bool = False) -> dict:
    """Read ``scene_id`` with ``reader`` and write it to the store at ``store_path``.

    Parameters
    ----------
    scene_id : str
    reader : dataset reader
        From :func:`logosp.data.readers.get_reader`.
    store_path : str
        The store folder (each task opens it itself, so only the path travels).
    overwrite : bool, default=False
        Rewrite a scene the store already has.

    Returns
    -------
    stats : dict
        ``scene``, ``n_points``, ``n_frames``, ``histogram`` (ignored count, then one count per
        class; None when unlabelled) and ``skipped`` (True when it was already stored).
    """
    store = SceneStore(store_path)
    n_classes = len(_class_names(reader))
    if not overwrite and store.has(scene_id):
        return _stats(store.load(scene_id, frames=False), n_classes, skipped=True) | {
            "n_frames": store.info(scene_id)["n_frames"]}
    scene = reader.read(scene_id)
    if scene.name != scene_id:
        raise InputError(f"reader returned scene {scene.name!r} for id {scene_id!r}")
    store.write(scene)
    return _stats(scene, n_classes, skipped=False)


def _class_names(reader) -> tuple:
    from logosp.data.classes import class_names

    # Readers of user-defined classes (your own scans) carry their names.
    own = getattr(reader, "class_names", None)
    return tuple(own) if own is not None else class_names(reader.dataset)


def store_conflict(reader, store_path) -> tuple:
    """``(old, new)``: the reader settings a store at ``store_path`` was prepared with, where
    they differ from ``reader``'s (``old`` is None when they agree or there is no store yet),
    and ``reader``'s. Writes nothing."""
    record = {"dataset": reader.dataset, "format": reader.format,
              "reader_options": _jsonable(reader.options())}
    if not (as_path(store_path) / "store.json").is_file():
        return None, record
    attrs = SceneStore(store_path, create=False).attrs
    old = {k: attrs.get(k) for k in record if k in attrs}
    return (old if old and old != {k: record[k] for k in old} else None), record


def prepare_dataset(reader, store_path, *, split: str = "all", num_workers: int = 1,
                    use_ray: bool = True, overwrite: bool = False,
                    scene_ids: Optional[list] = None, address: Optional[str] = None) -> dict:
    """Write every scene of ``split`` to the store, one task per scene.

    Parameters
    ----------
    reader : dataset reader
        From :func:`logosp.data.readers.get_reader`.
    store_path : str or PathLike
        Created when missing. Its ``store.json`` records the dataset, format and reader
        options; a rerun with other options raises instead of mixing scenes.
    split : str, default="all"
        Passed to ``reader.scene_ids``.
    num_workers : int or "auto", default=1
        Scenes read concurrently (Ray tasks in flight; :func:`~logosp.distributed.scenes.
        map_scenes`), each asking for one CPU and :data:`TASK_MEMORY`.
    use_ray : bool, default=True
        False reads the scenes one after another in this process.
    overwrite : bool, default=False
        Rewrite scenes already in the store (and allow changed options).
    scene_ids : list of str, optional
        Restrict to these scenes (they must belong to the split).
    address : str, optional
        Ray cluster address (default ``$RAY_ADDRESS`` or a local instance).

    Returns
    -------
    summary : dict
        ``n_scenes``, ``n_written``, ``n_skipped``, ``n_failed``, ``n_points``, ``n_frames``,
        ``label_histogram`` ({class name: points, "ignore": points}), ``failed`` (list of
        ``{"scene", "error"}``), ``seconds``, plus the dataset, format, split and store.
    """
    if num_workers != "auto" and (isinstance(num_workers, bool)
                                  or not isinstance(num_workers, int) or num_workers < 1):
        raise ConfigError(f"num_workers: expected a positive int or 'auto', got "
                          f"{num_workers!r}")
    t0 = time.perf_counter()
    ids = reader.scene_ids(split)
    if scene_ids is not None:
        unknown = sorted(set(scene_ids) - set(ids))
        if unknown:
            raise InputError(f"scene_ids: {unknown[:5]} are not scenes of split {split!r} "
                             f"under {reader.root}")
        ids = [s for s in ids if s in set(scene_ids)]
    if not ids:
        raise InputError(f"{reader.root}: split {split!r} has no {reader.dataset} scenes in the "
                         f"{reader.format} layout")
    names = _class_names(reader)
    old, record = store_conflict(reader, store_path)
    if old and not overwrite:
        raise ConfigError(f"{store_path}: the store was prepared with {old}, not {record}; "
                          "use another store folder, or rewrite it (--overwrite)")
    store = SceneStore(store_path)
    store.set_attrs(class_names=list(names), **record)
    if use_ray:
        init_ray(address)
    fn = functools.partial(prepare_scene, reader=reader, store_path=str(as_path(store_path)),
                           overwrite=overwrite)
    results = map_scenes(fn, ids, num_workers=num_workers, desc=f"prepare {reader.dataset}",
                         use_ray=use_ray, progress_dir=store.path,
                         memory_per_task=TASK_MEMORY)
    hist = np.zeros(len(names) + 1, dtype=np.int64)
    summary = {"dataset": reader.dataset, "format": reader.format, "split": split,
               "store": str(store.path), "n_scenes": len(ids), "n_written": 0, "n_skipped": 0,
               "n_failed": 0, "n_points": 0, "n_frames": 0, "failed": []}
    for r in results:
        if not r.ok:
            summary["n_failed"] += 1
            summary["failed"].append({"scene": str(r.item), "error": r.error})
            continue
        v = r.value
        summary["n_skipped" if v["skipped"] else "n_written"] += 1
        summary["n_points"] += v["n_points"]
        summary["n_frames"] += v["n_frames"]
        if v["histogram"] is not None:
            hist += np.asarray(v["histogram"], dtype=np.int64)
    summary["label_histogram"] = {"ignore": int(hist[0]),
                                  **{n: int(c) for n, c in zip(names, hist[1:])}}
    store.write_manifest()
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    return summary


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
