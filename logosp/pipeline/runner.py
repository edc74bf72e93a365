"""The job runner: every job (the demo, the dataset jobs, your own scans) is one sequence of
stages over a scene store.

prepare -> features -> superpoints -> [baselines] -> train -> predict -> evaluate ->
submission -> views

What a user can rely on, whatever the dataset:

- **Everything is checked before any work** (:func:`~logosp.pipeline.job.plan_job`);
  ``check=True`` prints the plan and stops, writing nothing.
- **One failure policy**: a scene that fails a stage is skipped, logged and recorded in
  ``OUT/failures.json`` (``{"scene", "stage", "file", "error"}``); the others go on, and
  :attr:`JobResult.exit_code` is 1 when more than ``max_failed`` scenes failed.
- **One rule for scenes without camera frames** (:mod:`logosp.distributed.frameless`): when
  other training scenes have frames they are distilled and these get no target; when none
  has, the network trains without distillation from the points' colour and normal
  descriptors.
- **Reruns reuse what is done**: the store's scenes, features, superpoints and predictions
  are keyed by their settings; each training configuration trains in its own
  ``OUT/runs/<config-hash>/`` (a rerun resumes it or, when finished, only evaluates again).
- **One log line per stage** (``stage: N scenes: d done, s already done, f failed (t s)``)
  and per epoch; progress bars only on a terminal.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from functools import partial
from typing import Callable

from logosp.config import config_to_dict
from logosp.data.store import SceneStore
from logosp.distributed.scenes import task_device
from logosp.exceptions import ConfigError, LogospError
from logosp.pipeline import stages
from logosp.pipeline._failures import FailureLog
from logosp.pipeline.baselines import NO_TRAIN_NAMES, baselines, showcase
from logosp.pipeline.job import JobPlan, JobSpec, plan_job
from logosp.pipeline.submission import submission
from logosp.utils.atomic import atomic_write_text
from logosp.utils.fs import as_path
from logosp.utils.threads import limit_torch_threads

__all__ = ["JobResult", "run_job"]

_METRIC_KEYS = ("OA", "mAcc", "mIoU", "per_class_iou", "per_class_acc")


@dataclass
class JobResult:
    """A finished job: ``metrics`` (what ``metrics.json`` holds), ``failures`` (records of
    ``failures.json``) and ``exit_code`` (0, or 1 when more scenes failed than allowed)."""

    metrics: dict
    failures: list
    exit_code: int


def _check_left(ctx, train: list, evals: list) -> None:
    """Stop (naming ``failures.json``) when a split lost every scene, or when the
    superpoints left cannot make the classes."""
    out = ctx.plan.out
    for what, left, n, split in (("train", train, len(ctx.plan.train_ids), ctx.plan.splits[0]),
                                 ("eval", evals, len(ctx.plan.eval_ids), ctx.plan.splits[1])):
        if not left:
            ctx.failures.write(out / "failures.json")
            raise LogospError(f"{what} split {split!r}: all {n} scenes failed; see "
                              f"{out / 'failures.json'}")
    cfg, counts = ctx.cfg, ctx.superpoint_counts
    C = cfg.grouper.n_classes
    # Every round groups all superpoints of the split into the classes: too few is a
    # setting problem, better said now than after distillation.
    fewest = (sum(min(counts[s], cfg.growing.m_last) for s in train) if cfg.growing.grow
              else sum(counts[s] for s in train))
    if fewest < C:
        ctx.failures.write(out / "failures.json")
        raise ConfigError(f"grouper.n_classes={C}: the {len(train)} training scene(s) give only "
                          f"{fewest} superpoints at growing.m_last={cfg.growing.m_last} per "
                          "scene, fewer than the classes; lower the classes or raise "
                          "growing.m_last")


def _train(ctx, names: list, framed: list):
    """Train (or resume) the run of this configuration; returns ``(summary, run_dir)``."""
    import yaml

    from logosp.pipeline.train import fit, with_grouping
    from logosp.training.spec import TrainSpec, check_spec, training_hash

    s = ctx.spec
    spec = TrainSpec(cfg=ctx.cfg, store=str(ctx.store.path), names=tuple(names), run_dir="",
                     grouper=s.grouper, distill=s.distill and bool(framed),
                     model_planes=tuple(s.model_planes))
    run_dir = ctx.plan.out / "runs" / training_hash(spec)
    spec = with_grouping(dataclasses.replace(spec, run_dir=str(run_dir)),
                         grouper_workers=s.grouper_workers, scene_workers=s.workers)
    check_spec(spec)
    rel = run_dir.relative_to(ctx.plan.out).as_posix()
    ctx.log(f"train: {len(names)} scenes, " + ("with distillation" if spec.distill else
                                               "without distillation") + f"; run folder {rel}")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml",
                      yaml.safe_dump(config_to_dict(ctx.cfg), sort_keys=False))
    t = time.time()
    summary = fit(spec, num_workers=s.train_workers, resume=True, use_gpu=s.use_gpu,
                  log=ctx.log, log_epochs=True, max_failures=s.train_restarts,
                  cpus_per_worker=s.train_cpus)
    ctx.stages["train"] = {"scenes": len(names), "run": rel, "distillation": spec.distill,
                           "seconds": round(time.time() - t, 2), "phases_s": summary["seconds"]}
    ctx.log(f"train: done ({time.time() - t:.1f} s)")
    return summary, run_dir


def _off_driver(ctx, fn, *args, scenes=(), network=True, **kwargs):
    """``fn(*args, **kwargs)`` as a Ray task when the job runs on Ray (a submitted job's
    driver is on the head, which has few CPUs or none), else in this process. The task
    declares the memory of the largest of the store's ``scenes`` it goes through, with the
    network run on each or not (:func:`~logosp.distributed.offload.split_memory`)."""
    if ctx.spec.workers == 0:
        return fn(*args, **kwargs)
    from logosp.distributed.offload import call_as_task, split_memory

    return call_as_task(fn, *args, memory=split_memory(ctx.store, scenes, network=network),
                        **kwargs)


def _stored_prediction(store, name: str):
    """The predict stage's cluster ids of ``name`` (what evaluation reads)."""
    return store.load_array(name, stages.PREDICTION_KEY)


