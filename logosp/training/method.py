"""The whole LogoSP training schedule, resumable: distillation, then segmentation rounds.

One *plan* lists the phases in order: ``("distill", -1)`` then ``("segment", r)`` for each
round ``r`` of the growing schedule. Before round ``r`` trains, its pseudo-labels are made
from the latest network: per-scene superpoints grown to ``M_r`` on the network's features,
all superpoints of the training split grouped in the graph-frequency domain, points labelled
from their superpoint. The round's class centroids are the classifier: fixed (the paper) or,
with ``segment.train_centroids``, trained with the network from there (the authors' code);
each round starts a fresh Adam, and ``segment.schedule="poly"`` decays its learning rate over
that round's epochs.

Everything a phase needs is on disk in ``run_dir``: ``checkpoint.pt`` (written atomically
after every epoch), ``pseudo_r{r}.npz`` (pseudo-labels and centroids of round ``r``) and
``history.csv``. A killed run restarts from the last finished epoch and, the per-epoch
random streams being derived from ``(seed, phase, epoch)``, computes what the uninterrupted
run computes. The functions here are plain torch; :mod:`logosp.distributed.train` runs the
phases on a Ray Train worker group.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from logosp.config import Config, config_to_dict
from logosp.data.store import SceneStore
from logosp.evaluation import segmentation_metrics
from logosp.exceptions import ConfigError, InputError
from logosp.training._loop import make_adam, poly_lambda
from logosp.training.augment import ELASTIC_INDOOR, Augmentation
from logosp.training.checkpoint import (config_hash, latest_checkpoint, load_checkpoint,
                                        save_checkpoint)
from logosp.training.distill import DistillItem, distill
from logosp.training.segment import (SegmentItem, balanced_class_weights, point_features,
                                     train_segmentation)
from logosp.utils.atomic import atomic_path, atomic_write_text
from logosp.utils.random import derive_seed

__all__ = [
    "TrainSpec",
    "plan",
    "round_schedule",
    "build_model",
    "make_network",
    "load_distill_items",
    "load_segment_items",
    "run_phase",
    "make_pseudo_labels",
    "pseudo_label_path",
    "load_pseudo_labels",
    "training_hash",
    "check_spec",
]


@dataclass(frozen=True)
class TrainSpec:
    """What a training run is: its config, store, split and grouping method.

    Parameters
    ----------
    cfg : Config
    store : str
        Scene store path (must hold ``features``, ``feature_mask`` and ``superpoints``).
    names : tuple of str
        Training scenes.
    run_dir : str
        Checkpoints, pseudo-labels and logs.
    grouper : {"sparse", "dense", "kmeans"}
        ``kmeans`` is the GrowSP-style ablation (no frequency-domain grouping).
    distill : bool
        False is the "no distillation" ablation: the network is trained from scratch on
        pseudo-labels made from the projected 2D features.
    model_planes : tuple of 4 ints
        Widths of the four stages (the authors: 32, 64, 128, 256).
    """

    cfg: Config
    store: str
    names: tuple
    run_dir: str
    grouper: str = "sparse"
    distill: bool = True
    model_planes: tuple = (32, 64, 128, 256)


def training_hash(spec: TrainSpec) -> str:
    """Hash of everything that changes what training computes (a checkpoint from another
    spec is refused)."""
    return config_hash({"cfg": config_to_dict(spec.cfg), "names": list(spec.names),
                        "grouper": spec.grouper, "distill": spec.distill,
                        "planes": list(spec.model_planes)})


def round_schedule(cfg: Config) -> list:
    """``(superpoints per scene, epochs)`` of every segmentation round.

    With regrowing (the paper), pseudo-labels are refreshed every
    ``growing.epochs_per_round`` epochs over ``segment.epochs`` epochs, the superpoint count
    going from ``m_first`` to ``m_last`` over the first ``growing.rounds`` refreshes and
    staying at ``m_last`` after them; with ``growing.hold_last_round`` the ``rounds``-th
    refresh is the last and its round takes all remaining epochs. Without (the authors'
    ScanNet and nuScenes scripts), one clustering at ``m_last`` before all ``segment.epochs``
    epochs.
    """
    g, total = cfg.growing, cfg.segment.epochs
    if not g.regrow:
        return [(g.m_last, total)]
    counts = g.schedule()
    n = -(-total // g.epochs_per_round)
    rounds = [(counts[min(r, len(counts) - 1)], min(g.epochs_per_round, total - r * g.epochs_per_round))
              for r in range(n)]
    if g.hold_last_round and len(rounds) > len(counts):
        k = len(counts)
        rounds = rounds[:k - 1] + [(counts[-1], total - (k - 1) * g.epochs_per_round)]
    return rounds


def plan(spec: TrainSpec) -> list:
    """The phases in order: ``[("distill", -1), ("segment", 0), ...]``."""
    phases = [("distill", -1)] if spec.distill else []
    phases += [("segment", r) for r in range(len(round_schedule(spec.cfg)))]
    return phases


def _phase_epochs(spec: TrainSpec, phase: str, r: int = -1) -> int:
    if phase == "distill":
        return spec.cfg.distill.epochs
    return round_schedule(spec.cfg)[r][1]


def build_model(spec: TrainSpec, seed: Optional[int] = None) -> torch.nn.Module:
    """Res16FPN18 with the spec's widths, initialised from ``seed`` (default the config's)."""
    return make_network(spec.model_planes, spec.cfg.seed if seed is None else seed)


def make_network(planes, seed: int = 0) -> torch.nn.Module:
    """The authors' Res16FPN18 (3 input channels, 384-d output) with stage widths ``planes``,
    its weights drawn from ``seed``."""
    from logosp.models import Res16FPN18

    torch.manual_seed(derive_seed(seed, "model-init"))
    return Res16FPN18(in_channels=3, out_channels=384, planes=tuple(planes))


def _augmentation(spec: TrainSpec, phase: str) -> Augmentation:
    if phase != "segment":
        return Augmentation()
    seg = spec.cfg.segment
    return Augmentation(elastic=ELASTIC_INDOOR if seg.elastic else (), flip_p=seg.flip_p)


def load_distill_items(store: SceneStore, names: Sequence[str]) -> list:
    """Distillation items (points, projected targets, view mask) of ``names``."""
    from logosp.utils.memory import check_memory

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


def pseudo_label_path(run_dir, r: int) -> Path:
    return Path(run_dir) / f"pseudo_r{r}.npz"


def load_pseudo_labels(run_dir, r: int) -> tuple:
    """``(labels by scene name, centroids (C, D), info dict)`` of round ``r``."""
    path = pseudo_label_path(run_dir, r)
    with np.load(path, allow_pickle=False) as z:
        names = [str(x) for x in z["names"]]
        offsets = z["offsets"]
        flat = z["labels"]
        labels = {n: flat[offsets[i]:offsets[i + 1]] for i, n in enumerate(names)}
        return labels, z["centroids"], json.loads(str(z["info"]))


def _shard(names: Sequence[str], rank: int, world: int) -> list:
    """Rank ``rank``'s scenes; every rank gets the same count (the last ones repeat) so that
    DDP ranks run the same number of steps."""
    names = list(names)
    per = -(-len(names) // world)
    padded = (names * (per * world // max(len(names), 1) + 1))[: per * world]
    return padded[rank::world]


def run_phase(spec: TrainSpec, phase: str, r: int, *, rank: int = 0, world: int = 1,
              wrap: Optional[Callable] = None, report: Optional[Callable] = None,
              show_progress: bool = True) -> dict:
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

    Returns
    -------
    dict : the last epoch's record
    """
    cfg = spec.cfg
    store = SceneStore(spec.store, create=False)
    run_dir = Path(spec.run_dir)
    h = training_hash(spec)
    ck = latest_checkpoint(run_dir)
    state = load_checkpoint(ck, expected_hash=h) if ck else None
    model = build_model(spec)
    epochs = _phase_epochs(spec, phase, r)
    start = 0
    same_phase = state is not None and state["phase"] == phase and state["round"] == r
    if state is not None:
        model.load_state_dict(state["model"])
    net = wrap(model) if wrap is not None else model
    base = model
    p_cfg = cfg.distill if phase == "distill" else cfg.segment
    # Equal global batch: each rank takes its share of the configured batch size.
    batch = max(1, p_cfg.batch_size // world)
    lr = p_cfg.lr
    centroids = None
    class_weights = None
    train_c = phase == "segment" and cfg.segment.train_centroids
    if phase == "segment":
        labels, centroids, _ = load_pseudo_labels(run_dir, r)
        if cfg.segment.class_balance > 0:
            # Counted over the whole split (not this rank's shard): every rank weighs alike.
            lab = np.concatenate([labels[n] for n in spec.names])
            counts = np.bincount(lab[lab >= 0], minlength=len(centroids))
            class_weights = balanced_class_weights(counts, cfg.segment.class_balance)
        if train_c:
            # The authors' classifier: initialised from the round's unit centroids, trained
            # with the network; a resumed round continues from the raw weights it saved.
            init = (state["centroid_weights"] if same_phase
                    else F.normalize(torch.as_tensor(np.asarray(centroids, np.float32)), dim=1))
            device = next(model.parameters()).device
            centroids = torch.nn.Parameter(
                torch.as_tensor(init, dtype=torch.float32).clone().to(device))
    opt = make_adam(list(net.parameters()) + ([centroids] if train_c else []), lr)
    shard = _shard(spec.names, rank, world)
    sched = None
    if phase == "distill" or cfg.segment.schedule == "poly":
        max_iter = epochs * -(-len(shard) // batch)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, poly_lambda(max_iter, cfg.distill.poly_power))
    if same_phase:
        start = int(state["epoch"])
        opt.load_state_dict(state["optimizer"])
        if sched is not None and state.get("scheduler") is not None:
            sched.load_state_dict(state["scheduler"])
    history = list(state.get("history", [])) if state else []

    def unit_centroids():
        if centroids is None:
            return None
        if train_c:
            return F.normalize(centroids.detach(), dim=1).cpu().numpy()
        return np.asarray(centroids)

    def on_epoch(rec):
        rec = {"phase": phase, "round": r, **rec}
        history.append(rec)
        if rank == 0:
            save_checkpoint(run_dir, {
                "phase": phase, "round": r, "epoch": rec["epoch"], "config_hash": h,
                "model": base.state_dict(), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict() if sched is not None else None,
                "centroids": unit_centroids(),
                # Raw trained classifier weights (their scale matters to Adam on resume).
                "centroid_weights": centroids.detach().cpu().clone() if train_c else None,
                "pseudo_version": r, "history": history,
                "torch_rng": torch.get_rng_state(),
                # Enough to rebuild the network and its classifier without the run folder.
                "config": config_to_dict(cfg), "model_planes": list(spec.model_planes),
                "grouper": spec.grouper,
                "class_names": SceneStore(spec.store, create=False).attrs.get("class_names"),
            })
            _write_history(run_dir, history)
            _tensorboard(run_dir, rec, len(history))
        if report is not None:
            report(rec)

    if start >= epochs:
        return history[-1] if history else {}
    seed = derive_seed(cfg.seed, phase, r)
    if phase == "distill":
        items = load_distill_items(store, shard)
        distill(net, items, epochs=epochs, batch_size=batch, lr=lr, power=cfg.distill.poly_power,
                voxel_size=cfg.distill.voxel_size, augmentation=_augmentation(spec, phase),
                input_mode=cfg.distill.input, random_state=seed, start_epoch=start,
                optimizer=opt, scheduler=sched, callback=on_epoch,
                show_progress=show_progress and rank == 0)
    else:
        items = load_segment_items(store, shard, labels)
        train_segmentation(net, items, centroids, epochs=epochs, batch_size=batch, lr=lr,
                           scale=cfg.segment.logit_scale, schedule=cfg.segment.schedule,
                           train_centroids=train_c, class_weights=class_weights,
                           voxel_size=cfg.distill.voxel_size,
                           augmentation=_augmentation(spec, phase), input_mode=cfg.distill.input,
                           random_state=seed, start_epoch=start, optimizer=opt,
                           scheduler=sched, callback=on_epoch, tag=f"segment-r{r}",
                           show_progress=show_progress and rank == 0)
    return history[-1] if history else {}


def _tensorboard(run_dir: Path, rec: dict, step: int) -> None:
    """Append the epoch's scalars to TensorBoard event files in ``run_dir/tensorboard``
    (``tensorboard --logdir RUN_DIR/tensorboard``); ``step`` counts epochs over all phases."""
    from tensorboardX import SummaryWriter

    with SummaryWriter(str(run_dir / "tensorboard"), flush_secs=1) as w:
        tag = "distill" if rec["phase"] == "distill" else "segment"
        w.add_scalar(f"{tag}/loss", rec["loss"], step)
        w.add_scalar(f"{tag}/lr", rec["lr"], step)
        w.add_scalar(f"{tag}/epoch_seconds", rec["seconds"], step)
        if rec["phase"] == "segment":
            w.add_scalar("segment/round", rec["round"], step)


def _write_history(run_dir: Path, history: list) -> None:
    keys = ["phase", "round", "epoch", "loss", "lr", "seconds"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    w.writerows(history)
    atomic_write_text(run_dir / "history.csv", buf.getvalue())


def make_pseudo_labels(spec: TrainSpec, r: int, *, evaluate: bool = True) -> dict:
    """Pseudo-labels of round ``r`` from the latest checkpoint (or, without distillation and
    before any training, from the projected 2D features); written to ``pseudo_r{r}.npz``.

    Returns
    -------
    info : dict
        ``n_superpoints``, grouping info and, when ``evaluate`` and the scenes have labels,
        ``metrics`` of the pseudo-labels against them (Hungarian-matched).
    """
    from logosp.pipeline.grouping import (build_superpoint_table, group_superpoints,
                                          pool_superpoint_features)
    from logosp.superpoints import grow_superpoints

    cfg = spec.cfg
    store = SceneStore(spec.store, create=False)
    run_dir = Path(spec.run_dir)
    ck = latest_checkpoint(run_dir)
    model = None
    if ck is not None:
        state = load_checkpoint(ck, expected_hash=training_hash(spec))
        model = build_model(spec)
        model.load_state_dict(state["model"])
    elif spec.distill:
        raise InputError(f"{run_dir}: no checkpoint to make round {r}'s pseudo-labels from; "
                         "run distillation first")
    m_r = round_schedule(cfg)[r][0]
    per_scene, point_ids = [], []
    for n in spec.names:
        s = store.load(n, frames=False)
        if model is not None:
            feats = point_features(model, s.xyz, s.rgb, voxel_size=cfg.distill.voxel_size,
                                   input_mode=cfg.distill.input)
            mask = np.ones(s.n_points, bool)
        else:
            feats = store.load_array(n, "features").astype(np.float32)
            mask = store.load_array(n, "feature_mask").astype(bool)
        ids0 = store.load_array(n, "superpoints")
        ids = (grow_superpoints(ids0, feats * mask[:, None], m_r,
                                random_state=derive_seed(cfg.seed, "grow", r, n))
               if cfg.growing.grow else ids0)
        per_scene.append(pool_superpoint_features(ids, feats, mask))
        point_ids.append(ids)
    table = build_superpoint_table(per_scene, spec.names)
    sp_labels, centroids, ginfo = group_superpoints(spec.grouper, table.features, cfg.grouper)
    labels, offsets = [], [0]
    for i, n in enumerate(spec.names):
        rows = table.rows_of(i)
        lab = np.full(per_scene[i][0].shape[0], -1, np.int64)
        lab[table.local_id[rows]] = sp_labels[rows]
        ids = point_ids[i]
        pl = np.where(ids >= 0, lab[np.maximum(ids, 0)], -1)
        labels.append(pl)
        offsets.append(offsets[-1] + pl.shape[0])
    info = {"round": r, "n_superpoints_per_scene": m_r, "n_superpoints": len(table),
            "grouping": ginfo}
    if evaluate:
        gts = [store.load(n, frames=False).labels for n in spec.names]
        if all(g is not None for g in gts):
            pred = np.concatenate(labels)
            gt = np.concatenate(gts)
            names = store.attrs.get("class_names")
            m = segmentation_metrics(pred, gt, cfg.grouper.n_classes, class_names=names)
            info["metrics"] = {k: m[k] for k in ("OA", "mAcc", "mIoU", "per_class_iou")}
            info["labelled_share"] = float((pred >= 0).mean())
    with atomic_path(pseudo_label_path(run_dir, r)) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, names=np.array(list(spec.names)), offsets=np.array(offsets),
                     labels=np.concatenate(labels), centroids=centroids,
                     info=np.array(json.dumps(info)))
    return info


def check_spec(spec: TrainSpec) -> None:
    """Fail before any work on a bad configuration or missing inputs."""
    spec.cfg.validate()
    if not spec.names:
        raise ConfigError("training split: empty; nothing to train on")
    store = SceneStore(spec.store, create=False)
    attrs = store.attrs
    if attrs.get("class_names") and len(attrs["class_names"]) != spec.cfg.grouper.n_classes:
        raise ConfigError(f"{spec.cfg.preset}: grouper.n_classes={spec.cfg.grouper.n_classes} "
                          f"but the store's dataset has {len(attrs['class_names'])} classes")
    for n in spec.names:
        if not store.has(n):
            raise InputError(f"{store.path}: scene {n!r} of the training split is not in the store")
        for key in ("features", "feature_mask", "superpoints"):
            if not store.has_array(n, key):
                raise InputError(f"{store.path}: scene {n!r} has no {key!r}; run the "
                                 f"{'features' if 'feature' in key else 'superpoints'} stage first")
    ck = latest_checkpoint(spec.run_dir)
    if ck is not None:
        load_checkpoint(ck, expected_hash=training_hash(spec))
