"""The per-scene stages of every job, in order: prepare, features, superpoints, predict.

Each stage is a function of the job's :class:`Context` (the plan, the store, the failure
log) and the scenes still in the job; it returns the scenes that came through. What a stage
did is one :class:`Outcome` (scenes done, already done, failed with their errors), which
:meth:`Context.record` turns into the same things for every stage: one log line, the
``stages`` entry of ``metrics.json`` and the failures of ``failures.json``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from logosp.data.store import SceneStore
from logosp.evaluation import PREDICTION_KEY  # noqa: F401  (the runner reads it here)
from logosp.pipeline._failures import FailureLog
from logosp.pipeline.job import JobPlan
from logosp.utils.fs import as_path

__all__ = ["Context", "Outcome", "drop_too_small", "features", "predict", "predict_store",
           "prepare", "superpoints"]


@dataclass
class Outcome:
    """What one stage did: ``done`` and ``skipped`` (already done) counts, ``failed``
    ``(scene, one-line error)`` pairs, ``extra`` (appended to the log line) and ``info``
    (kept in the stage's ``metrics.json`` entry)."""

    done: int = 0
    skipped: int = 0
    failed: list = field(default_factory=list)
    extra: str = ""
    info: dict = field(default_factory=dict)

    @classmethod
    def of_results(cls, results, skipped: Callable = lambda v: v.get("status") == "skipped"):
        """From :class:`~logosp.distributed.scenes.TaskResult` s."""
        ok = [r for r in results if r.ok]
        n_skip = sum(1 for r in ok if skipped(r.value))
        return cls(done=len(ok) - n_skip, skipped=n_skip,
                   failed=[(r.item, r.error) for r in results if not r.ok])


@dataclass
class Context:
    """What every stage of one job shares."""

    plan: JobPlan
    store: SceneStore
    failures: FailureLog
    log: Callable
    device: str
    stages: dict = field(default_factory=dict)
    #: Initial superpoints of each scene that came through the superpoints stage.
    superpoint_counts: dict = field(default_factory=dict)

    @property
    def spec(self):
        return self.plan.spec

    @property
    def cfg(self):
        return self.plan.cfg

    @property
    def tasks(self) -> dict:
        """How per-scene stages map scenes: Ray tasks in flight, or in this process."""
        w = self.spec.workers
        return {"num_workers": 1 if w == 0 else w, "use_ray": w != 0}

    def source(self, scene: str) -> str:
        """The file a scene came from, where the reader knows it, else the scene's name."""
        if self.plan.dataset.source_points:
            try:
                return str(self.plan.reader.cloud_path(scene))
            except Exception:  # noqa: BLE001 - a scene whose file vanished: name it anyway
                return str(as_path(self.plan.reader.root) / scene)
        return f"scene {scene}"

    def record(self, stage: str, names: list, outcome: Outcome, seconds: float) -> list:
        """Log and keep the stage's summary, record its failures; returns ``names`` less the
        failed scenes."""
        for scene, error in outcome.failed:
            source = self.source(scene) if self.plan.dataset.source_points else None
            self.failures.add(scene, stage.split()[0], error, file=source)
        bad = {s for s, _ in outcome.failed}
        n = outcome.done + outcome.skipped + len(outcome.failed)
        self.stages[stage] = {"done": outcome.done, "skipped": outcome.skipped,
                              "failed": len(outcome.failed), "seconds": round(seconds, 2),
                              **outcome.info}
        self.log(f"{stage}: {n} scenes: {outcome.done} done, {outcome.skipped} already done, "
                 f"{len(outcome.failed)} failed ({seconds:.1f} s){outcome.extra}")
        return [s for s in names if s not in bad]


# ---------------------------------------------------------------------------- prepare
def prepare(ctx: Context, *, train: bool = True) -> tuple:
    """Every scene of the training (unless ``train=False``: a job that only predicts) and
    evaluation splits into the store; returns the two lists of scenes that were read."""
    from logosp.distributed.prepare import prepare_dataset

    from logosp.distributed.prepare import store_conflict

    plan, kept = ctx.plan, {}
    # A generated dataset (the demo) with other settings is generated anew, as it is cheap;
    # a published one never gets here (plan_job refuses the store).
    renew = store_conflict(plan.reader, ctx.store.path)[0] is not None
    if renew:
        for name in ctx.store.names():
            ctx.store.delete(name)
    for what, split, ids in (("train", plan.splits[0], plan.train_ids),
                             ("eval", plan.splits[1], plan.eval_ids)):
        if what == "train" and not train:
            kept["train"] = []
            continue
        if what == "eval" and split == plan.splits[0] and train:
            kept["eval"] = list(kept["train"])
            continue
        t = time.time()
        s = prepare_dataset(plan.reader, ctx.store.path, split=split, overwrite=renew,
                            **ctx.tasks)
        out = Outcome(done=s["n_written"], skipped=s["n_skipped"],
                      failed=[(f["scene"], f["error"]) for f in s["failed"]],
                      info={"n_points": s["n_points"], "n_frames": s["n_frames"]})
        kept[what] = ctx.record(f"prepare {split}", ids, out, time.time() - t)
    return kept["train"], kept["eval"]


# --------------------------------------------------------------------------- features
def features(ctx: Context, names: list) -> tuple:
    """2D features projected onto the scenes with frames; the scenes without get the one
    rule of :mod:`logosp.distributed.frameless` (no distillation target when others have
    frames; their colour and normal descriptors when none has). Returns ``(names, framed)``:
    the scenes that came through and those of them with frames."""
    from logosp.distributed.features import extract_store_features
    from logosp.distributed.frameless import store_frameless_features
    from logosp.features.extract import projection_settings

    t, store, cfg = time.time(), ctx.store, ctx.cfg
    framed = [s for s in names if ctx.plan.has_frames and int(store.info(s)["n_frames"]) > 0]
    frameless = [s for s in names if s not in framed]
    out = Outcome()
    if framed:
        enc = ctx.plan.encoder
        fs = extract_store_features(store, encoder=enc, weights=ctx.spec.weights, dataset=None,
                                    **projection_settings(cfg), device=ctx.device,
                                    names=framed, **ctx.tasks)
        out = Outcome(done=len(fs.computed), skipped=len(fs.skipped), failed=list(fs.failed),
                      extra=f"; {fs.n_with_view} of {fs.n_points} points seen by a camera",
                      info={"encoder": enc, "meta": fs.meta})
    if frameless:
        mode = "no_target" if framed else "points"
        res = store_frameless_features(store, frameless, mode=mode,
                                       voxel_size=cfg.superpoints.voxel_size,
                                       normal_radius=cfg.superpoints.normal_radius,
                                       **ctx.tasks)
        fl = Outcome.of_results(res)
        out.done, out.skipped = out.done + fl.done, out.skipped + fl.skipped
        out.failed += fl.failed
        out.extra += f"; {len(frameless)} scene(s) without frames ({mode})"
    kept = ctx.record("features", names, out, time.time() - t)
    framed = [s for s in framed if s in kept]
    ctx.stages["features"].update(with_frames=framed,
                                  without_frames=[s for s in kept if s not in framed])
    return kept, framed


# ------------------------------------------------------------------------ superpoints
def drop_too_small(ctx: Context, names: list) -> list:
    """``names`` less the scenes with fewer points than one superpoint needs, each recorded
    as a superpoints failure before any work is spent on it."""
    m, kept = ctx.cfg.superpoints.min_points, []
    for s in names:
        n = int(ctx.store.info(s)["n_points"])
        if n >= m:
            kept.append(s)
            continue
        ctx.failures.add(s, "superpoints", f"{ctx.source(s)}: {n} points, fewer than a "
                         f"superpoint needs (superpoints.min_points={m})",
                         file=ctx.source(s) if ctx.plan.dataset.source_points else None)
    return kept


def superpoints(ctx: Context, names: list) -> list:
    """Initial superpoints of ``names`` with the config's ``superpoints`` section; a scene
    where none is left (too small or sparse for the voxels) fails with the reason."""
    from logosp.distributed.superpoints import SUPERPOINTS_KEY, build_superpoints

    t, cfg = time.time(), ctx.cfg
    res = build_superpoints(ctx.store, cfg.superpoints, seed=cfg.seed, names=names, **ctx.tasks)
    out = Outcome.of_results(res, skipped=lambda v: v["skipped"])
    counts = {}
    for r in res:
        if r.ok:
            k = int(ctx.store.load_array(r.item, SUPERPOINTS_KEY).max(initial=-1)) + 1
            if k:
                counts[r.item] = k
                continue
            out.failed.append((r.item, f"{ctx.source(r.item)}: no superpoint of at least "
                                       f"{cfg.superpoints.min_points} points "
                                       "(superpoints.min_points); the scene is too small or "
                                       f"sparse for voxels of {cfg.superpoints.voxel_size} m"))
            if r.value["skipped"]:
                out.skipped -= 1
            else:
                out.done -= 1
    ctx.superpoint_counts.update(counts)
    out.info = {"n_superpoints": int(sum(counts.values()))}
    out.extra = f"; {out.info['n_superpoints']} superpoints"
    return ctx.record("superpoints", names, out, time.time() - t)


# ---------------------------------------------------------------------------- predict
def predict(ctx: Context, names: list, checkpoint: Path, *, matching=None) -> list:
    """``OUT/pred/<scene>.npy`` for ``names``, one Ray task per scene
    (:func:`logosp.distributed.predict.predict_scenes`): cluster ids, or class ids with
    ``matching``; for files of your own, one label per point of the file and a ``.ply`` of
    them. The store's ``prediction`` arrays (cluster ids) are what the evaluate stage
    reads."""
    from logosp.distributed.predict import predict_scenes
    from logosp.evaluation import load_trained

    t = time.time()
    centroids = load_trained(checkpoint)[1]
    run = predict_scenes(names, store_path=ctx.store.path, checkpoint=checkpoint,
                         out_dir=ctx.plan.out / "pred", centroids=centroids, matching=matching,
                         reader=ctx.plan.reader if ctx.plan.dataset.source_points else None,
                         device=ctx.device, write_ply=ctx.plan.dataset.source_points,
                         owned=True, **ctx.tasks)
    out = Outcome(done=len(run.computed), skipped=len(run.skipped), failed=run.failed,
                  info={"out": "pred", "n_points": run.n_points,
                        "labels": "clusters" if matching is None else "classes"})
    return ctx.record("predict", names, out, time.time() - t)


def predict_store(store: SceneStore, names: list, *, checkpoint, out, centroids,
                  matching=None, workers: int = 2, device: str = "cpu",
                  write_ply: bool = True, to_store: bool = True, overwrite: bool = False,
                  log: Callable = print):
    """``logosp predict``: the predict stage on a store of its own, outside a job.

    Scenes that fail are skipped, logged and recorded in ``OUT/failures.json`` (an empty list
    when none failed), as in every job.

    Parameters
    ----------
    store : SceneStore
    names : list of str
        Scenes of the store (checked by the caller).
    checkpoint : str or PathLike
    out : str or PathLike
        The prediction folder (``<scene>.npy``, ``<scene>.ply``, ``predict.json``,
        ``failures.json``).
    centroids : ndarray of shape (n_clusters, n_features)
    matching : Matching, optional
    workers : int or "auto", default=2
        Ray tasks in flight; 0 predicts in this process.
    device : str, default="cpu"
        Resolved where the tasks run (:func:`~logosp.distributed.scenes.task_device`).
    write_ply, to_store, overwrite : bool
    log : callable, default=print

    Returns
    -------
    run : PredictRun
    failures : FailureLog
    """
    from logosp.distributed.predict import predict_scenes

    use_ray = workers == "auto" or workers >= 1
    run = predict_scenes(names, store_path=store.path, checkpoint=checkpoint, out_dir=out,
                         centroids=centroids, matching=matching, device=device,
                         num_workers=workers if use_ray else 1, use_ray=use_ray,
                         write_ply=write_ply, to_store=to_store, overwrite=overwrite)
    failures = FailureLog(log)
    for scene, error in run.failed:
        failures.add(scene, "predict", error)
    failures.write(as_path(out) / "failures.json")
    return run, failures
