"""Run the LogoSP training plan, in process or on a Ray Train worker group.

Each phase of :func:`logosp.training.method.plan` (distillation, then one segmentation phase
per round) runs as one ``TorchTrainer`` fit with ``num_workers`` DDP workers (gloo on CPU,
nccl on CUDA); between rounds the pseudo-labels are made once, as a Ray task, not on every
worker. ``num_workers=0`` runs the same phases in this process without Ray. Phases and
pseudo-labels already on disk are skipped, so a killed run resumes where it stopped.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from logosp.exceptions import ConfigError, LogospError
from logosp.training.checkpoint import latest_checkpoint, load_checkpoint
from logosp.training.method import (TrainSpec, _phase_epochs, check_spec, load_pseudo_labels,
                                    make_pseudo_labels, plan, pseudo_label_path, run_phase,
                                    training_hash)

__all__ = ["fit", "train_loop_per_worker"]


def train_loop_per_worker(config: dict) -> None:
    """Ray Train worker: run one phase on this rank's shard of the training scenes."""
    import ray.train
    import ray.train.torch

    ctx = ray.train.get_context()
    world = ctx.get_world_size()
    run_phase(config["spec"], config["phase"], config["round"], rank=ctx.get_world_rank(),
              world=world, wrap=ray.train.torch.prepare_model,
              report=lambda rec: ray.train.report(
                  {k: v for k, v in rec.items() if isinstance(v, (int, float, str))}),
              show_progress=config.get("show_progress", True))


def _run_ray_phase(spec: TrainSpec, phase: str, r: int, num_workers: int, use_gpu: bool,
                   show_progress: bool, max_failures: int = 3) -> None:
    from ray.train import FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    trainer = TorchTrainer(
        train_loop_per_worker,
        train_loop_config={"spec": spec, "phase": phase, "round": r,
                           "show_progress": show_progress},
        scaling_config=ScalingConfig(num_workers=num_workers, use_gpu=use_gpu),
        torch_config=TorchConfig(backend="nccl" if use_gpu else "gloo"),
        # A worker that dies (killed, node lost) restarts the group, which resumes from the
        # epoch checkpoint rank 0 writes in run_dir: the same result as an uninterrupted run.
        run_config=RunConfig(name=f"{phase}-r{r}-{int(time.time())}",
                             storage_path=str(Path(spec.run_dir).resolve() / "ray_train"),
                             failure_config=FailureConfig(max_failures=max_failures)),
    )
    try:
        trainer.fit()
    except Exception as exc:  # TrainingFailedError wraps the worker's exception
        cause = exc
        while getattr(cause, "__cause__", None) is not None:
            cause = cause.__cause__
        if isinstance(cause, LogospError):
            raise cause
        raise LogospError(f"training phase {phase} (round {r}) failed on the Ray Train "
                          f"workers: {type(cause).__name__}: {cause}") from exc


def _position(spec: TrainSpec) -> tuple:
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
    done = int(state["epoch"]) >= _phase_epochs(spec, state["phase"], state["round"])
    return (i + 1 if done else i), state


def fit(spec: TrainSpec, *, num_workers: int = 0, resume: bool = False, use_gpu: bool = False,
        log: Callable = print, show_progress: bool = True, max_failures: int = 3) -> dict:
    """Run (or resume) the whole training plan.

    Parameters
    ----------
    spec : TrainSpec
    num_workers : int, default=0
        0: in this process, no Ray. >= 1: each phase on a Ray Train worker group of this
        size, pseudo-labels as a Ray task.
    resume : bool, default=False
        Continue from ``run_dir``'s checkpoint. Without it an existing checkpoint is an error
        (a run is never silently overwritten or mixed).
    use_gpu : bool, default=False
    max_failures : int, default=3
        Ray Train restarts of a phase whose worker died (``FailureConfig``); each restart
        resumes from the last epoch checkpoint. The pseudo-label task is retried as often.

    Returns
    -------
    dict
        ``pseudo_labels``: the info of every round (grouping, metrics on the training split),
        ``seconds`` per phase.
    """
    check_spec(spec)
    Path(spec.run_dir).mkdir(parents=True, exist_ok=True)
    if latest_checkpoint(spec.run_dir) is not None and not resume:
        raise ConfigError(f"{spec.run_dir}: a training run is already there; pass --resume to "
                          "continue it or choose a new output folder")
    phases = plan(spec)
    start, state = _position(spec)
    if state is not None:
        log(f"resuming at {phases[start] if start < len(phases) else 'the end'} "
            f"(checkpoint: {state['phase']} round {state['round']} epoch {state['epoch']})")
    use_ray = num_workers >= 1
    if use_ray:
        import ray

        from logosp.distributed.scenes import init_ray

        init_ray()
        pseudo_task = ray.remote(num_cpus=1, max_retries=max_failures)(make_pseudo_labels)
    seconds, infos = {}, {}
    for i, (phase, r) in enumerate(phases):
        if phase == "segment":
            if pseudo_label_path(spec.run_dir, r).is_file():
                infos[r] = load_pseudo_labels(spec.run_dir, r)[2]
            elif i >= start:
                t = time.time()
                infos[r] = (ray.get(pseudo_task.remote(spec, r)) if use_ray
                            else make_pseudo_labels(spec, r))
                seconds[f"pseudo_r{r}"] = round(time.time() - t, 2)
                m = infos[r].get("metrics")
                log(f"round {r}: {infos[r]['n_superpoints']} superpoints grouped "
                    f"({infos[r]['grouping']['method']})"
                    + (f", pseudo-label mIoU {100 * m['mIoU']:.1f}" if m else ""))
        if i < start:
            continue
        t = time.time()
        if use_ray:
            _run_ray_phase(spec, phase, r, num_workers, use_gpu, show_progress, max_failures)
        else:
            run_phase(spec, phase, r, show_progress=show_progress)
        seconds[f"{phase}" + (f"_r{r}" if r >= 0 else "")] = round(time.time() - t, 2)
    return {"pseudo_labels": [infos[r] for r in sorted(infos)], "seconds": seconds}
