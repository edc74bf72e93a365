"""Inference over a store's scenes as Ray tasks, one per scene: ``logosp predict`` and the
predict stage of every job (:mod:`logosp.pipeline.stages`) call :func:`predict_scenes`.

Each task runs :func:`logosp.evaluation.predict_scene` (the network is loaded once per
worker process). Outputs are written atomically and skipped when present, so a killed run
resumes; the folder's ``predict.json`` names the checkpoint, centroids and matching that made
them, and a folder of other settings is redone (:func:`logosp.evaluation.open_prediction_dir`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

from logosp.data.store import SceneStore
from logosp.distributed.scenes import map_scenes
from logosp.evaluation import (
    checkpoint_digest,
    forget_models,
    matching_key,
    open_prediction_dir,
    predict_scene,
    prediction_meta,
)
from logosp.utils.fs import as_path

__all__ = ["PredictRun", "TASK_MEMORY_BASE", "TASK_MEMORY_PER_POINT", "predict_scenes",
           "task_memory"]

#: Ray memory request of a task that runs the network on a scene: a base for the worker
#: process with torch and the network loaded, plus bytes per point. Measured on CPU with
#: Res16FPN18 at the default widths (32, 64, 128, 256; 384-d output) and 0.05 m voxels on
#: the real ScanNet scan, tiled: peak RSS 426 MiB at 3,000 points, 850 MiB at 81k and
#: 1882 MiB at 325k (4.3 kB per point above a process of about 400 MiB); the request leaves
#: about 40 % above that.
TASK_MEMORY_BASE = 640 << 20
TASK_MEMORY_PER_POINT = 6 << 10


def task_memory(n_points: int) -> int:
    """Ray memory request, in bytes, of a task running the network on ``n_points`` points
    (:data:`TASK_MEMORY_BASE` + :data:`TASK_MEMORY_PER_POINT` per point)."""
    return TASK_MEMORY_BASE + TASK_MEMORY_PER_POINT * int(n_points)


@dataclass
class PredictRun:
    """What :func:`predict_scenes` did.

    Attributes
    ----------
    results : list of TaskResult
        One per scene, in input order; a value is :func:`~logosp.evaluation.predict_scene`'s
        dict.
    meta : dict
        The ``prediction`` arrays' meta (:func:`~logosp.evaluation.prediction_meta`).
    record : dict
        The folder's ``predict.json``.
    """

    results: list
    meta: dict
    record: dict

    @property
    def computed(self) -> list:
        return [r.item for r in self.results if r.ok and r.value["status"] == "computed"]

    @property
    def skipped(self) -> list:
        return [r.item for r in self.results if r.ok and r.value["status"] == "skipped"]

    @property
    def failed(self) -> list:
        """``(scene, one-line error)`` pairs."""
        return [(r.item, r.error) for r in self.results if not r.ok]

    @property
    def n_points(self) -> int:
        return int(sum(r.value["n_points"] for r in self.results if r.ok))

    def label_counts(self, n_clusters: int) -> list:
        """Points per cluster over the scenes computed in this run."""
        total = [0] * n_clusters
        for r in self.results:
            if r.ok and r.value["status"] == "computed":
                total = [a + b for a, b in zip(total, r.value["counts"])]
        return total


def predict_scenes(names: Sequence[str], *, store_path, checkpoint, out_dir, centroids,
                   matching=None, reader=None,
                   device: str = "cpu", num_workers: int = 2, use_ray: bool = True,
                   write_ply: bool = True, to_store: bool = True, overwrite: bool = False,
                   owned: bool = False) -> PredictRun:
    """Predict ``names`` into ``out_dir``, one Ray task per scene (or in this process).

    Parameters
    ----------
    names : sequence of str
        Scenes of the store (checked by the caller).
    store_path : str or PathLike
    checkpoint : str or PathLike
        A training checkpoint (already checked by the caller with
        :func:`~logosp.evaluation.load_trained`).
    out_dir : str or PathLike
    centroids : ndarray of shape (n_clusters, n_features)
        The classifier: the checkpoint's centroids (``load_trained``) or others
        (``--centroids-from``).
    matching : Matching, optional
        Outputs hold class ids instead of cluster ids
        (:func:`~logosp.evaluation.matching.load_matching`; checked by the caller).
    reader : optional
        With ``source_points``: outputs per point of the scenes' source files.
    device : str, default="cpu"
        Resolved (:func:`~logosp.distributed.scenes.task_device`); with CUDA and Ray, the
        tasks in flight share one GPU.
    num_workers : int or "auto", default=2
        Tasks in flight (:func:`~logosp.distributed.scenes.map_scenes`).
    use_ray : bool, default=True
        False: every scene in this process.
    write_ply, to_store, overwrite, owned : bool
        As :func:`~logosp.evaluation.predict_scene`; ``overwrite`` recomputes every scene;
        ``owned``: ``out_dir`` is the caller's own
        (:func:`~logosp.evaluation.open_prediction_dir`).

    Returns
    -------
    PredictRun
    """
    digest = checkpoint_digest(checkpoint)
    meta = prediction_meta(digest, centroids)
    record = {**meta, "store": str(as_path(store_path).resolve()),
              "matching": matching_key(matching),
              "points": "source file" if reader is not None else "store"}
    every = sorted(set(SceneStore(store_path, create=False).names()) | set(names))
    out = open_prediction_dir(out_dir, every, record, overwrite=overwrite, owned=owned)
    # The centroids (a few kB) travel with the function, put in the object store once.
    fn = partial(predict_scene, store_path=str(store_path), checkpoint=str(checkpoint),
                 meta=meta, out_dir=str(out), centroids=centroids, matching=matching,
                 reader=reader, device=device, write_ply=write_ply, to_store=to_store)
    # On CUDA the tasks in flight share the GPUs: two per GPU with "auto".
    share = num_workers if isinstance(num_workers, int) else 2
    gpus = 1.0 / max(share, 1) if use_ray and str(device).startswith("cuda") else 0.0
    store = SceneStore(store_path, create=False)
    sizes = {n: int(store.info(n)["n_points"]) for n in names} if use_ray else {}
    results = map_scenes(fn, names, desc="predict", num_workers=num_workers, use_ray=use_ray,
                         num_gpus_per_task=gpus,
                         memory_per_task=lambda n: task_memory(sizes[n]))
    forget_models()
    return PredictRun(results=results, meta=meta, record=record)
