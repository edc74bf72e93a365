"""Shared helpers of the superpoint algorithms: boundary checks, voxelisation, id bookkeeping.

Public functions of :mod:`logosp.superpoints` validate their inputs here once; the inner
algorithms trust what they receive.
"""

from __future__ import annotations

import numbers

import numpy as np

from logosp.exceptions import InputError
from logosp.utils.validation import check_int as _check_int

__all__ = [
    "check_ids",
    "check_int",
    "check_normals",
    "check_points_and_normals",
    "check_positive",
    "check_rgb",
    "check_xyz",
    "drop_small",
    "relabel",
    "segment_sizes",
    "voxelize",
]


def check_xyz(xyz, name: str = "xyz", allow_empty: bool = True) -> np.ndarray:
    """``xyz`` as a finite float64 (N, 3) array."""
    arr = np.asarray(xyz)
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = " (reshape a flat array with xyz.reshape(-1, 3))" if arr.ndim == 1 else ""
        raise InputError(f"{name}: expected an array of shape (n_points, 3), got shape "
                         f"{arr.shape}{hint}")
    if arr.dtype.kind not in "fiu":
        raise InputError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not allow_empty and arr.shape[0] == 0:
        raise InputError(f"{name}: the point cloud is empty")
    if not np.all(np.isfinite(arr)):
        bad = int((~np.isfinite(arr)).any(axis=1).sum())
        raise InputError(f"{name}: {bad} points have NaN/inf coordinates; drop them first, e.g. "
                         f"xyz[np.isfinite(xyz).all(1)]")
    return arr


def _point_vectors(values, n_points: int, name: str) -> np.ndarray:
    """``values`` as a numeric (n_points, 3) array (one 3-vector per point), unconverted."""
    arr = np.asarray(values)
    if arr.ndim != 2 or arr.shape != (n_points, 3):
        raise InputError(f"{name}: expected shape ({n_points}, 3) to match xyz, got {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise InputError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return arr


def check_rgb(rgb, n_points: int, name: str = "rgb") -> np.ndarray | None:
    """``rgb`` as float64 (N, 3) on the 0..255 scale, or None."""
    if rgb is None:
        return None
    given = _point_vectors(rgb, n_points, name)
    arr = given.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: has NaN/inf values")
    if arr.size and arr.max() <= 1.0 and given.dtype.kind == "f":
        # Colours given in [0, 1] are rescaled so the colour distance keeps its meaning.
        arr = arr * 255.0
    return arr


def check_normals(normals, n_points: int, name: str = "normals") -> np.ndarray | None:
    """``normals`` as float64 (N, 3), rows normalised; non-finite or zero rows become 0.

    A zero normal means "unknown": such a point joins no smooth region and is maximally far in
    the normal term of the supervoxel distance.
    """
    if normals is None:
        return None
    arr = np.array(_point_vectors(normals, n_points, name), dtype=np.float64)
    bad = ~np.isfinite(arr).all(axis=1)
    arr[bad] = 0.0
    norm = np.linalg.norm(arr, axis=1)
    ok = norm > 1e-12
    arr[ok] /= norm[ok, None]
    arr[~ok] = 0.0
    return arr


def check_points_and_normals(xyz, normals, method: str) -> tuple[np.ndarray, np.ndarray]:
    """``xyz`` and the normals that ``method`` (its name, for the message) cannot do without,
    checked as :func:`check_xyz` and :func:`check_normals`."""
    xyz = check_xyz(xyz)
    if normals is None:
        raise InputError(f"normals: {method} needs normals; compute them with "
                         "logosp.superpoints.estimate_normals(xyz, radius=...)")
    return xyz, check_normals(normals, xyz.shape[0])


def check_ids(ids, name: str = "ids", n_points: int | None = None) -> np.ndarray:
    """Integer (N,) superpoint ids, -1 for none."""
    arr = np.asarray(ids)
    if arr.ndim != 1:
        raise InputError(f"{name}: expected a 1-D array of superpoint ids, got shape {arr.shape}")
    if n_points is not None and arr.shape[0] != n_points:
        raise InputError(f"{name}: expected {n_points} ids to match the other input, got "
                         f"{arr.shape[0]}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise InputError(f"{name}: expected integer ids, got non-integral floats")
    elif arr.dtype.kind not in "iu" and arr.size:
        raise InputError(f"{name}: expected integer ids, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if arr.size and arr.min() < -1:
        raise InputError(f"{name}: ids must be >= 0, or -1 for a dropped point; got {arr.min()}")
    return arr


def check_positive(name: str, value, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value):
        raise InputError(f"{name}: expected a finite number, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        raise InputError(f"{name}: must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return float(value)


def check_int(name: str, value, *, minimum: int = 0) -> int:
    """:func:`logosp.utils.validation.check_int` (keyword ``minimum``)."""
    return _check_int(name, value, minimum)


def voxelize(xyz: np.ndarray, size: float):
    """Group points by the cubic cell ``floor(xyz / size)``.

    Returns
    -------
    cells : ndarray of shape (n_voxels, 3), dtype int64
        Integer cell coordinates, in lexicographic order.
    inverse : ndarray of shape (n_points,), dtype int64
        The voxel of every point.
    counts : ndarray of shape (n_voxels,), dtype int64
    """
    cells = np.floor(xyz / size).astype(np.int64)
    if cells.shape[0] == 0:
        return cells.reshape(0, 3), np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo = cells.min(axis=0)
    c = cells - lo
    dims = c.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0 ** 62:
        # One int64 key per cell, ordered as the cells lexicographically: a 1-D unique is
        # several times faster than np.unique(axis=0).
        key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
        ukey, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        uniq = np.stack([ukey // (dims[1] * dims[2]), (ukey // dims[2]) % dims[1],
                         ukey % dims[2]], axis=1) + lo
    else:
        uniq, inverse, counts = np.unique(cells, axis=0, return_inverse=True,
                                          return_counts=True)
    return uniq, inverse.reshape(-1).astype(np.int64), counts.astype(np.int64)


def segment_sizes(ids: np.ndarray) -> np.ndarray:
    """Points per id (index = id), ignoring -1."""
    valid = ids[ids >= 0]
    return np.bincount(valid, minlength=int(ids.max()) + 1 if valid.size else 0)


def relabel(ids: np.ndarray) -> np.ndarray:
    """Map ids onto 0..K-1 in increasing order of the old id, keeping -1."""
    out = np.full(ids.shape, -1, dtype=np.int64)
    valid = ids >= 0
    if valid.any():
        _, out[valid] = np.unique(ids[valid], return_inverse=True)
    return out


def drop_small(ids: np.ndarray, min_points: int) -> np.ndarray:
    """Set ids of superpoints with fewer than ``min_points`` points to -1, then relabel."""
    if min_points > 1 and ids.size:
        sizes = segment_sizes(ids)
        small = np.zeros(ids.shape, dtype=bool)
        valid = ids >= 0
        small[valid] = sizes[ids[valid]] < min_points
        ids = np.where(small, -1, ids)
    return relabel(ids)
