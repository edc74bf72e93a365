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
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from logosp.data.store import SceneStore
from logosp.pipeline._failures import FailureLog
from logosp.pipeline.job import JobPlan

__all__ = ["Context", "Outcome", "drop_too_small", "features", "predict", "predict_scene",
           "prepare", "superpoints"]

PREDICTION_KEY = "prediction"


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
        return {"num_workers": max(self.spec.workers, 1), "use_ray": self.spec.workers >= 1}

    def source(self, scene: str) -> str:
        """The file a scene came from, where the reader knows it, else the scene's name."""
        if self.plan.dataset.source_points:
            try:
                return str(self.plan.reader.cloud_path(scene))
            except Exception:  # noqa: BLE001 - a scene whose file vanished: name it anyway
                return str(Path(self.plan.reader.root) / scene)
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
def prepare(ctx: Context) -> tuple:
    """Every scene of the training and evaluation splits into the store; returns the two
    lists of scenes that were read."""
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
        if what == "eval" and split == plan.splits[0]:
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
_MODELS: dict = {}


def _model(checkpoint: str, device):
    from logosp.evaluation import load_trained

    if checkpoint not in _MODELS:  # one load per task process, not per scene
        _MODELS.clear()
        _MODELS[checkpoint] = load_trained(checkpoint, device=device)
    return _MODELS[checkpoint]


def _write_file_points(scene: str, reader, labels: np.ndarray, npy: Path, ply: Path,
                       n_stored: int) -> int:
    """``labels`` of the stored points spread to every point of the scene's file (-1 for
    points the reader dropped); returns the file's point count."""
    from logosp.data.clouds import write_labelled_ply
    from logosp.exceptions import InputError

    cloud, rgb, kept = reader.source_points(scene)
    if int(kept.sum()) != n_stored:
        raise InputError(f"{cloud.path}: the cloud has {int(kept.sum())} points now, the stored "
                         f"scene {n_stored}; the file changed since it was prepared (rerun "
                         "into a new --out)")
    full = np.full(cloud.n_points, -1, np.int64)
    full[kept] = labels
    _save_npy(npy, full)
    write_labelled_ply(ply, cloud.xyz, rgb, full)
    return int(cloud.n_points)


def _save_npy(path: Path, array: np.ndarray) -> None:
    from logosp.utils.atomic import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, array)


def predict_scene(scene: str, *, store_path: str, reader, checkpoint: str, digest: str,
                  out_dir: str, device="cpu", source_points: bool = False) -> dict:
    """Predict one scene and write ``OUT_DIR/<scene>.npy`` (int64, one cluster id per stored
    point; with ``source_points``, per point of the scene's file in file order, -1 for points
    the reader dropped, and ``<scene>.ply`` with every file point, its colour and ``label``).

    The store array ``prediction`` (with the checkpoint's digest as meta), written last,
    marks the scene done; a rerun with the same checkpoint skips it.

    Returns
    -------
    dict
        ``status`` ("computed" or "skipped"), ``n_points`` (written labels).
    """
    from logosp.evaluation import predict_labels

    store = SceneStore(store_path, create=False)
    out = Path(out_dir)
    npy, meta = out / f"{scene}.npy", {"checkpoint": digest}
    ply = out / f"{scene}.ply"
    if (store.has_array(scene, PREDICTION_KEY, meta) and npy.is_file()
            and (ply.is_file() or not source_points)):
        return {"status": "skipped", "n_points": int(np.load(npy, mmap_mode="r").shape[0])}
    model, centroids, cfg, _ = _model(checkpoint, device)
    s = store.load(scene, frames=False)
    labels = predict_labels(model, s.xyz, s.rgb, centroids, voxel_size=cfg.network.voxel_size,
                            input_mode=cfg.network.input)
    out.mkdir(parents=True, exist_ok=True)
    if source_points:
        n = _write_file_points(scene, reader, labels, npy, ply, s.n_points)
    else:
        _save_npy(npy, labels)
        n = int(labels.shape[0])
    store.write_array(scene, PREDICTION_KEY, labels, meta=meta)
    return {"status": "computed", "n_points": n}


def predict(ctx: Context, names: list, checkpoint: Path) -> list:
    """``OUT/pred/<scene>.npy`` (and ``.ply`` for files of your own) for ``names``."""
    from logosp.distributed.scenes import map_scenes
    from logosp.evaluation import checkpoint_digest

    t = time.time()
    fn = partial(predict_scene, store_path=str(ctx.store.path), reader=ctx.plan.reader,
                 checkpoint=str(checkpoint), digest=checkpoint_digest(checkpoint),
                 out_dir=str(ctx.plan.out / "pred"), device=ctx.device,
                 source_points=ctx.plan.dataset.source_points)
    gpus = (1.0 / ctx.tasks["num_workers"] if ctx.spec.workers >= 1
            and str(ctx.device).startswith("cuda") else 0.0)
    res = map_scenes(fn, names, desc="predict", num_gpus_per_task=gpus, **ctx.tasks)
    _MODELS.clear()
    out = Outcome.of_results(res)
    out.info = {"out": "pred", "n_points": int(sum(r.value["n_points"] for r in res if r.ok))}
    return ctx.record("predict", names, out, time.time() - t)
