"""Project 2D features onto every scene of a store: one Ray task per scene, resumable.

Each task loads its scene (points and frames) from the store, batches the frames through
the encoder on its device, projects the maps onto the points
(:func:`logosp.features.extract.extract_scene_features`) and writes three per-scene arrays,
each atomically, with the settings that made them as meta:

- ``features``: float16 (n_points, D), the mean feature over the views (0 without a view);
- ``feature_views``: int32 (n_points,), the number of views of each point;
- ``feature_mask``: bool (n_points,), True where the point has at least one view (written
  last: its presence with matching meta marks the scene done).

A rerun skips every scene whose three arrays carry the same meta (encoder name, weights
SHA-256, input size, normalisation, projection settings), so a killed run resumes where it
stopped and a run with other weights or settings recomputes. The store must be on a file
system every Ray worker sees.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from logosp.data.store import SceneStore
from logosp.distributed.scenes import map_scenes
from logosp.exceptions import InputError
from logosp.features.extract import (
    SceneFeatures,
    check_settings,
    dataset_settings,
    encoder_settings,
    extract_scene_features,
    make_encoder,
)

__all__ = ["FEATURE_KEYS", "FeatureJobSummary", "extract_store_features", "feature_meta",
           "task_memory"]

#: The per-scene arrays written, in write order (the last one marks the scene done).
FEATURE_KEYS = ("features", "feature_views", "feature_mask")
_FORMAT = 1

log = logging.getLogger("logosp.features")

# One encoder per worker process and spec: a DINOv2 checkpoint is read once per worker,
# not once per scene.
_ENCODERS: dict = {}


@dataclass
class FeatureJobSummary:
    """What a feature run did.

    Attributes
    ----------
    computed, skipped : list of str
        Scenes projected now, and scenes already done with the same settings.
    failed : list of (str, str)
        Scene name and one-line error.
    no_frames : list of str
        Computed scenes that have no frames (all poses invalid): all their points unseen.
    n_points, n_with_view : int
        Points of the finished scenes, and those of them with at least one view.
    meta : dict
        The settings stored with the arrays.
    per_scene : dict
        ``name -> {"n_points", "n_with_view", "seconds", "status"}``.
    """

    computed: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    failed: list = field(default_factory=list)
    no_frames: list = field(default_factory=list)
    n_points: int = 0
    n_with_view: int = 0
    meta: dict = field(default_factory=dict)
    per_scene: dict = field(default_factory=dict)

    @property
    def n_without_view(self) -> int:
        return self.n_points - self.n_with_view

    def to_dict(self) -> dict:
        return {"computed": self.computed, "skipped": self.skipped,
                "failed": [list(f) for f in self.failed], "no_frames": self.no_frames,
                "n_points": self.n_points,
                "n_with_view": self.n_with_view, "n_without_view": self.n_without_view,
                "meta": self.meta, "per_scene": self.per_scene}


def feature_meta(encoder_info: dict, *, border: int, depth_ratio: float | None, mode: str,
                 frame_stride: int) -> dict:
    """The meta stored with (and compared against, on resume) a scene's feature arrays."""
    return {"format": _FORMAT, "dtype": "float16", **encoder_info,
            "projection": {"border": int(border),
                           "depth_ratio": None if depth_ratio is None else float(depth_ratio),
                           "mode": str(mode), "frame_stride": int(frame_stride)}}


def task_memory(n_points: int, batch_tokens: int = 0) -> int:
    """Ray memory request of one scene's task, in bytes.

    Measured on CPU with a ViT-S/14 checkpoint: a process of about 560 MiB once the model
    is loaded, and about 24 kB per token of a batch on top (8 ScanNet frames at 952 x 1274,
    6188 tokens each: +915 MiB; 6 nuScenes cameras at 448 x 798: +270 MiB). Per point the
    task holds float64 sums and float32/float16 copies of the 384-d feature: about 8.4 kB.

    Parameters
    ----------
    n_points : int
        The scene's points.
    batch_tokens : int, default=0
        ViT tokens of one batch of frames (0: the weight-free encoder).
    """
    return (768 << 20) + (24 << 10) * int(batch_tokens) + (9 << 10) * int(n_points)


