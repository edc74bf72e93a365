"""Segmentation training on pseudo-labels (DESIGN.md §2, step 6).

The network (initialised from the distilled one) is trained with cross-entropy on *cosine
logits* against the class centroids of the grouping step: ``logits = scale * cos(f, c_k)``,
scale 5 on ScanNet, 3 on S3DIS and nuScenes; points labelled ``-1`` are ignored.

Paper vs authors' code (``train_Seg_ScanNet.py``):

- paper: fixed centroids, Adam lr 1e-4 constant, batch 8, 200 epochs;
- code: the centroid classifier is *trained* with the network (its weights are re-enabled for
  gradients and added to the optimiser), PolyLR (power 0.9), batch 10, seed 2022, elastic
  distortion on ScanNet (:data:`~logosp.training.augment.ELASTIC_INDOOR`).

Both are selectable (``train_centroids``, ``schedule``). Neither weighs classes; optional
``class_weights`` (:func:`balanced_class_weights`, config ``segment.class_balance``) make the
loss a class-weighted mean, which the embedded demo uses. Either way the loss is exact over
points, computed at the voxels from per-voxel label counts (points of a voxel share its
prediction): ``sum_p CE(z_v(p), y_p) = sum_v [n_v * logsumexp(z_v) - sum_k n_vk * z_vk]``
(with weights, ``n_vk`` becomes ``w_k n_vk``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from logosp.exceptions import InputError
from logosp.models.res16fpn import Res16FPN18
from logosp.training._loop import (
    base_seed,
    check_training_args,
    make_adam,
    poly_scheduler,
    run_epochs,
)
from logosp.training.augment import DEFAULT_AUGMENTATION, Augmentation
from logosp.models.network import point_features
from logosp.training.distill import (VoxelBatch, augment_and_voxelize, check_batch_items,
                                     check_item_points)

__all__ = [
    "SegmentBatch",
    "SegmentItem",
    "SegmentResult",
    "balanced_class_weights",
    "cosine_logits",
    "logit_loss",
    "point_features",
    "prepare_segment_batch",
    "segmentation_loss",
    "train_segmentation",
]

_SCHEDULES = ("constant", "poly")


@dataclass(frozen=True, eq=False)
class SegmentItem:
    """One training scene with per-point pseudo-labels.

    Parameters
    ----------
    xyz : ndarray of shape (n_points, 3), dtype float32
    labels : ndarray of shape (n_points,), integer dtype
        Pseudo-label of each point in ``0 .. n_classes-1``, ``-1`` to ignore (no or dropped
        superpoint, unannotated, clutter, beyond range).
    rgb : ndarray of shape (n_points, 3), dtype uint8, optional
        Needed for ``input_mode="rgb"``.
    name : str, default=""
    """

    xyz: np.ndarray
    labels: np.ndarray
    rgb: np.ndarray | None = None
    name: str = ""

    def __post_init__(self):
        who, n = check_item_points(self)
        lab = np.asarray(self.labels)
        if lab.shape != (n,) or not np.issubdtype(lab.dtype, np.integer):
            raise InputError(f"{who}: labels must be an integer array of shape ({n},), got {lab.dtype} {lab.shape}")
        if lab.size and lab.min() < -1:
            raise InputError(f"{who}: labels must be >= -1 (-1 = ignore), got {int(lab.min())}")


@dataclass(frozen=True, eq=False)
class SegmentBatch(VoxelBatch):
    """A :class:`~logosp.training.distill.VoxelBatch` with per-voxel label counts.

    Attributes
    ----------
    label_counts : Tensor of shape (n_voxels, n_classes), dtype float32
        Number of points of each class in each voxel (ignored points not counted).
    n_labelled : int
    """

    label_counts: torch.Tensor
    n_labelled: int


@dataclass(frozen=True, eq=False)
class SegmentResult:
    """What :func:`segment` returns: per-epoch records and the (possibly trained) centroids."""

    history: list
    centroids: torch.Tensor


def cosine_logits(feats: torch.Tensor, centroids: torch.Tensor, scale: float = 5.0) -> torch.Tensor:
    """``scale * cos(f_i, c_k)`` for every row and centroid.

    Parameters
    ----------
    feats : Tensor of shape (n, n_features)
    centroids : Tensor of shape (n_classes, n_features)
    scale : float, default=5.0
        ScanNet 5, S3DIS and nuScenes 3.

    Returns
    -------
    Tensor of shape (n, n_classes)
    """
    if feats.ndim != 2 or centroids.ndim != 2 or feats.shape[1] != centroids.shape[1]:
        raise InputError(
            f"feats, centroids: expected (n, D) and (n_classes, D) with the same D, got {tuple(feats.shape)} "
            f"and {tuple(centroids.shape)}"
        )
    # (f . c_hat) / |f| equals F.normalize(f) @ c_hat.T but divides the (n, n_classes)
    # product instead of the (n, D) features: forward + backward on 34k x 384 on one CPU core
    # 0.29 s -> 0.12 s (Res16FPN18 avoids even that, see its ``cosine_to``).
    norm = torch.linalg.vector_norm(feats, dim=1, keepdim=True).clamp_min(1e-12)
    return (scale * (feats @ F.normalize(centroids, dim=1).t())) / norm


def balanced_class_weights(counts, power: float = 0.5) -> np.ndarray:
    """Per-class loss weights ``w_k ∝ n_k ** -power`` from pseudo-label counts.

    Normalised so the mean weight per labelled point is 1 (``sum_k n_k w_k = sum_k n_k``);
    a class without points gets weight 0. ``power=0`` gives all-ones (plain cross-entropy),
    ``power=1`` inverse frequency. Counts are taken over the whole training split, not a
    worker's shard, so every worker weighs a class the same.

    Parameters
    ----------
    counts : array-like of shape (n_classes,), non-negative
        Points per pseudo-class.
    power : float, default=0.5
        Exponent, >= 0.

    Returns
    -------
    ndarray of shape (n_classes,), dtype float32

    Examples
    --------
    >>> [round(float(w), 3) for w in balanced_class_weights([300, 100, 0], power=1.0)]
    [0.667, 2.0, 0.0]
    """
    n = np.asarray(counts, dtype=np.float64)
    if n.ndim != 1 or n.size == 0 or not np.all(np.isfinite(n)) or np.any(n < 0):
        raise InputError(f"counts: expected a 1-d array of non-negative counts, got {n.shape} {n[:5]}")
    if not (isinstance(power, (int, float)) and np.isfinite(power) and power >= 0):
        raise InputError(f"power: expected a float >= 0, got {power!r}")
    if n.sum() == 0:
        raise InputError("counts: no labelled point in any class; nothing to weigh")
    w = np.zeros_like(n)
    has = n > 0
    w[has] = n[has] ** -float(power)
    w *= n.sum() / float((n * w).sum())
    return w.astype(np.float32)


def prepare_segment_batch(
    items: Sequence[SegmentItem],
    n_classes: int,
    *,
    voxel_size: float = 0.05,
    augmentation: Augmentation | None = DEFAULT_AUGMENTATION,
    input_mode: str = "rgb",
    random_state=None,
    device=None,
) -> SegmentBatch:
    """Augment, voxelise and batch scenes for one segmentation step.

    Parameters
    ----------
    items : sequence of SegmentItem
    n_classes : int
        Number of pseudo-classes; every label must be below it.
    voxel_size, augmentation, input_mode, random_state, device
        As :func:`~logosp.training.prepare_distill_batch`.

    Returns
    -------
    SegmentBatch
    """
    check_batch_items(items, SegmentItem)
    for it in items:
        lab = np.asarray(it.labels)
        if lab.size and lab.max() >= n_classes:
            raise InputError(
                f"labels: scene {it.name!r} has label {int(lab.max())} but there are only {n_classes} centroids"
            )
    vox, inputs = augment_and_voxelize(
        items, voxel_size=voxel_size, augmentation=augmentation, input_mode=input_mode,
        random_state=random_state, device=device,
    )
    dev = vox.coords.device
    y = torch.from_numpy(np.concatenate([np.asarray(it.labels, dtype=np.int64) for it in items])).to(dev)
    keep = y >= 0
    flat = vox.point_to_voxel[keep] * n_classes + y[keep]
    counts = torch.bincount(flat, minlength=vox.n_voxels * n_classes).reshape(vox.n_voxels, n_classes)
    return SegmentBatch(vox, inputs, counts.to(torch.float32), int(keep.sum()))


def segmentation_loss(
    voxel_feats: torch.Tensor, batch: SegmentBatch, centroids: torch.Tensor, *, scale: float = 5.0,
    class_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean cross-entropy over labelled points of the cosine logits (exact, at the voxels).

    Parameters
    ----------
    voxel_feats : Tensor of shape (n_voxels, n_features)
    batch : SegmentBatch
    centroids : Tensor of shape (n_classes, n_features)
    scale : float, default=5.0
    class_weights : Tensor of shape (n_classes,), optional
        As :func:`logit_loss`.

    Returns
    -------
    Tensor, scalar; 0 when no point of the batch is labelled.
    """
    if voxel_feats.shape[0] != batch.label_counts.shape[0]:
        raise InputError(f"voxel_feats: expected {batch.label_counts.shape[0]} rows (one per voxel), got {voxel_feats.shape[0]}")
    if centroids.shape[0] != batch.label_counts.shape[1]:
        raise InputError(f"centroids: expected {batch.label_counts.shape[1]} rows (classes), got {centroids.shape[0]}")
    if batch.n_labelled == 0:
        return voxel_feats.sum() * 0.0
    return logit_loss(cosine_logits(voxel_feats, centroids, scale), batch, class_weights)


