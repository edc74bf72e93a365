"""The stage after evaluate of every job: ``matching.json`` and ``OUT/submission/``.

The evaluation split's matching (:mod:`logosp.evaluation.matching`) is written beside the
job's ``metrics.json`` (and the run's); the split's predictions are exported in the format of
the dataset's benchmark (``parquet`` for a dataset without one,
:mod:`logosp.evaluation.submission`), and the benchmark's own numbers on those files become
the ``benchmark`` block of ``metrics.json``.
"""

from __future__ import annotations

import time
from pathlib import Path

from logosp.evaluation.matching import MATCHING_FILE, Matching
from logosp.evaluation.predict import checkpoint_digest
from logosp.evaluation.submission import (
    benchmark_split,
    export_split,
    format_of_dataset,
    reader_from_source,
)
from logosp.exceptions import LogospError
from logosp.utils.fs import as_path

__all__ = ["job_source", "submission"]

SUBMISSION_DIR = "submission"


def job_source(ctx) -> dict:
    """What a job's matching says about where its scenes came from (an export rebuilds the
    reader from it)."""
    root = ctx.plan.spec.root
    return {"dataset": ctx.plan.dataset.name, "format": ctx.plan.reader.format,
            "root": str(as_path(root).resolve()) if root else None,
            "reader_options": ctx.store.attrs.get("reader_options", {}),
            "store": str(ctx.store.path)}


def submission(ctx, names: list, metrics: dict, run_dir: Path, class_names) -> dict | None:
    """Write the matching and ``OUT/submission/`` of the evaluated ``names``; returns the
    ``benchmark`` block (None without labels or without a benchmark format).

    A failed export (e.g. a layout that cannot name nuScenes' LiDAR tokens) is logged and
    kept in the stage's entry; the job's own results stand.
    """
    if metrics.get("matching") is None:
        ctx.log("submission: the evaluation split has no labels, so no matching says which "
                "class a cluster is; nothing exported")
        return None
    t, out = time.time(), ctx.plan.out
    labelled = [n for n in names if n not in set(metrics.get("skipped") or ())]
    n_classes = len(metrics["cluster_confusion"][0])
    class_names = list(class_names or ctx.plan.dataset.classes
                       or [f"class {i}" for i in range(n_classes)])
    matching = Matching.from_evaluation(
        metrics, n_clusters=int(metrics["n_clusters"]), class_names=class_names,
        split=ctx.plan.splits[1], scenes=labelled,
        checkpoint=checkpoint_digest(as_path(run_dir) / "checkpoint.pt"), source=job_source(ctx))
    for where in (out, as_path(run_dir)):
        matching.save(where / MATCHING_FILE)
    fmt = format_of_dataset(ctx.plan.dataset.name)
    distilled = bool(ctx.stages.get("train", {}).get("distillation"))
    try:
        summary = export_split(out / "pred", matching, fmt, out / SUBMISSION_DIR,
                               store=ctx.store, names=names, split=ctx.plan.splits[1],
                               reader=ctx.plan.reader, show_progress=False,
                               meta={"use_camera": distilled, "use_external": distilled})
        bench = (benchmark_split(summary, reader_from_source(matching.source, benchmark=True))
                 if fmt != "parquet" else None)
    except LogospError as exc:
        ctx.stages["submission"] = {"format": fmt, "error": str(exc),
                                    "seconds": round(time.time() - t, 2)}
        ctx.log(f"submission: not written ({exc})")
        return None
    if bench is not None:
        bench["folder"] = SUBMISSION_DIR
    ctx.stages["submission"] = {"format": fmt, "out": SUBMISSION_DIR,
                                "n_scenes": summary["n_scenes"],
                                "n_points": summary["n_points"],
                                "n_filled": summary["n_filled"],
                                "seconds": round(time.time() - t, 2)}
    extra = f"; {fmt} mIoU {100 * bench['mIoU']:.1f}" if bench else ""
    ctx.log(f"submission: {summary['n_scenes']} scenes, {summary['n_points']} points as "
            f"{fmt} in {out / SUBMISSION_DIR} ({time.time() - t:.1f} s){extra}")
    return bench