def _encoder(spec: dict):
    key = json.dumps(spec, sort_keys=True, default=str)
    if key not in _ENCODERS:
        _ENCODERS.clear()  # one at a time: a worker never holds two ViTs
        _ENCODERS[key] = make_encoder(**spec)
    return _ENCODERS[key]


class _SceneTask:
    """Picklable per-scene work: skip if done, else extract and write the arrays."""

    def __init__(self, store_path: str, spec: dict, extract_kwargs: dict, meta: dict,
                 overwrite: bool):
        self.store_path = store_path
        self.spec = spec
        self.extract_kwargs = extract_kwargs
        self.meta = meta
        self.overwrite = overwrite

    def __call__(self, name: str) -> dict:
        store = SceneStore(self.store_path, create=False)
        if not store.has(name):
            raise InputError(f"scene {name!r} is not in the store {self.store_path}")
        t0 = time.perf_counter()
        if not self.overwrite and all(store.has_array(name, k, self.meta) for k in FEATURE_KEYS):
            views = store.load_array(name, "feature_views")
            return {"status": "skipped", "n_points": int(views.shape[0]),
                    "n_with_view": int((views > 0).sum()), "seconds": 0.0}
        scene = store.load(name, frames=True)
        encoder = _encoder(self.spec)
        if not scene.frames[::self.extract_kwargs["frame_stride"]]:
            # A scene kept without frames (all its poses invalid): every point is unseen,
            # exactly as a scene whose frames see none of it, so training and grouping
            # skip its points instead of the whole job failing here.
            log.warning("scene %r has no frames: its %d points get no feature (unseen)",
                        name, scene.n_points)
            res = SceneFeatures(features=np.zeros((scene.n_points, int(encoder.dim)), np.float32),
                                n_views=np.zeros(scene.n_points, np.int32),
                                mask=np.zeros(scene.n_points, bool), n_frames=0)
        else:
            res = extract_scene_features(scene, encoder, **self.extract_kwargs)
        feats = res.features.astype(np.float16)
        if not np.all(np.isfinite(feats)):
            raise InputError(f"scene {name!r}: features exceed the float16 range (max |x| = "
                             f"{np.abs(res.features).max():.3g}); the encoder's output is not "
                             "normalised")
        # Mask last: a run killed in between leaves the scene not done, and it is redone.
        store.write_array(name, "features", feats, meta=self.meta)
        store.write_array(name, "feature_views", res.n_views.astype(np.int32), meta=self.meta)
        store.write_array(name, "feature_mask", res.mask, meta=self.meta)
        return {"status": "computed" if res.n_frames else "no_frames",
                "n_points": int(res.mask.shape[0]),
                "n_with_view": int(res.mask.sum()), "seconds": time.perf_counter() - t0}