def _evaluate(ctx, names: list, model, cent, class_names) -> dict:
    """The network on ``names`` from the predict stage's labels (no second inference)."""
    from logosp.evaluation import evaluate_store

    t = time.time()
    m = _off_driver(ctx, evaluate_store, model, cent, ctx.store, names, cfg=ctx.cfg,
                    class_names=class_names, allow_unlabelled=True,
                    predictions=partial(_stored_prediction, ctx.store), scenes=names,
                    network=False)
    unlabelled = f", {m['n_skipped']} without labels" if m.get("n_skipped") else ""
    extra = (f"; mIoU {100 * m['mIoU']:.1f}{unlabelled}" if m.get("mIoU") is not None
             else "; no labels to evaluate")
    ctx.record("evaluate", names, stages.Outcome(done=len(names), extra=extra,
                                                 info={"n_labelled": m["n_scenes"]}),
               time.time() - t)
    return m


def _views(ctx, shown: list, train: list, model, cent, predictions: dict) -> dict:
    """``OUT/views/<scene>.html`` of ``shown`` with their ``predictions``; returns scene ->
    page."""
    from logosp.viewer.sources import write_run_pages

    if not shown:
        return {}
    t = time.time()
    pages = {n: ctx.plan.out / "views" / f"{n}.html" for n in shown}
    _off_driver(ctx, write_run_pages, ctx.store, pages, train_names=train, cfg=ctx.cfg,
                model=model, centroids=cent, grouper=ctx.spec.grouper,
                predictions={n: predictions[n] for n in shown}, scenes=shown)
    ctx.stages["views"] = {"pages": len(pages), "out": "views",
                           "seconds": round(time.time() - t, 2)}
    ctx.log(f"views: {len(pages)} page(s) in {ctx.plan.out / 'views'} "
            f"({time.time() - t:.1f} s)")
    return pages


def _metrics_of(m: dict) -> dict:
    return {k: m.get(k) for k in _METRIC_KEYS}