def logit_loss(logits: torch.Tensor, batch: SegmentBatch,
               class_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean cross-entropy over labelled points of per-voxel logits (exact, at the voxels).

    Parameters
    ----------
    logits : Tensor of shape (n_voxels, n_classes)
        E.g. ``Res16FPN18(inputs, cosine_to=centroids, scale=s)``.
    batch : SegmentBatch
    class_weights : Tensor of shape (n_classes,), optional
        Per-class weights (:func:`balanced_class_weights`); the loss is then the weighted
        mean, ``sum_p w_{y_p} CE_p / sum_p w_{y_p}``, as ``F.cross_entropy(weight=...)``.

    Returns
    -------
    Tensor, scalar; 0 when no point of the batch is labelled.
    """
    if tuple(logits.shape) != tuple(batch.label_counts.shape):
        raise InputError(f"logits: expected shape {tuple(batch.label_counts.shape)} (voxels x classes), got "
                         f"{tuple(logits.shape)}")
    if batch.n_labelled == 0:
        return logits.sum() * 0.0
    n = batch.label_counts
    if class_weights is not None:
        if tuple(class_weights.shape) != (n.shape[1],):
            raise InputError(f"class_weights: expected shape ({n.shape[1]},), got {tuple(class_weights.shape)}")
        n = n * class_weights.to(n)[None, :]
        denom = n.sum()
        if not denom > 0:  # every labelled point of this batch in a weight-0 class
            return logits.sum() * 0.0
    else:
        denom = batch.n_labelled
    total = (n.sum(1) * torch.logsumexp(logits, dim=1)).sum() - (n * logits).sum()
    return total / denom


def _check_segment_args(tag, schedule, scale) -> None:
    """Segmentation's own arguments (the loop's are :func:`check_training_args`')."""
    if not isinstance(tag, str) or not tag:
        raise InputError(f"tag: expected a non-empty str, got {tag!r}")
    if schedule not in _SCHEDULES:
        raise InputError(f"schedule: expected one of {_SCHEDULES}, got {schedule!r}")
    if not (isinstance(scale, (int, float)) and scale > 0):
        raise InputError(f"scale: expected a positive float, got {scale!r}")


def _classifier(centroids, train_centroids: bool, device) -> torch.Tensor:
    """The unit class centroids on ``device``: a new Parameter when they are trained, or the
    caller's own Parameter (a resumed round, already in its optimiser), trained in place."""
    c = torch.as_tensor(np.asarray(centroids) if not isinstance(centroids, torch.Tensor) else centroids)
    if c.ndim != 2 or c.shape[0] < 2 or not c.dtype.is_floating_point or not bool(torch.isfinite(c).all()):
        raise InputError(f"centroids: expected a finite float array of shape (n_classes >= 2, n_features), got {tuple(c.shape)}")
    if train_centroids and isinstance(centroids, torch.nn.Parameter):
        if centroids.device != device or centroids.dtype != torch.float32:
            raise InputError(f"centroids: a Parameter to train must be float32 on {device}, got "
                             f"{centroids.dtype} on {centroids.device}")
        return centroids
    c = F.normalize(c.detach().to(device=device, dtype=torch.float32).clone(), dim=1)
    return torch.nn.Parameter(c) if train_centroids else c


def _loss_weights(class_weights, n_classes: int, device):
    """``class_weights`` as a checked float32 tensor on ``device`` (None: unweighted)."""
    if class_weights is None:
        return None
    w = torch.as_tensor(np.asarray(class_weights, dtype=np.float32)).to(device)
    if tuple(w.shape) != (n_classes,) or not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
        raise InputError(f"class_weights: expected {n_classes} finite non-negative weights (one per "
                         f"centroid), got shape {tuple(w.shape)}")
    return w


def _centroid_grad_sync(c: torch.Tensor):
    """Under DDP with several ranks, a hook averaging the trained centroids' gradient over
    the ranks after each backward (None otherwise)."""
    dist = torch.distributed
    if not (dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
        return None
    world = dist.get_world_size()

    def sync():
        # DDP averages the model's gradients, not this tensor's: average it the same way,
        # so every rank keeps the same classifier. Every rank calls the collective every
        # step (a zero gradient where a batch had no labelled point), so none waits alone.
        if c.grad is None:
            c.grad = torch.zeros_like(c)
        dist.all_reduce(c.grad)
        c.grad.div_(world)

    return sync


def train_segmentation(
    model: torch.nn.Module,
    scenes: Sequence[SegmentItem],
    centroids,
    *,
    epochs: int = 200,
    batch_size: int = 8,
    lr: float = 1e-4,
    scale: float = 5.0,
    schedule: str = "constant",
    power: float = 0.9,
    train_centroids: bool = False,
    class_weights=None,
    voxel_size: float = 0.05,
    augmentation: Augmentation | None = DEFAULT_AUGMENTATION,
    input_mode: str = "rgb",
    random_state=None,
    start_epoch: int = 0,
    end_epoch: int | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler=None,
    callback: Callable[[dict], None] | None = None,
    tag: str = "segment",
    show_progress: bool = True,
) -> SegmentResult:
    """Train ``model`` on pseudo-labels with cosine logits against the class centroids.

    Parameters
    ----------
    model : torch.nn.Module
        Stride-1 :class:`SparseTensor` to per-voxel features (width ``n_features``).
    scenes : sequence of SegmentItem
    centroids : array-like of shape (n_classes, n_features)
        Class centroids of the grouping step (normalised here).
    epochs : int, default=200
    batch_size : int, default=8
        Paper 8; authors' ScanNet script 10.
    lr : float, default=1e-4
    scale : float, default=5.0
        Logit scale: ScanNet 5, S3DIS and nuScenes 3.
    schedule : {"constant", "poly"}, default="constant"
        Paper: constant; authors' code: PolyLR over ``epochs`` (power ``power``).
    power : float, default=0.9
    train_centroids : bool, default=False
        Paper: fixed. The authors' code trains them with the network. A
        ``torch.nn.Parameter`` passed as ``centroids`` is trained in place (it must then be in
        the given ``optimizer``); any other array is normalised and copied into a new one.
    class_weights : array-like of shape (n_classes,), optional
        Per-class loss weights (e.g. :func:`balanced_class_weights` of the pseudo-label
        counts); default: every labelled point weighs the same (paper and authors' code).
    voxel_size, augmentation, input_mode, random_state
        As :func:`~logosp.training.distill` (pass ``Augmentation(elastic=ELASTIC_INDOOR)``
        for the authors' ScanNet setting).
    start_epoch, end_epoch, optimizer, scheduler, callback, show_progress
        As :func:`~logosp.training.distill`; a given ``optimizer`` must already hold the
        centroids when ``train_centroids`` is True.
    tag : str, default="segment"
        Names the random streams (epoch ``e`` draws from ``(seed, tag, e)``) and the progress
        bar; give each round its own (e.g. ``"segment-r2"``).

    Returns
    -------
    SegmentResult
        ``history`` (one record per epoch) and ``centroids`` (normalised; trained if asked).
    """
    check_training_args(scenes, epochs=epochs, batch_size=batch_size, lr=lr, start_epoch=start_epoch,
                        end_epoch=end_epoch, input_mode=input_mode, augmentation=augmentation)
    _check_segment_args(tag, schedule, scale)
    device = next(model.parameters()).device
    c = _classifier(centroids, train_centroids, device)
    n_classes = c.shape[0]
    w = _loss_weights(class_weights, n_classes, device)
    seed = base_seed(random_state)
    if optimizer is None:
        params = list(model.parameters()) + ([c] if train_centroids else [])
        optimizer = make_adam(params, lr)
    if scheduler is None and schedule == "poly":
        scheduler = poly_scheduler(optimizer, epochs=epochs, n_scenes=len(scenes),
                                   batch_size=batch_size, power=power)
    # Res16FPN18 (also inside a DDP wrapper) computes the cosine logits in its hidden width:
    # the same values without the 384-d output, so a faster step (benchmarks/README.md).
    fused = isinstance(getattr(model, "module", model), Res16FPN18)
    sync = _centroid_grad_sync(c) if train_centroids else None

    def step(items, rng):
        batch = prepare_segment_batch(
            items, n_classes, voxel_size=voxel_size, augmentation=augmentation, input_mode=input_mode,
            random_state=rng, device=device,
        )
        if fused:
            return logit_loss(model(batch.inputs, cosine_to=c, scale=scale), batch, w)
        return segmentation_loss(model(batch.inputs), batch, c, scale=scale, class_weights=w)

    history = run_epochs(
        model, scenes, step, optimizer, scheduler, epochs=epochs, batch_size=batch_size, seed=seed, tag=tag,
        start_epoch=start_epoch, end_epoch=end_epoch, callback=callback, show_progress=show_progress,
        after_backward=sync,
    )
    return SegmentResult(history, F.normalize(c.detach(), dim=1))
