"""A dataset job end to end: prepare -> features -> superpoints -> train -> evaluate.

``jobs/<dataset>.py`` call :func:`run_dataset_job` through :mod:`jobs._dataset_cli`; adding a
dataset is a reader in :mod:`logosp.data.readers`, presets in :mod:`logosp.config` and an
entry in :data:`DEFAULT_SPLITS`. The job is meant for ``ray job submit``: per-scene stages run
as Ray tasks, training on a Ray Train worker group.

What a user can rely on:

- **Everything is checked before any work** (:func:`plan_dataset_job`): dataset layout,
  reader options, splits (non-empty), preset and overrides, the DINOv2 checkpoint (loaded
  once). ``check=True`` prints that plan and stops.
- **One failure policy for every per-scene stage**: a scene that fails to read, project or
  segment is skipped, logged and recorded in ``OUT/failures.json`` (a list of
  ``{"scene", "stage", "file", "error"}``); the job goes on with the others and
  :attr:`JobResult.exit_code` is 1 at the end when more than ``max_failed`` scenes failed.
- **Reruns reuse what is done**: the store, the features and the superpoints of ``OUT/store``
  are keyed by their settings (a changed training setting reuses all of them); each training
  configuration trains in its own ``OUT/runs/<config-hash>/`` (a rerun of the same one
  resumes or, when finished, only re-evaluates); ``OUT/metrics.json`` is the latest run's
  result and names its run folder.
- **Readable logs**: one line per stage with scenes done / skipped / failed and seconds;
  progress bars only on a terminal.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

from logosp.config import apply_overrides, config_to_dict, get_preset
from logosp.data.store import SceneStore
from logosp.exceptions import ConfigError, InputError, LogospError
from logosp.pipeline._failures import FailureLog
from logosp.pipeline.train import GROUPERS, with_grouping
from logosp.utils.atomic import atomic_write_text
from logosp.utils.threads import limit_torch_threads

__all__ = ["run_dataset_job", "plan_dataset_job", "JobPlan", "JobResult", "DEFAULT_SPLITS",
           "GROUPERS"]

#: (train split, evaluation split) of each dataset's reader.
DEFAULT_SPLITS = {"scannet": ("train", "val"), "s3dis": ("train", "val"),
                  "nuscenes": ("train", "val"), "semantickitti": ("train", "val")}

NO_IMAGES_NOTE = ("no camera images in the dataset: no 2D features were projected and the "
                  "network trains without distillation (round 0's pseudo-labels group the "
                  "superpoints on the randomly initialised network's features)")


@dataclass
class JobPlan:
    """What a dataset job will do, every input already checked (see :func:`plan_dataset_job`).

    Attributes
    ----------
    train_ids, eval_ids : list of str
        Scenes of the training and evaluation splits found under ``root``.
    has_frames : bool
        The training scenes come with camera frames: features are projected and the network
        is distilled. False: no features and no distillation (:data:`NO_IMAGES_NOTE`).
    """

    dataset: str
    root: str
    out: Path
    cfg: object
    reader: object
    splits: tuple
    train_ids: list
    eval_ids: list
    weights: Optional[str]
    has_frames: bool
    grouper: str
    device: Optional[str]
    workers: int
    train_workers: int
    use_gpu: bool
    max_failed: int
    n_views: int = 10
    grouper_workers: int = 2
    notes: list = field(default_factory=list)

    def describe(self) -> list:
        """The plan as lines a person reads (what ``--check`` prints)."""
        r = self.reader
        cfg = self.cfg
        opts = ", ".join(f"{k}={v}" for k, v in r.options().items())
        lines = [
            f"dataset   {self.dataset} ({r.format} layout) at {self.root}",
            f"reader    {opts or '(defaults)'}",
            f"splits    train={self.splits[0]} ({len(self.train_ids)} scenes), "
            f"eval={self.splits[1]} ({len(self.eval_ids)} scenes)",
            f"preset    {cfg.preset}; distill.epochs={cfg.distill.epochs}, "
            f"segment.epochs={cfg.segment.epochs}, growing.rounds={cfg.growing.rounds}, "
            f"growing.epochs_per_round={cfg.growing.epochs_per_round}, grouper={self.grouper}",
            f"features  " + (f"DINOv2 ViT-S/14 from {self.weights}, input "
                             f"{tuple(cfg.projection.input_size)}, device {self.device or 'cpu'}"
                             if self.has_frames else "none (no camera images)"),
            f"workers   {self.workers} per-scene task(s) in flight, "
            f"{self.train_workers} Ray Train worker(s){' on GPUs' if self.use_gpu else ''}"
            + (f", grouping on {self.grouper_workers} Ray worker(s)"
               if self.grouper == "distributed" else ""),
            f"output    {self.out} (store/, runs/<config-hash>/, metrics.json, failures.json)",
            f"failures  scenes that fail are skipped; exit 1 when more than {self.max_failed} fail",
        ]
        lines += [f"note      {n}" for n in self.notes]
        return lines


@dataclass
class JobResult:
    """A finished job: ``metrics`` (what ``metrics.json`` holds), ``failures`` (records)
    and ``exit_code`` (0, or 1 when more scenes failed than allowed)."""

    metrics: dict
    failures: list
    exit_code: int


def _frames_present(reader, ids: Sequence[str]) -> bool:
    if reader.options().get("load_frames") is False:
        return False
    has = getattr(reader, "has_frames", None)
    return True if has is None else bool(has(ids))


def plan_dataset_job(dataset: str, root, out, *, preset: Optional[str] = None,
                     overrides: Sequence[str] = (), fmt: Optional[str] = None, weights=None,
                     device: Optional[str] = None, workers: int = 2, train_workers: int = 1,
                     use_gpu: bool = False, grouper: str = "sparse",
                     splits: Optional[tuple] = None, reader_options: Optional[dict] = None,
                     max_failed: int = 0, n_views: int = 10,
                     grouper_workers: int = 2) -> JobPlan:
    """Check every input of a dataset job and return its plan; does no work.

    Raises
    ------
    ConfigError, InputError
        One line naming the argument or file and the fix: unknown dataset, preset of
        another dataset, bad override, unknown reader option, a root without the layout,
        an empty split, a missing or unreadable checkpoint.
    """
    from logosp.data.readers import get_reader

    if dataset not in DEFAULT_SPLITS:
        raise ConfigError(f"dataset: expected one of {sorted(DEFAULT_SPLITS)}, got {dataset!r}")
    if grouper not in GROUPERS:
        raise ConfigError(f"grouper: expected one of {GROUPERS}, got {grouper!r}")
    for name, v, lo in (("workers", workers, 0), ("train_workers", train_workers, 0),
                        ("max_failed", max_failed, 0), ("grouper_workers", grouper_workers, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(f"{name}: expected an int >= {lo}, got {v!r}")
    cfg = apply_overrides(get_preset(preset or f"{dataset}-paper"), overrides)
    if cfg.dataset != dataset:
        raise ConfigError(f"preset: {cfg.preset!r} is for {cfg.dataset!r}, not {dataset!r}; "
                          f"use a {dataset}-* preset")
    reader = get_reader(dataset, root, fmt, **(reader_options or {}))
    train_split, eval_split = splits or DEFAULT_SPLITS[dataset]
    ids = {}
    for what, split in (("train", train_split), ("eval", eval_split)):
        ids[what] = list(reader.scene_ids(split))
        if not ids[what]:
            raise InputError(f"{reader.root}: the {what} split {split!r} has no {dataset} scenes "
                             f"in the {reader.format} layout; choose another with "
                             f"--{what}-split")
    has_frames = _frames_present(reader, ids["train"])
    notes = []
    if has_frames:
        if weights is None:
            raise ConfigError("weights: a DINOv2 ViT-S/14 checkpoint is required (e.g. "
                              "--weights dinov2_vits14_pretrain.pth); nothing is downloaded")
        from logosp.features.extract import make_encoder

        # Loads the checkpoint once: a mistyped or corrupt file fails here, before any work.
        make_encoder(encoder="dinov2", weights=str(weights), arch="vits14",
                     input_size=tuple(cfg.projection.input_size))
    else:
        notes.append(NO_IMAGES_NOTE)
        if weights is not None:
            notes.append(f"--weights {weights} is not used (no images to encode)")
    if use_gpu and train_workers < 1:
        raise ConfigError("gpu: Ray Train GPU workers need --train-workers >= 1")
    return JobPlan(dataset=dataset, root=str(root), out=Path(out), cfg=cfg, reader=reader,
                   splits=(train_split, eval_split), train_ids=ids["train"],
                   eval_ids=ids["eval"], weights=None if weights is None else str(weights),
                   has_frames=has_frames, grouper=grouper, device=device, workers=workers,
                   train_workers=train_workers, use_gpu=use_gpu, max_failed=max_failed,
                   n_views=n_views, grouper_workers=grouper_workers, notes=notes)


class _Stages:
    """Per-stage summaries: scenes done / skipped / failed and seconds, one log line each."""

    def __init__(self, log):
        self.log = log
        self.table = {}

    def record(self, stage: str, *, done: int, skipped: int, failed: int, seconds: float,
               extra: str = "") -> None:
        self.table[stage] = {"done": done, "skipped": skipped, "failed": failed,
                             "seconds": round(seconds, 2)}
        self.log(f"{stage}: {done + skipped + failed} scenes: {done} done, {skipped} already "
                 f"done, {failed} failed ({seconds:.1f} s){extra}")


def _prepare(plan: JobPlan, store_path: Path, failures: FailureLog, stages: _Stages) -> dict:
    from logosp.distributed.prepare import prepare_dataset

    kept = {}
    for what, split, ids in (("train", plan.splits[0], plan.train_ids),
                             ("eval", plan.splits[1], plan.eval_ids)):
        if what == "eval" and split == plan.splits[0]:
            kept[what] = kept["train"]
            continue
        t = time.time()
        s = prepare_dataset(plan.reader, store_path, split=split,
                            num_workers=max(plan.workers, 1), use_ray=plan.workers >= 1)
        for f in s["failed"]:
            failures.add(f["scene"], "prepare", f["error"])
        bad = {f["scene"] for f in s["failed"]}
        kept[what] = [n for n in ids if n not in bad]
        stages.record(f"prepare {split}", done=s["n_written"], skipped=s["n_skipped"],
                      failed=s["n_failed"], seconds=time.time() - t)
    return kept


def _features(plan: JobPlan, store: SceneStore, names: list, failures: FailureLog,
              stages: _Stages) -> list:
    from logosp.distributed.features import extract_store_features
    from logosp.features.extract import projection_settings

    t = time.time()
    s = extract_store_features(store, encoder="dinov2", weights=plan.weights, dataset=None,
                               **projection_settings(plan.cfg), device=plan.device, names=names,
                               num_workers=max(plan.workers, 1), use_ray=plan.workers >= 1)
    for name, err in s.failed:
        failures.add(name, "features", err)
    bad = {n for n, _ in s.failed}
    stages.record("features", done=len(s.computed), skipped=len(s.skipped),
                  failed=len(s.failed), seconds=time.time() - t,
                  extra=f"; {s.n_with_view} of {s.n_points} points seen by a camera")
    return [n for n in names if n not in bad]


def _superpoints(plan: JobPlan, store: SceneStore, names: list, failures: FailureLog,
                 stages: _Stages) -> list:
    from logosp.distributed.superpoints import build_superpoints

    cfg = plan.cfg
    sp = cfg.superpoints.params()
    method, voxel, min_pts = sp.pop("method"), sp.pop("voxel_size"), sp.pop("min_points")
    t = time.time()
    results = build_superpoints(store, method=method, voxel_size=voxel, params=sp,
                                min_points=min_pts, seed=cfg.seed, names=names,
                                num_workers=max(plan.workers, 1), use_ray=plan.workers >= 1)
    ok = set(failures.add_results("superpoints", results))
    skipped = sum(1 for r in results if r.ok and r.value["skipped"])
    stages.record("superpoints", done=len(ok) - skipped, skipped=skipped,
                  failed=len(results) - len(ok), seconds=time.time() - t)
    return [n for n in names if n in ok]


def _train_spec(plan: JobPlan, store: SceneStore, names: list):
    from logosp.training.spec import TrainSpec, check_spec, training_hash

    spec = TrainSpec(cfg=plan.cfg, store=str(store.path), names=tuple(names), run_dir="",
                     grouper=plan.grouper, distill=plan.has_frames,
                     init_features="projected" if plan.has_frames else "network")
    run_dir = plan.out / "runs" / training_hash(spec)
    spec = with_grouping(dataclasses.replace(spec, run_dir=str(run_dir)),
                         grouper_workers=plan.grouper_workers)
    check_spec(spec)
    return spec


def run_dataset_job(dataset: str, root, out, *, preset: Optional[str] = None,
                    overrides: Sequence[str] = (), fmt: Optional[str] = None,
                    weights=None, device: Optional[str] = None, workers: int = 2,
                    train_workers: int = 1, use_gpu: bool = False, grouper: str = "sparse",
                    splits: Optional[tuple] = None, reader_options: Optional[dict] = None,
                    max_failed: int = 0, check: bool = False, n_views: int = 10,
                    grouper_workers: int = 2, log: Callable = print) -> JobResult | JobPlan:
    """Run the whole method on a dataset in its published layout.

    Parameters
    ----------
    dataset : {"scannet", "s3dis", "nuscenes", "semantickitti"}
    root : str or PathLike
        The dataset folder (see :mod:`logosp.data.readers`).
    out : str or PathLike
        ``store/`` (scenes, features, superpoints), ``runs/<config-hash>/`` (checkpoints,
        pseudo-labels, ``metrics.json``, ``config.yaml`` of one training configuration),
        ``metrics.json`` (the latest run's, with ``"run"`` naming its folder),
        ``failures.json``.
    preset : str, optional
        Default ``<dataset>-paper``; ``overrides`` are ``section.field=value`` strings.
    fmt : str, optional
        Reader format (detected when omitted).
    weights : str or PathLike
        DINOv2 ViT-S/14 checkpoint; required when the dataset has camera images.
    device : str, optional
        Feature extraction device (e.g. ``"cuda"``).
    workers : int, default=2
        Per-scene Ray tasks in flight (0: every stage in this process, no Ray).
    train_workers : int, default=1
        Ray Train workers (0 trains in this process).
    use_gpu : bool, default=False
        Ray Train workers on GPUs (nccl).
    grouper : {"sparse", "dense", "kmeans", "distributed"}, default="sparse"
        Grouping of the segmentation rounds (:data:`GROUPERS`): ``distributed`` is the
        sparse path on Ray workers (:class:`~logosp.distributed.DistributedGFTGrouper`),
        each scene's pooled superpoint features put in Ray's object store as they are
        computed; it needs Ray even with ``workers=0`` and ``train_workers=0`` (a local
        instance is started when none is running).
    splits : (str, str), optional
        Reader split names for training and evaluation (default :data:`DEFAULT_SPLITS`).
    reader_options : dict, optional
        Keyword options of the reader (e.g. ``{"version": "v1.0-mini"}``).
    max_failed : int, default=0
        Failed scenes tolerated before the exit code says the job failed.
    check : bool, default=False
        Validate and log the plan only; returns the :class:`JobPlan`.
    n_views : int, default=10
        Write ``OUT/views/<scene>.html`` (:mod:`logosp.viewer` pages) for the first
        ``n_views`` evaluated scenes; 0 writes none.
    grouper_workers : int, default=2
        Ray actors of the ``distributed`` grouper (ignored by the other groupers).
    log : callable, default=print

    Returns
    -------
    JobResult, or JobPlan when ``check``
    """
    t0 = time.time()
    plan = plan_dataset_job(dataset, root, out, preset=preset, overrides=overrides, fmt=fmt,
                            weights=weights, device=device, workers=workers,
                            train_workers=train_workers, use_gpu=use_gpu, grouper=grouper,
                            splits=splits, reader_options=reader_options,
                            max_failed=max_failed, n_views=n_views,
                            grouper_workers=grouper_workers)
    for line in plan.describe():
        log(line)
    if check:
        log("check: all inputs are valid; nothing was run (drop --check to run the job)")
        return plan
    limit_torch_threads()
    out = plan.out
    out.mkdir(parents=True, exist_ok=True)
    failures = FailureLog(log)
    stages = _Stages(log)
    store_path = out / "store"
    kept = _prepare(plan, store_path, failures, stages)
    store = SceneStore(store_path)
    train = kept["train"]
    if plan.has_frames and train:
        train = _features(plan, store, train, failures, stages)
    if train:
        train = _superpoints(plan, store, train, failures, stages)
    for what, left, n in (("train", train, len(plan.train_ids)),
                          ("eval", kept["eval"], len(plan.eval_ids))):
        if not left:
            failures.write(out / "failures.json")
            split = plan.splits[0 if what == "train" else 1]
            raise LogospError(f"{what} split {split!r}: all {n} scenes failed; see "
                              f"{out / 'failures.json'}")
    result = _train_and_evaluate(plan, store, train, kept["eval"], stages, log)
    result["seconds"] = round(time.time() - t0, 2)
    result["n_failed"] = len(failures)
    failures.write(out / "failures.json")
    run_dir = Path(result["run_dir"])
    text = json.dumps(result, indent=2)
    atomic_write_text(run_dir / "metrics.json", text)
    atomic_write_text(out / "metrics.json", text)
    exit_code = 0
    if len(failures) > plan.max_failed:
        log(f"job: {len(failures)} scene(s) failed (allowed: {plan.max_failed}; see "
            f"{out / 'failures.json'}); exiting with status 1")
        exit_code = 1
    elif failures:
        log(f"job: {len(failures)} scene(s) failed, within --max-failed {plan.max_failed}")
    return JobResult(metrics=result, failures=list(failures.records), exit_code=exit_code)


def _train_and_evaluate(plan: JobPlan, store: SceneStore, train: list, evals: list,
                        stages: _Stages, log) -> dict:
    import yaml

    from logosp.evaluation import evaluate_store, format_metrics_table, load_trained
    from logosp.pipeline.train import fit

    cfg = plan.cfg
    spec = _train_spec(plan, store, train)
    run_dir = Path(spec.run_dir)
    rel = run_dir.relative_to(plan.out).as_posix()
    log(f"train: {len(train)} scenes, run folder {rel}")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml", yaml.safe_dump(config_to_dict(cfg),
                                                              sort_keys=False))
    t = time.time()
    summary = fit(spec, num_workers=plan.train_workers, resume=True, use_gpu=plan.use_gpu,
                  log=log, log_epochs=True)
    stages.table["train"] = {"scenes": len(train), "seconds": round(time.time() - t, 2),
                             "phases_s": summary["seconds"]}
    log(f"train: done ({time.time() - t:.1f} s)")
    model, cent, _, class_names = load_trained(run_dir / "checkpoint.pt")
    t = time.time()
    metrics = evaluate_store(model, cent, store, evals, cfg=cfg, class_names=class_names)
    stages.record("evaluate", done=metrics.get("n_scenes", len(evals)),
                  skipped=metrics.get("n_skipped", 0), failed=0, seconds=time.time() - t,
                  extra=(f"; mIoU {100 * metrics['mIoU']:.1f}" if metrics.get("mIoU")
                         is not None else ""))
    log(format_metrics_table({f"logosp ({plan.splits[1]})": metrics}, class_names or ()))
    if plan.n_views > 0:
        from logosp.viewer.sources import write_run_pages

        # Interactive pages of the first evaluated scenes (logosp.viewer): OUT/views/<scene>.html.
        t = time.time()
        pages = {n: plan.out / "views" / f"{n}.html" for n in evals[:plan.n_views]}
        write_run_pages(store, pages, train_names=train, cfg=cfg, model=model, centroids=cent,
                        grouper=plan.grouper)
        stages.table["views"] = {"pages": len(pages), "seconds": round(time.time() - t, 2)}
        log(f"views: {len(pages)} page(s) in {plan.out / 'views'} ({time.time() - t:.1f} s)")
    notes = list(plan.notes)
    return {"dataset": plan.dataset, "format": plan.reader.format, "preset": cfg.preset,
            "run": rel, "run_dir": str(run_dir), "grouper": plan.grouper,
            "encoder": "dinov2" if plan.has_frames else None,
            "distillation": plan.has_frames, "notes": notes,
            "split": {"train": plan.splits[0], "eval": plan.splits[1]},
            "n_train_scenes": len(train), "n_eval_scenes": len(evals),
            **{k: metrics.get(k) for k in ("OA", "mAcc", "mIoU", "per_class_iou")},
            "pseudo_labels": (summary["pseudo_labels"][-1].get("metrics")
                              if summary["pseudo_labels"] else None),
            "stages": stages.table}