def _trained(ctx, train: list, evals: list, framed: list) -> dict:
    """Train, evaluate, predict and show; the metrics entries of the trained network."""
    from logosp.evaluation import load_trained

    summary, run_dir = _train(ctx, train, framed)
    model, cent, _, class_names = load_trained(run_dir / "checkpoint.pt")
    predicted = stages.predict(ctx, evals, run_dir / "checkpoint.pt")
    m = _evaluate(ctx, predicted, model, cent, class_names)
    rows = {f"logosp_{ctx.spec.grouper} ({ctx.plan.splits[1]})": m}
    res = {"method": f"logosp_{ctx.spec.grouper}", **_metrics_of(m),
           "run": run_dir.relative_to(ctx.plan.out).as_posix(), "run_dir": str(run_dir),
           "benchmark": submission(ctx, predicted, m, run_dir, class_names)}
    if ctx.spec.eval_train:
        from logosp.evaluation import evaluate_store

        mt = _off_driver(ctx, evaluate_store, model, cent, ctx.store, train, cfg=ctx.cfg,
                         class_names=class_names, show_progress=False,
                         allow_unlabelled=True, scenes=train)
        res["train_split"] = {k: mt.get(k) for k in _METRIC_KEYS[:4]}
        rows[f"logosp_{ctx.spec.grouper} ({ctx.plan.splits[0]})"] = mt
    pl = summary["pseudo_labels"]
    last = pl[-1] if pl else {}
    res["pseudo_labels"] = ({**last["metrics"], "round": last["round"],
                             "labelled_share": last.get("labelled_share")}
                            if last.get("metrics") else None)
    if res["pseudo_labels"]:
        rows[f"pseudo_labels ({ctx.plan.splits[0]})"] = last["metrics"]
    res["rounds"] = [{"round": i["round"], "n_superpoints": i["n_superpoints"],
                      "mIoU": (i.get("metrics") or {}).get("mIoU")} for i in pl]
    shown = predicted[:max(ctx.spec.views, 1)]
    preds = {n: ctx.store.load_array(n, stages.PREDICTION_KEY) for n in shown}
    pages = _views(ctx, shown[:ctx.spec.views], train, model, cent, preds)
    res["predictions"] = "pred"
    return {"result": res, "rows": rows, "preds": preds, "pages": pages,
            "matching": m.get("matching") or {}, "class_names": class_names}


def _write(ctx, metrics: dict) -> None:
    import yaml

    out = ctx.plan.out
    ctx.failures.write(out / "failures.json")
    atomic_write_text(out / "config.yaml", yaml.safe_dump(config_to_dict(ctx.cfg),
                                                          sort_keys=False))
    text = json.dumps(metrics, indent=2)
    if metrics.get("run_dir"):
        atomic_write_text(as_path(metrics["run_dir"]) / "metrics.json", text)
    atomic_write_text(out / "metrics.json", text)


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def _result(ctx, t0: float, body: dict) -> JobResult:
    plan, n_failed = ctx.plan, len(ctx.failures.scenes())
    metrics = {"dataset": plan.dataset.name, "format": plan.reader.format,
               "preset": ctx.cfg.preset, "schedule": ctx.cfg.preset.partition("-")[2] or None,
               "seed": ctx.cfg.seed, "grouper": ctx.spec.grouper,
               # the float sums, hence the metrics, depend on the thread count
               "torch_threads": _torch_threads(),
               "encoder": ctx.stages.get("features", {}).get("encoder"),
               "distillation": ctx.stages.get("train", {}).get("distillation", False),
               "notes": plan.notes, "split": dict(zip(("train", "eval"), plan.splits)),
               "n_train_scenes": body.pop("n_train"), "n_eval_scenes": body.pop("n_eval"),
               **body, "stages": ctx.stages, "n_failed": n_failed,
               "seconds": round(time.time() - t0, 2)}
    _write(ctx, metrics)
    ctx.log(f"{plan.dataset.name}: {metrics['n_train_scenes']} training scene(s), "
            f"{metrics['n_eval_scenes']} evaluated; {metrics['seconds']} s; wrote "
            f"{plan.out / 'metrics.json'}")
    code = 0
    if n_failed > ctx.spec.max_failed:
        ctx.log(f"job: {n_failed} scene(s) failed (allowed: {ctx.spec.max_failed}; see "
                f"{plan.out / 'failures.json'}); exiting with status 1")
        code = 1
    elif n_failed:
        ctx.log(f"job: {n_failed} scene(s) failed, within --max-failed {ctx.spec.max_failed}")
    return JobResult(metrics=metrics, failures=list(ctx.failures.records), exit_code=code)


def _predicted(ctx, t0: float) -> JobResult:
    """``--checkpoint``: prepare the evaluation split, predict it with the given network,
    evaluate where scenes have labels, show; no features, superpoints or training."""
    from logosp.evaluation import format_metrics_table, load_trained

    plan = ctx.plan
    _, evals = stages.prepare(ctx, train=False)
    if not evals:
        ctx.failures.write(plan.out / "failures.json")
        raise LogospError(f"eval split {plan.splits[1]!r}: all {len(plan.eval_ids)} scenes "
                          f"failed; see {plan.out / 'failures.json'}")
    checkpoint = as_path(plan.spec.checkpoint)
    model, cent, _, _ = load_trained(checkpoint)
    predicted = stages.predict(ctx, evals, checkpoint, matching=plan.matching)
    names = list(plan.dataset.classes) if plan.dataset.classes else None
    m = _evaluate(ctx, predicted, model, cent, names) if predicted else {}
    method = f"logosp ({checkpoint.name})"
    if m.get("mIoU") is not None:
        ctx.log(format_metrics_table({method: m}, names or ()))
    shown = predicted[:ctx.spec.views]
    preds = {n: ctx.store.load_array(n, stages.PREDICTION_KEY) for n in shown}
    _views(ctx, shown, predicted, model, cent, preds)
    return _result(ctx, t0, {"n_train": 0, "n_eval": len(predicted), "method": method,
                             **_metrics_of(m), "checkpoint": str(checkpoint),
                             "matching_file": plan.spec.matching, "predictions": "pred"})


