"""Distillation of projected 2D features into the sparse 3D network (DESIGN.md §2, step 2).

The network regresses, for every point that some frame sees, the DINOv2 feature projected onto
it, with the loss ``1 - cos(f, f_bar)`` averaged over those points; Adam at lr 1e-3 and the
authors' PolyLR (power 0.9, stepped every iteration).

The loss is computed at the voxels, exactly: a point's prediction is its voxel's, so
``sum_p cos(f_v(p), t_p) = sum_v f_v/|f_v| . sum_{p in v} t_p/|t_p|``. Summing the unit targets
per voxel once per batch avoids gathering a 384-d prediction per point and its backward.

Paper vs authors' code: paper 200 epochs, batch 8; their ScanNet script 300 epochs, batch 8,
seed 2022, no elastic distortion during distillation (see :mod:`logosp.training.augment`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from logosp.exceptions import InputError
from logosp.models.network import network_inputs
from logosp.models.res16fpn import Res16FPN18
from logosp.models.sparse import SparseTensor
from logosp.models.voxelize import Voxelization, voxelize_scenes
from logosp.training._loop import (
    base_seed,
    check_training_args,
    make_adam,
    poly_scheduler,
    run_epochs,
)
from logosp.training.augment import DEFAULT_AUGMENTATION, Augmentation, augment_points

__all__ = [
    "DistillBatch",
    "DistillItem",
    "cosine_loss",
    "distill",
    "distillation_loss",
    "network_inputs",
    "prepare_distill_batch",
]


def check_item_points(item) -> tuple[str, int]:
    """Check a training scene's ``xyz`` (non-empty float (n, 3)) and optional ``rgb``
    ((n, 3)); returns how messages name the item and ``n``. Shared by distillation and
    segmentation items."""
    kind = type(item).__name__
    who = f"{kind} {item.name!r}" if item.name else kind
    xyz = np.asarray(item.xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or not np.issubdtype(xyz.dtype, np.floating) or len(xyz) == 0:
        raise InputError(f"{who}: xyz must be a non-empty float array of shape (n_points, 3), got {xyz.dtype} {xyz.shape}")
    n = len(xyz)
    if item.rgb is not None and np.asarray(item.rgb).shape != (n, 3):
        raise InputError(f"{who}: rgb must have shape ({n}, 3), got {np.asarray(item.rgb).shape}")
    return who, n


@dataclass(frozen=True, eq=False)
class DistillItem:
    """One training scene for distillation.

    Parameters
    ----------
    xyz : ndarray of shape (n_points, 3), dtype float32
        Positions in metres.
    target : ndarray of shape (n_points, n_features), floating dtype (float16 is fine)
        Projected 2D feature of each point (rows without a view are ignored).
    has_view : ndarray of shape (n_points,), dtype bool
        True where at least one frame saw the point.
    rgb : ndarray of shape (n_points, 3), dtype uint8, optional
        Colours; needed for ``input_mode="rgb"``.
    name : str, default=""
        Used in error messages.
    """

    xyz: np.ndarray
    target: np.ndarray
    has_view: np.ndarray
    rgb: np.ndarray | None = None
    name: str = ""

    def __post_init__(self):
        who, n = check_item_points(self)
        t = np.asarray(self.target)
        if t.ndim != 2 or t.shape[0] != n or not np.issubdtype(t.dtype, np.floating):
            raise InputError(f"{who}: target must be a float array of shape ({n}, n_features), got {t.dtype} {t.shape}")
        hv = np.asarray(self.has_view)
        if hv.shape != (n,) or hv.dtype != np.bool_:
            raise InputError(f"{who}: has_view must be a bool array of shape ({n},), got {hv.dtype} {hv.shape}")


@dataclass(frozen=True, eq=False)
class VoxelBatch:
    """Voxelised, augmented scenes: what :func:`augment_and_voxelize` makes of a step's
    items, for distillation and segmentation alike.

    Attributes
    ----------
    voxels : Voxelization
    inputs : SparseTensor
        Stride-1 network input (per-voxel mean of the point inputs).
    """

    voxels: Voxelization
    inputs: SparseTensor


@dataclass(frozen=True, eq=False)
class DistillBatch(VoxelBatch):
    """A :class:`VoxelBatch` with the distillation targets, ready for one step.

    Attributes
    ----------
    target_sum : Tensor of shape (n_voxels, n_features), dtype float32
        Sum over each voxel's viewed points of the unit-normalised targets.
    n_viewed : int
        Number of points with a view (the loss's denominator).
    """

    target_sum: torch.Tensor
    n_viewed: int


def check_batch_items(items: Sequence, kind: type) -> None:
    """A step's batch: at least one scene, each a ``kind`` (DistillItem or SegmentItem)."""
    if len(items) == 0:
        raise InputError("items: a batch needs at least one scene")
    for it in items:
        if not isinstance(it, kind):
            raise InputError(f"items: expected {kind.__name__} entries, got {type(it).__name__}")


def augment_and_voxelize(
    items: Sequence,
    *,
    voxel_size: float,
    augmentation: Augmentation | None,
    input_mode: str,
    random_state=None,
    device=None,
) -> tuple[Voxelization, SparseTensor]:
    """Augment each item's ``xyz`` (it needs ``xyz`` and ``rgb`` attributes), batch and voxelise.

    Returns the voxelisation and the stride-1 network input (per-voxel mean of
    :func:`network_inputs`). Shared by distillation and segmentation.
    """
    from logosp.utils import check_random_state

    rng = check_random_state(random_state)
    xyz_list, inputs = [], []
    for it in items:
        if augmentation is None:
            xyz = np.asarray(it.xyz, dtype=np.float32).copy()
            xyz[:, :2] -= xyz[:, :2].mean(0)
        else:
            xyz = augment_points(it.xyz, augmentation, rng)
        xyz_list.append(xyz)
        inputs.append(network_inputs(xyz, it.rgb, input_mode))
    vox = voxelize_scenes(xyz_list, voxel_size, device=device)
    x = torch.from_numpy(np.concatenate(inputs)).to(vox.coords.device)
    return vox, vox.sparse_tensor(vox.mean(x))


def prepare_distill_batch(
    items: Sequence[DistillItem],
    *,
    voxel_size: float = 0.05,
    augmentation: Augmentation | None = DEFAULT_AUGMENTATION,
    input_mode: str = "rgb",
    random_state=None,
    device=None,
) -> DistillBatch:
    """Augment, voxelise and batch scenes for one distillation step.

    Parameters
    ----------
    items : sequence of DistillItem
    voxel_size : float, default=0.05
        0.05 indoors, 0.15 for nuScenes.
    augmentation : Augmentation or None, default=Augmentation()
        ``None`` only re-centres x and y (evaluation).
    input_mode : {"rgb", "xyz"}, default="rgb"
    random_state : None, int or numpy Generator
    device : torch.device or str, optional

    Returns
    -------
    DistillBatch
    """
    check_batch_items(items, DistillItem)
    dims = {np.asarray(it.target).shape[1] for it in items}
    if len(dims) != 1:
        raise InputError(f"items: all targets must have the same width, got {sorted(dims)}")
    vox, inputs = augment_and_voxelize(
        items, voxel_size=voxel_size, augmentation=augmentation, input_mode=input_mode,
        random_state=random_state, device=device,
    )
    dev = vox.coords.device
    hv = torch.from_numpy(np.concatenate([np.asarray(it.has_view) for it in items])).to(dev)
    n_viewed = int(hv.sum())
    target_sum = torch.zeros(vox.n_voxels, dims.pop(), dtype=torch.float32, device=dev)
    start = 0
    for it in items:
        with warnings.catch_warnings():
            # Targets are often read-only memory maps of the store; they are only read here
            # (copied to float32 piece by piece), never written.
            warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
            t_item = torch.from_numpy(np.asarray(it.target))
        _add_unit_targets(target_sum, t_item, hv[start:start + len(t_item)],
                          vox.point_to_voxel[start:start + len(t_item)])
        start += len(t_item)
    return DistillBatch(vox, inputs, target_sum, n_viewed)


# Points per piece of :func:`_add_unit_targets`: 8192 x 384 float32 is 12 MiB.
_TARGET_ROWS = 8192


def _add_unit_targets(target_sum: torch.Tensor, t: torch.Tensor, has_view: torch.Tensor,
                      point_to_voxel: torch.Tensor) -> None:
    """``target_sum[v(p)] += t_p / |t_p|`` over the viewed points, in point order.

    Widened to float32 in torch (numpy's float16 cast has no SIMD path) and in pieces of
    ``_TARGET_ROWS`` points: whole-scene float32 copies (81k x 384, 125 MB each, three of
    them) cost more in fresh pages than in arithmetic. Row-wise the same operations as on
    the whole array, added in the same order: the same values.
    """
    dev = target_sum.device
    for a in range(0, t.shape[0], _TARGET_ROWS):
        piece = t[a:a + _TARGET_ROWS].to(device=dev, dtype=torch.float32)
        unit = F.normalize(piece, dim=1).mul_(has_view[a:a + _TARGET_ROWS, None].to(piece.dtype))
        target_sum.index_add_(0, point_to_voxel[a:a + _TARGET_ROWS], unit)


def distillation_loss(voxel_feats: torch.Tensor, batch: DistillBatch) -> torch.Tensor:
    """Mean over viewed points of ``1 - cos(f, f_bar)``, computed exactly at the voxels.

    Parameters
    ----------
    voxel_feats : Tensor of shape (n_voxels, n_features)
        Network output per voxel (``model(batch.inputs)``).
    batch : DistillBatch

    Returns
    -------
    Tensor, scalar; 0 when no point of the batch has a view.
    """
    if voxel_feats.shape != batch.target_sum.shape:
        raise InputError(
            f"voxel_feats: expected shape {tuple(batch.target_sum.shape)} (voxels x target width), "
            f"got {tuple(voxel_feats.shape)}"
        )
    if batch.n_viewed == 0:
        return voxel_feats.sum() * 0.0
    # sum_v (f_v . T_v) / |f_v|: one row-wise dot and one norm, no normalised (n, D) copy.
    dot = (voxel_feats * batch.target_sum).sum(1)
    norm = torch.linalg.vector_norm(voxel_feats, dim=1).clamp_min(1e-12)
    return 1.0 - (dot / norm).sum() / batch.n_viewed


def cosine_loss(dots: torch.Tensor, batch: DistillBatch) -> torch.Tensor:
    """:func:`distillation_loss` from the per-voxel ``(f_v . T_v) / |f_v|`` that
    ``Res16FPN18(inputs, dot_with=batch.target_sum)`` computes in its hidden width.

    Parameters
    ----------
    dots : Tensor of shape (n_voxels,)
    batch : DistillBatch

    Returns
    -------
    Tensor, scalar; 0 when no point of the batch has a view.
    """
    if tuple(dots.shape) != (batch.target_sum.shape[0],):
        raise InputError(f"dots: expected shape ({batch.target_sum.shape[0]},) (one per voxel), got {tuple(dots.shape)}")
    if batch.n_viewed == 0:
        return dots.sum() * 0.0
    return 1.0 - dots.sum() / batch.n_viewed


def distill(
    model: torch.nn.Module,
    scenes: Sequence[DistillItem],
    *,
    epochs: int = 200,
    batch_size: int = 8,
    lr: float = 1e-3,
    power: float = 0.9,
    voxel_size: float = 0.05,
    augmentation: Augmentation | None = DEFAULT_AUGMENTATION,
    input_mode: str = "rgb",
    random_state=None,
    start_epoch: int = 0,
    end_epoch: int | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler=None,
    callback: Callable[[dict], None] | None = None,
    show_progress: bool = True,
) -> list[dict]:
    """Train ``model`` to regress the projected 2D features (single process, plain torch).

    Parameters
    ----------
    model : torch.nn.Module
        Maps a stride-1 :class:`SparseTensor` to per-voxel features of the targets' width
        (e.g. :class:`~logosp.models.Res16FPN18`). Trained in place on its own device.
    scenes : sequence of DistillItem
        The training split (indexable; it may load items lazily in ``__getitem__``).
    epochs : int, default=200
        Paper: 200; authors' ScanNet script: 300.
    batch_size : int, default=8
        Scenes per step (paper and code: 8).
    lr : float, default=1e-3
        Adam learning rate.
    power : float, default=0.9
        PolyLR power; the schedule spans ``epochs * ceil(len(scenes) / batch_size)`` steps.
    voxel_size : float, default=0.05
    augmentation : Augmentation or None, default=Augmentation()
        The authors' distillation augmentation; ``None`` disables it.
    input_mode : {"rgb", "xyz"}, default="rgb"
        ``"xyz"`` for nuScenes.
    random_state : None, int or numpy Generator
        Seeds the per-epoch shuffles and augmentations (epoch ``e`` draws from a generator
        derived from ``(seed, e)``, so a resumed run repeats the uninterrupted one).
    start_epoch : int, default=0
        Resume: skip the first ``start_epoch`` epochs (restore ``optimizer``/``scheduler``
        states first and pass them in).
    end_epoch : int, optional
        Stop before this epoch (default: ``epochs``); the schedule still spans ``epochs``, so a
        caller can run one epoch per call and checkpoint in between.
    optimizer, scheduler : optional
        Defaults: ``Adam(model.parameters(), lr)`` (fused where supported) and the PolyLR
        ``LambdaLR``.
    callback : callable, optional
        Called after every epoch with ``{"epoch", "loss", "lr", "seconds"}``.
    show_progress : bool, default=True

    Returns
    -------
    list of dict
        One record per epoch run, as passed to ``callback``.

    Examples
    --------
    >>> import numpy as np
    >>> from logosp.models import Res16FPN18
    >>> rng = np.random.default_rng(0)
    >>> item = DistillItem(xyz=rng.random((300, 3), dtype=np.float32), target=rng.random((300, 8), dtype=np.float32),
    ...                    has_view=np.ones(300, bool), rgb=rng.integers(0, 255, (300, 3), dtype=np.uint8))
    >>> hist = distill(Res16FPN18(out_channels=8), [item], epochs=2, batch_size=1, random_state=0, show_progress=False)
    >>> [h["epoch"] for h in hist]
    [1, 2]
    """
    check_training_args(scenes, epochs=epochs, batch_size=batch_size, lr=lr, start_epoch=start_epoch,
                        end_epoch=end_epoch, input_mode=input_mode, augmentation=augmentation)
    device = next(model.parameters()).device
    seed = base_seed(random_state)
    if optimizer is None:
        optimizer = make_adam(model.parameters(), lr)
    if scheduler is None:
        scheduler = poly_scheduler(optimizer, epochs=epochs, n_scenes=len(scenes),
                                   batch_size=batch_size, power=power)

    # Res16FPN18 (also inside a DDP wrapper) computes the loss's normalised dot products in
    # its hidden width: the same loss without the 384-d output (benchmarks/README.md).
    fused = isinstance(getattr(model, "module", model), Res16FPN18)

    def step(items, rng):
        batch = prepare_distill_batch(
            items, voxel_size=voxel_size, augmentation=augmentation, input_mode=input_mode, random_state=rng,
            device=device,
        )
        if fused:
            return cosine_loss(model(batch.inputs, dot_with=batch.target_sum), batch)
        return distillation_loss(model(batch.inputs), batch)

    return run_epochs(
        model, scenes, step, optimizer, scheduler, epochs=epochs, batch_size=batch_size, seed=seed, tag="distill",
        start_epoch=start_epoch, end_epoch=end_epoch, callback=callback, show_progress=show_progress,
    )
