"""Per-point colour and surface descriptors: the first pseudo-labels of scans without frames.

Without posed images there are no 2D features to distil; the network then trains from
scratch (the paper's "no distillation" setting), and the first round's superpoints are
grouped on what the points themselves carry, as GrowSP starts from colour and geometry:
colour on [0, 1] and the orientation-free normal code of
:func:`logosp.superpoints.merging.surface_features` (``n n^T``, so a floor and a ceiling
normal agree up to sign, walls of one orientation agree), zero-padded to the network's
feature width so that the round's class centroids can be its classifier. From the second
round on the pseudo-labels come from the network's own features, as with frames.
"""

from __future__ import annotations

import numpy as np

from logosp.exceptions import InputError

__all__ = ["point_descriptors"]


def point_descriptors(xyz, rgb, *, voxel_size: float = 0.05, normal_radius: float = 3.0,
                      dim: int = 384, color_weight: float = 1.0,
                      normal_weight: float = 0.5) -> np.ndarray:
    """Colour + normal descriptors of every point, zero-padded to ``dim``.

    Parameters
    ----------
    xyz : ndarray of shape (N, 3)
        Coordinates in metres.
    rgb : ndarray of shape (N, 3), dtype uint8
    voxel_size : float, default=0.05
        The superpoint voxel; normals use a ``normal_radius * voxel_size`` neighbourhood (the
        authors' 3 voxels at 5 cm).
    normal_radius : float, default=3.0
    dim : int, default=384
        Output width (the network's feature width). At least 9.
    color_weight, normal_weight : float
        As in :func:`~logosp.superpoints.merging.surface_features`.

    Returns
    -------
    features : ndarray of shape (N, dim), dtype float32
        Columns 0-2 colour, 3-8 the normal code (zero where no normal could be estimated),
        the rest zero.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> xyz = np.c_[rng.random((200, 2)), np.zeros(200)]
    >>> f = point_descriptors(xyz, np.full((200, 3), 255, np.uint8), voxel_size=0.1)
    >>> f.shape, bool(np.allclose(f[:, 8], 0.5, atol=1e-3))  # nz^2 * 0.5 on a plane z = 0
    ((200, 384), True)
    """
    from logosp.superpoints.merging import surface_features
    from logosp.superpoints.normals import estimate_normals

    xyz = np.asarray(xyz, dtype=np.float64)
    rgb = np.asarray(rgb)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape:
        raise InputError(f"point_descriptors: expected xyz and rgb of shape (N, 3), got "
                         f"{xyz.shape} and {rgb.shape}")
    if dim < 9:
        raise InputError(f"dim: need at least 9 columns (3 colour + 6 normal), got {dim}")
    normals, _ = estimate_normals(xyz, radius=float(normal_radius) * float(voxel_size))
    normals = np.nan_to_num(normals, nan=0.0)
    desc = surface_features(rgb, normals, color_weight=color_weight, normal_weight=normal_weight)
    out = np.zeros((xyz.shape[0], dim), dtype=np.float32)
    out[:, :desc.shape[1]] = desc
    return out