def _run(ctx, t0: float) -> JobResult:
    from logosp.evaluation import format_metrics_table

    if ctx.spec.checkpoint is not None:
        return _predicted(ctx, t0)
    train, evals = stages.prepare(ctx)
    train = stages.drop_too_small(ctx, train)
    train, framed = stages.features(ctx, train)
    train = stages.superpoints(ctx, train)
    # A scene that failed a stage is out of the job (a split trained on is also evaluated).
    evals = [s for s in evals if s not in ctx.failures.scenes()]
    _check_left(ctx, train, evals)
    base = baselines(ctx, train) if ctx.spec.baselines or not ctx.spec.train else None
    body = {"n_train": len(train), "n_eval": len(evals) if ctx.spec.train else 0}
    if ctx.spec.train:
        done = _trained(ctx, train, evals, framed)
        body.update(done["result"])
        rows, names = done["rows"], done["class_names"]
        shown = next(iter(done["preds"]), None)
        show = (shown, done["preds"].get(shown), done["matching"], done["pages"].get(shown))
    elif base is None:
        raise LogospError("--no-train: no training scene has labels, so there is nothing to "
                          "measure without training (drop --no-train)")
    else:
        body.update({"method": NO_TRAIN_NAMES[ctx.spec.grouper], **_metrics_of(base["grouped"])})
        rows, names = {}, ctx.plan.dataset.classes
        shown = next(iter(base["preds"]))
        pages = _views(ctx, [shown] if ctx.spec.views else [], train, None, None,
                       base["preds"])
        show = (shown, base["preds"][shown], base["grouped"]["matching"], pages.get(shown))
    if base is not None:
        body["baselines"] = {k: {m: v[m] for m in _METRIC_KEYS[:4]}
                             for k, v in base["baselines"].items()}
        body["grouper_info"] = base["info"]
        rows.update({k: v for k, v in base["baselines"].items()
                     if ctx.spec.train or k != body["method"]})
        rows = rows if ctx.spec.train else {body["method"]: base["grouped"], **rows}
    if ctx.spec.showcase and show[0] is not None:
        showcase(ctx, *show)
    if rows:
        ctx.log(format_metrics_table(rows, names or ()))
    return _result(ctx, t0, body)


def run_job(spec: JobSpec, *, log: Callable = print) -> JobResult | JobPlan:
    """Run a job end to end (module docstring).

    Parameters
    ----------
    spec : JobSpec
    log : callable, default=print
        Receives one line per stage, epoch and failure.

    Returns
    -------
    JobResult, or the :class:`~logosp.pipeline.job.JobPlan` when ``spec.check``.

    Raises
    ------
    ConfigError, InputError
        A bad input, before any work (nothing is written), or a Ray node that does not
        see a local path of the job (:func:`~logosp.distributed.nodes.check_nodes_see`).
    LogospError
        A split lost all its scenes (``failures.json`` says why).
    """
    t0 = time.time()
    plan = plan_job(spec)
    for line in plan.describe():
        log(line)
    if spec.check:
        log("check: all inputs are valid; nothing was run (drop --check to run the job)")
        return plan
    threads = limit_torch_threads(default=plan.dataset.torch_threads)
    log(f"torch: {threads} thread(s) in this process (LOGOSP_TORCH_THREADS sets it)")
    plan.out.mkdir(parents=True, exist_ok=True)
    if plan.spec.uses_cluster and plan.node_paths() is not None:
        # Before any work: a node without the driver's file system would split the store.
        from logosp.distributed.nodes import check_nodes_see

        check_nodes_see(plan.out, plan.node_paths())
    ctx = stages.Context(plan=plan, store=SceneStore(plan.out / "store"),
                         failures=FailureLog(log), log=log,
                         device=task_device(spec.device, use_ray=spec.workers != 0))
    return _run(ctx, t0)
