"""Points to voxels and back: quantisation, per-voxel means, batching of scenes.

The sparse network runs on voxels (5 cm indoors, 15 cm for nuScenes); losses, pseudo-labels and
evaluation live on points. :func:`voxelize` keeps the two maps between them: every point's voxel
(``point_to_voxel``, to read voxel outputs back at the points) and each voxel's point count (to
average point values into voxels).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from logosp.exceptions import InputError
from logosp.models.sparse import (
    _MAX_ABS_COORD,
    _MAX_BATCH,
    SparseTensor,
    _pack,
    _unpack,
)

__all__ = ["Voxelization", "voxelize", "voxelize_scenes"]

VOXEL_SIZE_INDOOR = 0.05
VOXEL_SIZE_OUTDOOR = 0.15


@dataclass(frozen=True, eq=False)
class Voxelization:
    """The voxels of one or more scenes and the maps between points and voxels.

    Attributes
    ----------
    coords : Tensor of shape (n_voxels, 4), dtype int64
        ``(batch, x, y, z)`` voxel indices ``floor(xyz / voxel_size)``, sorted by
        (batch, x, y, z), unique.
    point_to_voxel : Tensor of shape (n_points,), dtype int64
        Row of ``coords`` holding each input point.
    counts : Tensor of shape (n_voxels,), dtype int64
        Number of points in each voxel (>= 1).
    voxel_size : float
        Edge length in the units of ``xyz`` (metres).
    point_batch : Tensor of shape (n_points,), dtype int64
        Scene index of each point.
    """

    coords: torch.Tensor
    point_to_voxel: torch.Tensor
    counts: torch.Tensor
    voxel_size: float
    point_batch: torch.Tensor

    @property
    def n_voxels(self) -> int:
        return int(self.coords.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.point_to_voxel.shape[0])

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """Average per-point values over each voxel.

        Parameters
        ----------
        values : Tensor of shape (n_points, n_channels), floating dtype

        Returns
        -------
        Tensor of shape (n_voxels, n_channels), same dtype
        """
        values = _as_tensor(values, "values", self.coords.device)
        if values.ndim != 2 or values.shape[0] != self.n_points or not values.dtype.is_floating_point:
            raise InputError(
                f"values: expected a floating tensor of shape ({self.n_points}, n_channels), got "
                f"{values.dtype} {tuple(values.shape)}"
            )
        out = values.new_zeros(self.n_voxels, values.shape[1]).index_add_(0, self.point_to_voxel, values)
        return out / self.counts.to(values.dtype)[:, None]

    def to_points(self, voxel_values: torch.Tensor) -> torch.Tensor:
        """Read per-voxel values back at the points (a gather; differentiable).

        Parameters
        ----------
        voxel_values : Tensor of shape (n_voxels, ...)

        Returns
        -------
        Tensor of shape (n_points, ...)
        """
        if not isinstance(voxel_values, torch.Tensor) or voxel_values.shape[0] != self.n_voxels:
            raise InputError(
                f"voxel_values: expected a tensor with {self.n_voxels} rows (one per voxel), got "
                f"{tuple(getattr(voxel_values, 'shape', ()))}"
            )
        return voxel_values[self.point_to_voxel]

    def sparse_tensor(self, feats: torch.Tensor) -> SparseTensor:
        """A stride-1 :class:`SparseTensor` of per-voxel features on these voxels."""
        return SparseTensor(feats, self.coords)

    def to(self, device) -> Voxelization:
        return Voxelization(
            self.coords.to(device), self.point_to_voxel.to(device), self.counts.to(device), self.voxel_size,
            self.point_batch.to(device),
        )


def _as_tensor(a, name, device=None):
    if isinstance(a, np.ndarray):
        a = torch.from_numpy(np.ascontiguousarray(a))
    if not isinstance(a, torch.Tensor):
        raise InputError(f"{name}: expected a numpy array or torch tensor, got {type(a).__name__}")
    return a if device is None else a.to(device)


def voxelize(xyz, voxel_size: float, *, batch=None, device=None) -> Voxelization:
    """Quantise points into voxels of edge ``voxel_size``.

    Parameters
    ----------
    xyz : ndarray or Tensor of shape (n_points, 3), floating dtype
        Point positions (metres). Centre large scenes first: voxel indices must satisfy
        ``|floor(xyz / voxel_size)| < 32768``.
    voxel_size : float
        Edge length; the paper uses 0.05 indoors and 0.15 for nuScenes.
    batch : ndarray or Tensor of shape (n_points,), integer dtype, optional
        Scene index of each point (``0 .. 4095``); all zeros when omitted.
    device : torch.device or str, optional
        Where to build the result; defaults to the device of ``xyz``.

    Returns
    -------
    Voxelization

    Examples
    --------
    >>> import numpy as np
    >>> v = voxelize(np.array([[0.01, 0.0, 0.0], [0.02, 0.0, 0.0], [0.3, 0.0, 0.0]]), 0.05)
    >>> v.n_voxels, v.point_to_voxel.tolist(), v.counts.tolist()
    (2, [0, 0, 1], [2, 1])
    """
    xyz = _as_tensor(xyz, "xyz", device)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"xyz: expected shape (n_points, 3), got {tuple(xyz.shape)}")
    if not xyz.dtype.is_floating_point:
        raise InputError(f"xyz: expected a floating dtype, got {xyz.dtype}")
    if xyz.shape[0] == 0:
        raise InputError("xyz: no points to voxelise")
    if not bool(torch.isfinite(xyz).all()):
        raise InputError("xyz: contains NaN or infinite values; drop those points first")
    if not isinstance(voxel_size, (int, float)) or isinstance(voxel_size, bool) or not voxel_size > 0:
        raise InputError(f"voxel_size: expected a positive float, got {voxel_size!r}")
    n = xyz.shape[0]
    if batch is None:
        b = torch.zeros(n, dtype=torch.int64, device=xyz.device)
    else:
        b = _as_tensor(batch, "batch", xyz.device)
        if b.shape != (n,) or b.dtype.is_floating_point or b.dtype == torch.bool:
            raise InputError(f"batch: expected an integer array of shape ({n},), got {b.dtype} {tuple(b.shape)}")
        b = b.to(torch.int64)
        if int(b.min()) < 0 or int(b.max()) >= _MAX_BATCH:
            raise InputError(f"batch: scene indices must lie in [0, {_MAX_BATCH}), got [{int(b.min())}, {int(b.max())}]")
    # float64 so that floor() does not depend on the input precision near voxel borders.
    grid = torch.floor(xyz.to(torch.float64) / float(voxel_size))
    if float(grid.abs().max()) >= _MAX_ABS_COORD:
        raise InputError(
            f"xyz: voxel indices reach {int(grid.abs().max())} but must stay below {_MAX_ABS_COORD}; "
            "centre the scene (xyz - xyz.mean(0)) or use a larger voxel_size"
        )
    c = torch.cat([b[:, None], grid.to(torch.int64)], 1)
    # Sorting packed int64 keys is much faster than a row-wise unique and gives the same
    # (batch, x, y, z) lexicographic order.
    keys, inverse, counts = torch.unique(_pack(c), return_inverse=True, return_counts=True)
    coords = _unpack(keys)
    return Voxelization(coords, inverse, counts, float(voxel_size), b)


def voxelize_scenes(xyz_list: Sequence, voxel_size: float, *, device=None) -> Voxelization:
    """Voxelise several scenes into one batch (scene ``i`` gets batch index ``i``).

    Points keep their order: the points of scene 0 come first in ``point_to_voxel``, then those
    of scene 1, and so on.

    Parameters
    ----------
    xyz_list : sequence of ndarray or Tensor of shape (n_points_i, 3)
    voxel_size : float
    device : torch.device or str, optional

    Returns
    -------
    Voxelization
    """
    if isinstance(xyz_list, (np.ndarray, torch.Tensor)) or len(xyz_list) == 0:
        raise InputError("xyz_list: expected a non-empty list of (n_points, 3) arrays, one per scene")
    parts = [_as_tensor(x, f"xyz_list[{i}]", device) for i, x in enumerate(xyz_list)]
    for i, p in enumerate(parts):
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise InputError(f"xyz_list[{i}]: expected a non-empty array of shape (n_points, 3), got {tuple(p.shape)}")
    dtype = torch.promote_types(parts[0].dtype, torch.float32)
    xyz = torch.cat([p.to(dtype) for p in parts], 0)
    batch = torch.cat([torch.full((p.shape[0],), i, dtype=torch.int64, device=xyz.device) for i, p in enumerate(parts)])
    return voxelize(xyz, voxel_size, batch=batch)
