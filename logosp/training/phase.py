"""One phase of the training plan (distillation, or one segmentation round), resumable.

Each round's class centroids are the classifier: fixed (the paper) or, with
``segment.train_centroids``, trained with the network from there (the authors' code); each
round starts a fresh Adam, and ``segment.schedule="poly"`` decays its learning rate over
that round's epochs. Rank 0 writes ``checkpoint.pt`` atomically after every epoch, with the
per-epoch random streams derived from ``(seed, phase, epoch)``, so a killed run restarts
from the last finished epoch and computes what the uninterrupted run computes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from logosp.config import Config, config_to_dict
from logosp.data.store import SceneStore
from logosp.models.backend import resolve_backend, set_backend
from logosp.models.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from logosp.training._loop import make_adam, poly_scheduler
from logosp.training.augment import ELASTIC_INDOOR, Augmentation
from logosp.training.distill import DistillItem, distill
from logosp.training.logs import TensorBoardLog, write_history
from logosp.training.pseudo_labels import load_pseudo_labels
from logosp.training.schedule import round_schedule
from logosp.training.segment import SegmentItem, balanced_class_weights, train_segmentation
from logosp.training.spec import TrainSpec, build_model, training_hash
from logosp.utils.fs import as_path
from logosp.utils.memory import check_memory
from logosp.utils.progress import write_progress
from logosp.utils.random import derive_seed

__all__ = ["run_phase", "phase_settings", "load_distill_items", "load_segment_items",
           "phase_augmentation", "shard_names"]


def phase_augmentation(spec: TrainSpec, phase: str) -> Augmentation:
    """The point augmentation of ``phase``: none for distillation, the segment settings'."""
    return _augmentation(spec.cfg, phase)


def _augmentation(cfg: Config, phase: str) -> Augmentation:
    if phase != "segment":
        return Augmentation()
    seg = cfg.segment
    return Augmentation(elastic=ELASTIC_INDOOR if seg.elastic else (), flip_p=seg.flip_p)


def phase_settings(cfg: Config, phase: str, r: int = -1) -> dict:
    """Everything a phase reads from the config: the one place :func:`run_phase` takes its
    settings from.

    Parameters
    ----------
    cfg : Config
    phase : {"distill", "segment"}
    r : int, default=-1
        The segmentation round.

    Returns
    -------
    dict
        ``epochs``, ``batch_size`` (global), ``lr``, ``voxel_size``, ``input_mode``,
        ``poly_power``, ``schedule`` ("poly" or "constant"), ``augmentation``,
        ``random_state``, ``backend`` (``models.backend``); for segmentation also ``logit_scale``, ``train_centroids`` and
        ``class_balance``.
    """
    net = cfg.network
    p_cfg = cfg.distill if phase == "distill" else cfg.segment
    out = {"epochs": cfg.distill.epochs if phase == "distill" else round_schedule(cfg)[r][1],
           "batch_size": p_cfg.batch_size, "lr": p_cfg.lr, "voxel_size": net.voxel_size,
           "input_mode": net.input, "poly_power": net.poly_power,
           "schedule": "poly" if phase == "distill" else cfg.segment.schedule,
           "augmentation": _augmentation(cfg, phase),
           "random_state": derive_seed(cfg.seed, phase, r), "backend": cfg.models.backend}
    if phase == "segment":
        seg = cfg.segment
        out.update(logit_scale=seg.logit_scale, train_centroids=bool(seg.train_centroids),
                   class_balance=seg.class_balance)
    return out


def load_distill_items(store: SceneStore, names: Sequence[str]) -> list:
    """Distillation items (points, projected targets, view mask) of ``names``."""
    shapes = [store.array_shape(n, "features") for n in names]  # footers only: nothing read
    check_memory(sum(int(np.prod(sh)) * dt.itemsize + sh[0] * 17 for sh, dt in shapes),
                 what=f"the distillation targets of {len(names)} scenes (points x feature dim)",
                 fix="train on fewer scenes per worker (more Ray Train workers or nodes)")
    items = []
    for n in names:
        s = store.load(n, frames=False)
        items.append(DistillItem(xyz=s.xyz, target=store.load_array(n, "features"),
                                 has_view=store.load_array(n, "feature_mask").astype(bool),
                                 rgb=s.rgb, name=n))
    return items


