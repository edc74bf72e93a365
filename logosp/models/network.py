"""The network factory and per-point inference: what training and evaluation share.

:func:`make_network` builds the authors' Res16FPN18 with seeded weights;
:func:`network_inputs` turns points into the network's input channels; and
:func:`point_features` runs a network on one scene and reads each point's feature from its
voxel. Training (:mod:`logosp.training`) and evaluation (:mod:`logosp.evaluation`) both use
them, so they live below both.
"""

from __future__ import annotations

import numpy as np
import torch

from logosp.exceptions import InputError
from logosp.models.res16fpn import Res16FPN18
from logosp.models.voxelize import voxelize_scenes
from logosp.utils.random import derive_seed

__all__ = ["INPUT_MODES", "make_network", "network_inputs", "point_features"]

#: Network inputs: ``rgb / 255 - 0.5`` (indoor) or the point coordinates (nuScenes).
INPUT_MODES = ("rgb", "xyz")


def make_network(planes=(32, 64, 128, 256), seed: int = 0) -> torch.nn.Module:
    """The authors' Res16FPN18 (3 input channels, 384-d output) with stage widths ``planes``.

    Parameters
    ----------
    planes : tuple of 4 ints, default=(32, 64, 128, 256)
        Widths of the four stages (the authors' values by default).
    seed : int, default=0
        Draws the initial weights (through torch's generator, seeded from
        ``derive_seed(seed, "model-init")``).

    Returns
    -------
    Res16FPN18
    """
    torch.manual_seed(derive_seed(seed, "model-init"))
    return Res16FPN18(in_channels=3, out_channels=384, planes=tuple(planes))


def network_inputs(xyz: np.ndarray, rgb: np.ndarray | None, input_mode: str = "rgb") -> np.ndarray:
    """Per-point network input: ``rgb / 255 - 0.5`` indoors, the (augmented) ``xyz`` outdoors.

    Returns
    -------
    ndarray of shape (n_points, 3), dtype float32
    """
    if input_mode == "rgb":
        if rgb is None:
            raise InputError("rgb: input_mode='rgb' needs colours; pass rgb or use input_mode='xyz'")
        return np.asarray(rgb, dtype=np.float32) / 255.0 - 0.5
    if input_mode == "xyz":
        return np.asarray(xyz, dtype=np.float32)
    raise InputError(f"input_mode: expected one of {INPUT_MODES}, got {input_mode!r}")


@torch.no_grad()
def point_features(
    model: torch.nn.Module,
    xyz,
    rgb=None,
    *,
    voxel_size: float = 0.05,
    input_mode: str = "rgb",
) -> np.ndarray:
    """Per-point network features of one scene (evaluation mode, no augmentation).

    The scene is re-centred in x and y (as in training), voxelised, run through ``model`` in
    eval mode (batch-norm running statistics) and every point reads its voxel's row. The
    model's train/eval mode is restored afterwards.

    Parameters
    ----------
    model : torch.nn.Module
        Stride-1 :class:`~logosp.models.SparseTensor` to per-voxel features.
    xyz : ndarray of shape (n_points, 3), floating dtype
    rgb : ndarray of shape (n_points, 3), dtype uint8, optional
        Needed for ``input_mode="rgb"``.
    voxel_size : float, default=0.05
    input_mode : {"rgb", "xyz"}, default="rgb"

    Returns
    -------
    ndarray of shape (n_points, n_features), dtype float32
    """
    if input_mode not in INPUT_MODES:
        raise InputError(f"input_mode: expected one of {INPUT_MODES}, got {input_mode!r}")
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or not np.issubdtype(xyz.dtype, np.floating) or len(xyz) == 0:
        raise InputError(f"xyz: expected a non-empty float array of shape (n_points, 3), got {xyz.dtype} {xyz.shape}")
    if rgb is not None and np.asarray(rgb).shape != xyz.shape:
        raise InputError(f"rgb: expected shape {xyz.shape}, got {np.asarray(rgb).shape}")
    device = next(model.parameters()).device
    centred = np.asarray(xyz, dtype=np.float32).copy()
    centred[:, :2] -= centred[:, :2].mean(0)
    vox = voxelize_scenes([centred], voxel_size, device=device)
    x = torch.from_numpy(network_inputs(centred, rgb, input_mode)).to(vox.coords.device)
    inputs = vox.sparse_tensor(vox.mean(x))
    was_training = model.training
    model.eval()
    try:
        out = model(inputs)
    finally:
        model.train(was_training)
    return vox.to_points(out).float().cpu().numpy()
