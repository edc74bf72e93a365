"""A dataset job end to end: prepare -> features -> superpoints -> train -> evaluate.

``jobs/scannet.py``, ``jobs/s3dis.py`` and ``jobs/nuscenes.py`` call :func:`run_dataset_job`
with their dataset's defaults. Every stage skips what is already on disk with the same
settings (store shards, feature and superpoint arrays, checkpoints, pseudo-labels), so the
same command resumes a killed job; the job is meant for ``ray job submit`` and runs the
per-scene stages as Ray tasks and training on a Ray Train worker group.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional, Sequence

from logosp.config import apply_overrides, config_to_dict, get_preset
from logosp.data.store import SceneStore
from logosp.exceptions import ConfigError
from logosp.pipeline._failures import raise_on_failures
from logosp.utils.atomic import atomic_write_text
from logosp.utils.threads import limit_torch_threads

__all__ = ["run_dataset_job", "DEFAULT_SPLITS"]

#: (train split, evaluation split) of each dataset's reader.
DEFAULT_SPLITS = {"scannet": ("train", "val"), "s3dis": ("train", "val"),
                  "nuscenes": ("train", "val")}


def run_dataset_job(dataset: str, root, out, *, preset: Optional[str] = None,
                    overrides: Sequence[str] = (), fmt: Optional[str] = None,
                    weights=None, device: Optional[str] = None, workers: int = 2,
                    train_workers: int = 1, use_gpu: bool = False, grouper: str = "sparse",
                    splits: Optional[tuple] = None, reader_options: Optional[dict] = None,
                    resume: bool = True, log=print) -> dict:
    """Run the whole method on a dataset in its published layout.

    Parameters
    ----------
    dataset : {"scannet", "s3dis", "nuscenes"}
    root : str or PathLike
        The dataset folder (see :mod:`logosp.data.readers`).
    out : str or PathLike
        ``store/`` (scenes, features, superpoints), ``train/`` (checkpoints), ``metrics.json``,
        ``config.yaml``.
    preset : str, optional
        Default ``<dataset>-paper``; ``overrides`` are ``section.field=value`` strings.
    fmt : str, optional
        Reader format (detected when omitted).
    weights : str or PathLike
        DINOv2 ViT-S/14 checkpoint (required: real datasets need real features).
    device : str, optional
        Feature extraction device (e.g. ``"cuda"``).
    workers : int, default=2
        Per-scene Ray tasks in flight.
    train_workers : int, default=1
        Ray Train workers (0 trains in this process).
    grouper : {"sparse", "dense", "kmeans"}
    splits : (str, str), optional
        Reader split names for training and evaluation (default :data:`DEFAULT_SPLITS`).
    resume : bool, default=True
        Continue an interrupted training run in ``out/train``.
    """
    from logosp.data.readers import get_reader
    from logosp.distributed.features import extract_store_features
    from logosp.distributed.prepare import prepare_dataset
    from logosp.distributed.superpoints import build_superpoints
    from logosp.evaluation import evaluate_store, format_metrics_table, load_trained
    from logosp.features.extract import projection_settings
    from logosp.pipeline.train import fit
    from logosp.training.spec import TrainSpec, check_spec

    t0 = time.time()
    limit_torch_threads()
    if dataset not in DEFAULT_SPLITS:
        raise ConfigError(f"dataset: expected one of {sorted(DEFAULT_SPLITS)}, got {dataset!r}")
    cfg = apply_overrides(get_preset(preset or f"{dataset}-paper"), overrides)
    if cfg.dataset != dataset:
        raise ConfigError(f"preset {cfg.preset!r} is for {cfg.dataset!r}, not {dataset!r}")
    if weights is None:
        raise ConfigError("weights: a DINOv2 checkpoint is required (e.g. "
                          "dinov2_vits14_pretrain.pth); nothing is downloaded")
    train_split, eval_split = splits or DEFAULT_SPLITS[dataset]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reader = get_reader(dataset, root, fmt, **(reader_options or {}))
    store_path = out / "store"
    timings, stages = {}, {}

    def timed(key, fn, *a, **k):
        t = time.time()
        r = fn(*a, **k)
        timings[key] = round(time.time() - t, 2)
        return r

    names = {}
    for split in (train_split, eval_split):
        summary = timed(f"prepare_{split}", prepare_dataset, reader, store_path, split=split,
                        num_workers=workers, use_ray=workers >= 1)
        if summary["n_failed"]:
            log(f"prepare {split}: {summary['n_failed']} scene(s) failed, e.g. "
                f"{summary['failed'][0]}")
        names[split] = sorted(set(reader.scene_ids(split)) & set(SceneStore(store_path).names()))
        stages[f"prepare_{split}"] = {k: summary[k] for k in ("n_scenes", "n_written",
                                                               "n_skipped", "n_failed")}
    store = SceneStore(store_path)
    fsum = timed("features", extract_store_features, store, encoder="dinov2", weights=weights,
                 dataset=dataset, **projection_settings(cfg), device=device,
                 names=names[train_split],
                 num_workers=workers, use_ray=workers >= 1)
    raise_on_failures("features", fsum.failed)
    sp = cfg.superpoints.params()
    method, voxel, min_pts = sp.pop("method"), sp.pop("voxel_size"), sp.pop("min_points")
    results = timed("superpoints", build_superpoints, store, method=method, voxel_size=voxel,
                    params=sp, min_points=min_pts, seed=cfg.seed, names=names[train_split],
                    num_workers=workers, use_ray=workers >= 1)
    raise_on_failures("superpoints", [(r.item, r.error) for r in results if not r.ok])
    spec = TrainSpec(cfg=cfg, store=str(store.path), names=tuple(names[train_split]),
                     run_dir=str(out / "train"), grouper=grouper)
    check_spec(spec)
    summary = timed("training", fit, spec, num_workers=train_workers, resume=resume,
                    use_gpu=use_gpu, log=log)
    model, cent, _, class_names = load_trained(out / "train" / "checkpoint.pt")
    metrics = timed("evaluate", evaluate_store, model, cent, store, names[eval_split], cfg=cfg,
                    class_names=class_names)
    result = {"dataset": dataset, "preset": cfg.preset, "grouper": grouper,
              "encoder": "dinov2", "split": {"train": train_split, "eval": eval_split},
              **{k: metrics[k] for k in ("OA", "mAcc", "mIoU", "per_class_iou")},
              "pseudo_labels": summary["pseudo_labels"][-1].get("metrics"),
              "stages": stages, "timings_s": timings, "seconds": round(time.time() - t0, 2)}
    import yaml

    atomic_write_text(out / "config.yaml", yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    atomic_write_text(out / "metrics.json", json.dumps(result, indent=2))
    log(format_metrics_table({f"logosp ({eval_split})": metrics}, class_names or ()))
    return result