def load_segment_items(store: SceneStore, names: Sequence[str], labels: dict) -> list:
    """Segmentation items with the pseudo-labels of ``labels[name]``."""
    items = []
    for n in names:
        s = store.load(n, frames=False)
        items.append(SegmentItem(xyz=s.xyz, labels=labels[n], rgb=s.rgb, name=n))
    return items


def shard_names(names: Sequence[str], rank: int, world: int) -> list:
    """Rank ``rank``'s scenes; every rank gets the same count (the last ones repeat) so that
    DDP ranks run the same number of steps."""
    names = list(names)
    per = -(-len(names) // world)
    padded = (names * (per * world // max(len(names), 1) + 1))[: per * world]
    return padded[rank::world]


@dataclass
class _Classifier:
    """A segmentation round's classifier: its pseudo-labels, centroids and class weights."""

    labels: dict
    centroids: Any  # ndarray (fixed) or torch.nn.Parameter (trained)
    class_weights: Optional[np.ndarray]
    trained: bool

    def unit_centroids(self):
        if self.trained:
            return F.normalize(self.centroids.detach(), dim=1).cpu().numpy()
        return np.asarray(self.centroids)


def _restore(spec: TrainSpec, phase: str, r: int):
    """The latest checkpoint's state (or None), a fresh network with its weights, and whether
    the checkpoint is of this very phase (then its epoch and optimiser continue)."""
    ck = latest_checkpoint(as_path(spec.run_dir))
    state = load_checkpoint(ck, expected_hash=training_hash(spec)) if ck else None
    model = build_model(spec)
    same_phase = state is not None and state["phase"] == phase and state["round"] == r
    if state is not None:
        model.load_state_dict(state["model"])
    return state, model, same_phase


def _round_classifier(spec: TrainSpec, r: int, st: dict, model, state,
                      same_phase: bool) -> _Classifier:
    """Round ``r``'s pseudo-labels, its centroids (a trainable parameter with
    ``segment.train_centroids``) and the class-balanced loss weights."""
    labels, centroids, _ = load_pseudo_labels(spec.run_dir, r)
    class_weights = None
    if st["class_balance"] > 0:
        # Counted over the whole split (not this rank's shard): every rank weighs alike.
        lab = np.concatenate([labels[n] for n in spec.names])
        counts = np.bincount(lab[lab >= 0], minlength=len(centroids))
        class_weights = balanced_class_weights(counts, st["class_balance"])
    if st["train_centroids"]:
        # The authors' classifier: initialised from the round's unit centroids, trained
        # with the network; a resumed round continues from the raw weights it saved.
        init = (state["centroid_weights"] if same_phase
                else F.normalize(torch.as_tensor(np.asarray(centroids, np.float32)), dim=1))
        device = next(model.parameters()).device
        centroids = torch.nn.Parameter(
            torch.as_tensor(init, dtype=torch.float32).clone().to(device))
    return _Classifier(labels, centroids, class_weights, st["train_centroids"])


def _optimiser(st: dict, net, clf, n_items: int, batch: int, state, same_phase: bool):
    """A fresh Adam (and the poly schedule where the phase uses one), restored from the
    checkpoint when it is of this phase; returns ``(optimizer, scheduler, start_epoch)``."""
    trained = clf is not None and clf.trained
    opt = make_adam(list(net.parameters()) + ([clf.centroids] if trained else []), st["lr"])
    sched = None
    if st["schedule"] == "poly":
        sched = poly_scheduler(opt, epochs=st["epochs"], n_scenes=n_items, batch_size=batch,
                               power=st["poly_power"])
    start = 0
    if same_phase:
        start = int(state["epoch"])
        opt.load_state_dict(state["optimizer"])
        if sched is not None and state.get("scheduler") is not None:
            sched.load_state_dict(state["scheduler"])
    return opt, sched, start


def _epoch_recorder(spec: TrainSpec, phase: str, r: int, rank: int, model, opt, sched, clf,
                    history: list, report: Optional[Callable],
                    tensorboard: TensorBoardLog, epochs: int) -> Callable:
    """The per-epoch callback: append to ``history``; rank 0 checkpoints, logs and updates
    the run's ``progress.json`` (after the checkpoint: what it says is on disk)."""
    cfg, run_dir, h = spec.cfg, as_path(spec.run_dir), training_hash(spec)
    trained = clf is not None and clf.trained

    def on_epoch(rec):
        rec = {"phase": phase, "round": r, **rec}
        history.append(rec)
        if rank == 0:
            save_checkpoint(run_dir, {
                "phase": phase, "round": r, "epoch": rec["epoch"], "config_hash": h,
                "model": model.state_dict(), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict() if sched is not None else None,
                "centroids": clf.unit_centroids() if clf is not None else None,
                # Raw trained classifier weights (their scale matters to Adam on resume).
                "centroid_weights": clf.centroids.detach().cpu().clone() if trained else None,
                "pseudo_version": r, "history": history,
                "torch_rng": torch.get_rng_state(),
                # Enough to rebuild the network and its classifier without the run folder.
                "config": config_to_dict(cfg), "model_planes": list(spec.model_planes),
                "grouper": spec.grouper,
                "class_names": SceneStore(spec.store, create=False).attrs.get("class_names"),
            })
            write_history(run_dir, history)
            tensorboard.add(rec, len(history))
            write_progress(run_dir, phase, round=r, epoch=rec["epoch"], epochs=epochs,
                           epochs_done=len(history))
        if report is not None:
            report(rec)

    return on_epoch


def run_phase(spec: TrainSpec, phase: str, r: int, *, rank: int = 0, world: int = 1,
              wrap: Optional[Callable] = None, report: Optional[Callable] = None,
              show_progress: bool = True,
              tensorboard: Optional[TensorBoardLog] = None) -> dict:
    """Run (or resume) one phase on this worker's shard; rank 0 checkpoints every epoch.

    Parameters
    ----------
    spec : TrainSpec
    phase : {"distill", "segment"}
    r : int
        Round (``-1`` for distillation).
    rank, world : int
        This worker and the worker count (DDP when ``world > 1``).
    wrap : callable, optional
        Wraps the model for data-parallel training (e.g. Ray Train's ``prepare_model``).
    report : callable, optional
        Called with each epoch's metrics (e.g. ``ray.train.report``).
    show_progress : bool, default=True
    tensorboard : TensorBoardLog, optional
        The run's TensorBoard writer, left open for the next phase (the in-process driver
        passes one for the whole run). Default: one for this phase, closed when it ends.

    Returns
    -------
    dict : the last epoch's record
    """
    if tensorboard is None:
        with TensorBoardLog(spec.run_dir) as tb:
            return run_phase(spec, phase, r, rank=rank, world=world, wrap=wrap, report=report,
                             show_progress=show_progress, tensorboard=tb)
    st = phase_settings(spec.cfg, phase, r)
    store = SceneStore(spec.store, create=False)
    state, model, same_phase = _restore(spec, phase, r)
    epochs = st["epochs"]
    net = wrap(model) if wrap is not None else model
    # On the device the wrapper chose (Ray Train moves the model to its GPU); a wrapper
    # shares the modules, so the backend reaches them through ``model``.
    set_backend(model, resolve_backend(st["backend"], next(model.parameters()).device))
    # Equal global batch: each rank takes its share of the configured batch size.
    batch = max(1, st["batch_size"] // world)
    clf = (_round_classifier(spec, r, st, model, state, same_phase) if phase == "segment"
           else None)
    shard = shard_names(spec.names, rank, world)
    opt, sched, start = _optimiser(st, net, clf, len(shard), batch, state, same_phase)
    history = list(state.get("history", [])) if state else []
    on_epoch = _epoch_recorder(spec, phase, r, rank, model, opt, sched, clf, history, report,
                               tensorboard, epochs)
    if start >= epochs:
        return history[-1] if history else {}
    common = dict(epochs=epochs, batch_size=batch, lr=st["lr"], voxel_size=st["voxel_size"],
                  augmentation=st["augmentation"], input_mode=st["input_mode"],
                  random_state=st["random_state"], start_epoch=start, optimizer=opt,
                  scheduler=sched, callback=on_epoch, show_progress=show_progress and rank == 0)
    if phase == "distill":
        distill(net, load_distill_items(store, shard), power=st["poly_power"], **common)
    else:
        train_segmentation(net, load_segment_items(store, shard, clf.labels), clf.centroids,
                           scale=st["logit_scale"], schedule=st["schedule"],
                           train_centroids=clf.trained, class_weights=clf.class_weights,
                           tag=f"segment-r{r}", **common)
    return history[-1] if history else {}