def extract_store_features(store, *, encoder: str = "dinov2", weights=None,
                           arch: str | None = "vits14", dataset: str | None = None,
                           input_size=None, border: int | None = None,
                           depth_ratio="dataset", mode: str = "bilinear",
                           frame_stride: int = 1, batch_size: int = 8, device=None,
                           half: bool = False, names: Sequence[str] | None = None,
                           num_workers: int = 1, use_ray: bool = True, overwrite: bool = False,
                           num_gpus_per_task: float | None = None,
                           max_retries: int = 1) -> FeatureJobSummary:
    """Extract and store features for the scenes of a store (Ray tasks, resumable).

    Parameters
    ----------
    store : SceneStore or str or PathLike
        A store written by ``logosp prepare``; must be readable by every worker.
    encoder : {"dinov2", "handcrafted"}, default="dinov2"
    weights : str or PathLike, optional
        DINOv2 checkpoint (file, Hugging Face folder, or ``"hub"``); required for DINOv2.
    arch : str or None, default="vits14"
        DINOv2 architecture; None takes it from the checkpoint.
    dataset : {"scannet", "s3dis", "nuscenes", "demo"}, optional
        Supplies ``input_size``, ``border`` and ``depth_ratio`` (:func:`~logosp.features.extract.dataset_settings`)
        where they are not given.
    input_size : tuple of int (height, width), optional
    border : int, optional
        Default: the dataset's, else 10.
    depth_ratio : float or None, default: the dataset's, else 0.25
        None disables the depth test.
    mode : {"bilinear", "nearest", "bicubic"}, default="bilinear"
        Feature lookup (authors' code: ``"bicubic"``).
    frame_stride, batch_size
        As in :func:`~logosp.features.extract.extract_scene_features`.
    device : str, optional
        Where each task runs the encoder and the projection (e.g. ``"cuda"``).
    half : bool, default=False
        DINOv2 float16 autocast on CUDA.
    names : sequence of str, optional
        Scenes to process (default: all scenes of the store).
    num_workers : int or "auto", default=1
        Scenes processed at once (Ray tasks in flight; :func:`~logosp.distributed.scenes.
        map_scenes`); each task asks for one CPU and :func:`task_memory` of its scene.
    use_ray : bool, default=True
        False runs the scenes one after another in this process.
    overwrite : bool, default=False
        Recompute scenes that are already done.
    num_gpus_per_task : float, optional
        Ray GPU request per task; default ``1 / num_workers`` when ``device`` is CUDA (0.5
        with ``"auto"``), else 0.
    max_retries : int, default=1
        Ray retries of a task whose worker died (writes are atomic, so a retry is safe).

    Returns
    -------
    FeatureJobSummary

    Raises
    ------
    InputError
        Bad settings, unknown scenes, or DINOv2 without weights (before any task starts).
    """
    store = store if isinstance(store, SceneStore) else SceneStore(store, create=False)
    ds = dataset_settings(dataset) if dataset is not None else {}
    if input_size is None:
        input_size = ds.get("input_size")
    if border is None:
        border = ds.get("border", 10)
    if isinstance(depth_ratio, str):
        if depth_ratio != "dataset":
            raise InputError(f"depth_ratio: expected a float, None or 'dataset', got "
                             f"{depth_ratio!r}")
        depth_ratio = ds.get("depth_ratio", 0.25)
    all_names = store.names()
    if names is None:
        names = all_names
    else:
        names = list(names)
        unknown = sorted(set(names) - set(all_names))
        if unknown:
            raise InputError(f"names: not in the store {store.path}: {', '.join(unknown[:10])}"
                             + (" ..." if len(unknown) > 10 else ""))
    check_settings(border, depth_ratio, mode, frame_stride, batch_size)
    spec = {"encoder": encoder, "device": None if device is None else str(device),
            "half": bool(half)}
    if encoder == "dinov2":
        spec.update(weights=None if weights is None else str(weights), arch=arch,
                    input_size=None if input_size is None else tuple(int(s) for s in input_size))
    # Built here once: validates the weights and settings before any task starts, and
    # gives the meta (weights hash) the tasks compare against.
    probe = make_encoder(**{**spec, "device": None})
    meta = feature_meta(encoder_settings(probe), border=border, depth_ratio=depth_ratio,
                        mode=mode, frame_stride=frame_stride)
    del probe
    extract_kwargs = {"border": border, "depth_ratio": depth_ratio, "mode": mode,
                      "frame_stride": frame_stride, "batch_size": batch_size}
    if num_gpus_per_task is None:
        # "auto": two tasks per GPU, as the predict stage.
        share = num_workers if isinstance(num_workers, int) else 2
        num_gpus_per_task = (1.0 / share if device is not None
                             and str(device).startswith("cuda") else 0.0)
    task = _SceneTask(str(store.path), spec, extract_kwargs, meta, overwrite)
    tokens = 0
    if encoder == "dinov2" and input_size is not None:
        tokens = batch_size * (int(input_size[0]) // 14) * (int(input_size[1]) // 14)
    points = {n: int(store.info(n)["n_points"]) for n in names} if use_ray else {}
    results = map_scenes(task, names, num_workers=num_workers, desc="features",
                         use_ray=use_ray, num_gpus_per_task=num_gpus_per_task,
                         max_retries=max_retries, progress_dir=store.path,
                         memory_per_task=lambda n: task_memory(points[n], tokens))
    if not use_ray:
        _ENCODERS.clear()  # do not keep a ViT alive in the caller's process
    summary = FeatureJobSummary(meta=meta)
    for r in results:
        if not r.ok:
            summary.failed.append((r.item, r.error))
            continue
        v = r.value
        (summary.skipped if v["status"] == "skipped" else summary.computed).append(r.item)
        if v["status"] == "no_frames":
            summary.no_frames.append(r.item)
        summary.n_points += v["n_points"]
        summary.n_with_view += v["n_with_view"]
        summary.per_scene[r.item] = v
    return summary
