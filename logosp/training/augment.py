"""Geometric augmentation of point clouds, as in the authors' training scripts, seeded.

The authors (``lib/aug_tools.py``, ``datasets/ScanNet.py``) augment every training scene by a
random rotation (tilts of at most pi/32 about x and y, any angle about z, composed in random
order), a random translation, a random isotropic scale and, for ScanNet segmentation only, two
elastic distortions; they then re-centre x and y and voxelise. This module does the same on
points in metres with an explicit ``numpy.random.Generator`` (their code uses the global RNG).

Values of the authors' code (5 cm voxels):

=========================  ==========================  ===========================
                            distillation (all sets)    segmentation
=========================  ==========================  ===========================
rotation bounds (x, y, z)  ±pi/32, ±pi/32, ±pi          same
translation                U(0, 50 voxels) = 2.5 m     same
scale                      U(0.9, 1.1)                 same
elastic                    none                        ScanNet: (0.1 m, 0.8 m) then
                                                       (0.4 m, 3.2 m); S3DIS: none
flips                      none                        none
=========================  ==========================  ===========================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.interpolate import RegularGridInterpolator

from logosp.exceptions import InputError
from logosp.utils import check_random_state

__all__ = ["DEFAULT_AUGMENTATION", "ELASTIC_INDOOR", "Augmentation", "augment_points"]

#: The authors' ScanNet segmentation elastic distortion: (granularity, magnitude) in metres,
#: i.e. (2 voxels, 16 voxels) then (8 voxels, 64 voxels) at 5 cm.
ELASTIC_INDOOR = ((0.1, 0.8), (0.4, 3.2))


@dataclass(frozen=True)
class Augmentation:
    """Parameters of :func:`augment_points`; the defaults are the authors' distillation values.

    Parameters
    ----------
    rotation_bounds : tuple of three (low, high) pairs or None, default=((-pi/32, pi/32), (-pi/32, pi/32), (-pi, pi))
        Angle ranges (radians) about x, y and z; ``None`` for an axis means no rotation about it.
        The three rotations are composed in a random order, as the authors do.
    translation : float, default=2.5
        Each axis is shifted by ``U(0, translation)`` metres (authors: 50 voxels). x and y are
        re-centred afterwards, so this mostly moves the voxel grid's phase and the height.
    scale_range : (float, float), default=(0.9, 1.1)
        Isotropic scale drawn uniformly from this range.
    flip_p : float, default=0.0
        Probability of mirroring x, and independently y (authors: not used).
    elastic : tuple of (granularity, magnitude) pairs, default=()
        Elastic distortions in metres, applied in order (see :data:`ELASTIC_INDOOR`).
    recenter : bool, default=True
        Subtract the mean of x and y (not z) at the end, as the authors do.
    """

    rotation_bounds: tuple | None = ((-math.pi / 32, math.pi / 32), (-math.pi / 32, math.pi / 32), (-math.pi, math.pi))
    translation: float = 2.5
    scale_range: tuple[float, float] = (0.9, 1.1)
    flip_p: float = 0.0
    elastic: tuple = ()
    recenter: bool = True

    def validate(self) -> Augmentation:
        """Check the parameters; returns ``self``. Raises InputError naming the bad field."""
        rb = self.rotation_bounds
        if rb is not None and (len(rb) != 3 or any(b is not None and (len(b) != 2 or b[0] > b[1]) for b in rb)):
            raise InputError(
                f"Augmentation.rotation_bounds: expected three (low, high) pairs or None, got {rb!r}"
            )
        if not self.translation >= 0:
            raise InputError(f"Augmentation.translation: expected a non-negative float, got {self.translation!r}")
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise InputError(f"Augmentation.scale_range: expected 0 < low <= high, got {self.scale_range!r}")
        if not 0 <= self.flip_p <= 1:
            raise InputError(f"Augmentation.flip_p: expected a probability in [0, 1], got {self.flip_p!r}")
        for pair in self.elastic:
            if len(pair) != 2 or not pair[0] > 0 or not pair[1] >= 0:
                raise InputError(
                    f"Augmentation.elastic: expected (granularity > 0, magnitude >= 0) pairs in metres, got {pair!r}"
                )
        return self


def _axis_rotation(axis: int, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    i, j = [a for a in range(3) if a != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _elastic(xyz: np.ndarray, granularity: float, magnitude: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth random displacement field sampled on a grid of spacing ``granularity``."""
    extent = np.abs(xyz).max(0)
    bb = (extent // granularity).astype(np.int64) + 3
    noise = [rng.standard_normal(tuple(bb)).astype(np.float32) for _ in range(3)]
    blurs = [np.ones(s, dtype=np.float32) / 3 for s in ((3, 1, 1), (1, 3, 1), (1, 1, 3))]
    for _ in range(2):
        for b in blurs:
            noise = [ndimage.convolve(n, b, mode="constant", cval=0) for n in noise]
    axes = [np.linspace(-(b - 1) * granularity, (b - 1) * granularity, b) for b in bb]
    disp = np.stack(
        [RegularGridInterpolator(axes, n, bounds_error=False, fill_value=0)(xyz) for n in noise], 1
    )
    return xyz + disp * magnitude


#: The authors' distillation augmentation (the default of the training functions).
DEFAULT_AUGMENTATION = Augmentation()


def augment_points(xyz, augmentation: Augmentation = DEFAULT_AUGMENTATION, random_state=None) -> np.ndarray:
    """Randomly rotate, translate, scale, flip and elastically distort a point cloud.

    Parameters
    ----------
    xyz : ndarray of shape (n_points, 3), floating dtype
        Positions in metres.
    augmentation : Augmentation, default=Augmentation()
        What to apply (defaults: the authors' distillation augmentation).
    random_state : None, int or numpy Generator
        Source of randomness; the same seed gives the same result.

    Returns
    -------
    ndarray of shape (n_points, 3), dtype float32

    Examples
    --------
    >>> import numpy as np
    >>> xyz = np.random.default_rng(0).random((100, 3)).astype(np.float32)
    >>> a = augment_points(xyz, random_state=1)
    >>> a.shape, bool(np.allclose(a, augment_points(xyz, random_state=1)))
    ((100, 3), True)
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or not np.issubdtype(xyz.dtype, np.floating):
        raise InputError(f"xyz: expected a float array of shape (n_points, 3), got {xyz.dtype} {xyz.shape}")
    if not isinstance(augmentation, Augmentation):
        raise InputError(f"augmentation: expected an Augmentation, got {type(augmentation).__name__}")
    augmentation.validate()
    rng = check_random_state(random_state)
    out = xyz.astype(np.float64, copy=True)
    if augmentation.rotation_bounds is not None:
        mats = []
        for axis, bounds in enumerate(augmentation.rotation_bounds):
            theta = 0.0 if bounds is None else float(rng.uniform(*bounds))
            mats.append(_axis_rotation(axis, theta))
        order = rng.permutation(3)
        R = mats[order[0]] @ mats[order[1]] @ mats[order[2]]
        out = out @ R
    if augmentation.translation > 0:
        out += rng.uniform(0.0, 1.0, 3) * augmentation.translation
    lo, hi = augmentation.scale_range
    out *= float(rng.uniform(lo, hi)) if hi > lo else lo
    if augmentation.flip_p > 0:
        for axis in (0, 1):
            if rng.random() < augmentation.flip_p:
                out[:, axis] = -out[:, axis]
    for granularity, magnitude in augmentation.elastic:
        out = _elastic(out, float(granularity), float(magnitude), rng)
    if augmentation.recenter:
        out[:, :2] -= out[:, :2].mean(0)
    return out.astype(np.float32)
