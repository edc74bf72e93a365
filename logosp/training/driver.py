"""The training plan's driver: every phase in order, pseudo-labels between rounds, resume.

:func:`run_plan` walks :func:`~logosp.training.schedule.plan`, making each round's
pseudo-labels before it trains and skipping what is already on disk, so a killed run resumes
where it stopped. How a phase runs and how pseudo-labels are made are arguments: :func:`fit`
runs both in this process (no Ray); :func:`logosp.distributed.train.fit` runs phases on a
Ray Train worker group and pseudo-labels as a Ray task. The run folder's ``progress.json``
(:func:`~logosp.utils.progress.write_progress`) names the phase or round being worked on and
the epochs done when it was entered, and is updated after each epoch's checkpoint.
"""

from __future__ import annotations

import time
from typing import Callable

from logosp.exceptions import ConfigError
from logosp.models.checkpoint import latest_checkpoint, load_checkpoint
from logosp.training.logs import TensorBoardLog, epoch_line, history_length
from logosp.training.phase import run_phase
from logosp.training.pseudo_labels import (load_pseudo_labels, make_pseudo_labels,
                                           pseudo_label_path)
from logosp.training.schedule import phase_epochs, plan
from logosp.training.spec import TrainSpec, check_spec, training_hash
from logosp.utils.fs import as_path
from logosp.utils.progress import write_progress

__all__ = ["fit", "run_plan", "resume_position"]


def resume_position(spec: TrainSpec) -> tuple:
    """(index of the first unfinished phase in the plan, the checkpoint state or None)."""
    phases = plan(spec)
    ck = latest_checkpoint(spec.run_dir)
    if ck is None:
        return 0, None
    state = load_checkpoint(ck, expected_hash=training_hash(spec))
    key = (state["phase"], state["round"])
    if key not in phases:
        raise ConfigError(f"{ck}: checkpoint phase {key} is not in this run's plan")
    i = phases.index(key)
    done = int(state["epoch"]) >= phase_epochs(spec, state["phase"], state["round"])
    return (i + 1 if done else i), state


def _round_labels(spec: TrainSpec, r: int, make_labels: Callable, log: Callable,
                  seconds: dict) -> dict:
    done = history_length(spec.run_dir)
    write_progress(spec.run_dir, "pseudo_labels", round=r, epochs_done=done)
    log(f"round {r}: making pseudo-labels ({done} epochs trained)")
    t = time.time()
    info = make_labels(spec, r)
    seconds[f"pseudo_r{r}"] = round(time.time() - t, 2)
    m = info.get("metrics")
    log(f"round {r}: {info['n_superpoints']} superpoints grouped "
        f"({info['grouping']['method']})"
        + (f", pseudo-label mIoU {100 * m['mIoU']:.1f}" if m else ""))
    return info


def run_plan(spec: TrainSpec, *, run: Callable, make_labels: Callable, resume: bool = False,
             log: Callable = print) -> dict:
    """Run (or resume) the whole plan with ``run(spec, phase, r)`` per phase and
    ``make_labels(spec, r) -> info`` per round; returns what :func:`fit` returns."""
    check_spec(spec)
    as_path(spec.run_dir).mkdir(parents=True, exist_ok=True)
    if latest_checkpoint(spec.run_dir) is not None and not resume:
        raise ConfigError(f"{spec.run_dir}: a training run is already there; pass --resume to "
                          "continue it or choose a new output folder")
    phases = plan(spec)
    start, state = resume_position(spec)
    if state is not None:
        log(f"resuming at {phases[start] if start < len(phases) else 'the end'} "
            f"(checkpoint: {state['phase']} round {state['round']} epoch {state['epoch']})")
    seconds, infos = {}, {}
    for i, (phase, r) in enumerate(phases):
        if phase == "segment":
            if pseudo_label_path(spec.run_dir, r).is_file():
                infos[r] = load_pseudo_labels(spec.run_dir, r)[2]
            elif i >= start:
                infos[r] = _round_labels(spec, r, make_labels, log, seconds)
        if i < start:
            continue
        write_progress(spec.run_dir, phase, round=r, epochs=phase_epochs(spec, phase, r),
                       epochs_done=history_length(spec.run_dir))
        t = time.time()
        run(spec, phase, r)
        seconds[f"{phase}" + (f"_r{r}" if r >= 0 else "")] = round(time.time() - t, 2)
    write_progress(spec.run_dir, "done", epochs_done=history_length(spec.run_dir))
    return {"pseudo_labels": [infos[r] for r in sorted(infos)], "seconds": seconds}


def fit(spec: TrainSpec, *, resume: bool = False, log: Callable = print,
        show_progress: bool = True, log_epochs: bool = False) -> dict:
    """Run (or resume) the whole training plan in this process, without Ray.

    Parameters
    ----------
    spec : TrainSpec
    resume : bool, default=False
        Continue from ``run_dir``'s checkpoint. Without it an existing checkpoint is an error
        (a run is never silently overwritten or mixed).
    log : callable, default=print
    show_progress : bool, default=True
    log_epochs : bool, default=False
        Also ``log`` one line per epoch (:func:`~logosp.training.logs.epoch_line`).

    Returns
    -------
    dict
        ``pseudo_labels``: the info of every round (grouping, metrics on the training split),
        ``seconds`` per phase.
    """
    # One writer (one event file) for every phase of the run, closed however the run ends.
    with TensorBoardLog(spec.run_dir) as tensorboard:
        def run(s, phase, r):
            epochs = phase_epochs(s, phase, r)
            report = (lambda rec: log(epoch_line(rec, epochs))) if log_epochs else None
            run_phase(s, phase, r, show_progress=show_progress, report=report,
                      tensorboard=tensorboard)

        return run_plan(spec, resume=resume, log=log, make_labels=make_pseudo_labels, run=run)
