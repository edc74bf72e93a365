"""The scene model every stage reads and writes: a point cloud plus its posed frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from logosp.exceptions import InputError

__all__ = ["Scene", "Frame", "check_pose"]


def _as_array(name: str, value, dtype, ndim: int, last: Optional[int] = None,
              cast: bool = True) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
        want = f"({', '.join(['N'] * (ndim - 1) + [str(last)])})" if last is not None else f"{ndim}-D"
        raise InputError(f"{name}: expected an array of shape {want}, got shape {arr.shape}")
    if arr.dtype != dtype:
        if not cast:
            raise InputError(f"{name}: expected dtype {np.dtype(dtype)}, got {arr.dtype}")
        if np.dtype(dtype).kind in "iu" and arr.dtype.kind == "f":
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise InputError(f"{name}: expected integers, got non-integral floats")
        arr = arr.astype(dtype)
    return np.ascontiguousarray(arr)


def check_pose(name: str, pose, atol: float = 1e-3) -> np.ndarray:
    """Validate a 4x4 rigid transform and return it as float64.

    Parameters
    ----------
    name : str
        Used in error messages.
    pose : array-like of shape (4, 4)
        Camera-to-world transform ``[R t; 0 0 0 1]``.
    atol : float
        Tolerance on ``R^T R = I``, ``det R = 1`` and the last row.

    Raises
    ------
    InputError
        When the pose has the wrong shape, non-finite entries (ScanNet marks invalid poses
        with ``-inf``), or is not a rotation plus translation.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise InputError(f"{name}: expected a (4, 4) pose, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise InputError(f"{name}: pose has NaN/inf entries (an invalid pose); skip this frame")
    rot = pose[:3, :3]
    if (not np.allclose(pose[3], [0, 0, 0, 1], atol=atol)
            or not np.allclose(rot.T @ rot, np.eye(3), atol=atol)
            or abs(np.linalg.det(rot) - 1.0) > atol):
        raise InputError(
            f"{name}: pose is not rigid (its 3x3 block must be a rotation with det 1 and its "
            f"last row [0 0 0 1]); got\n{np.array2string(pose, precision=4)}")
    return pose


@dataclass(eq=False)
class Frame:
    """One posed camera image, optionally with depth.

    Parameters
    ----------
    image : ndarray of shape (H, W, 3), dtype uint8
        RGB image.
    intrinsics : ndarray of shape (3, 3), dtype float64
        Pinhole camera matrix at the image's resolution (``fx, fy, cx, cy``).
    cam_to_world : ndarray of shape (4, 4), dtype float64
        Rigid camera-to-world pose (camera looks along +z, x right, y down).
    depth : ndarray of shape (H, W), dtype float32, optional
        Depth along the optical axis in metres; 0 (or non-finite) means no measurement.
        May have another resolution than ``image``: it is then sampled proportionally.
    name : str, optional
        Identifier such as the source file stem.
    """

    image: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    depth: Optional[np.ndarray] = None
    name: str = ""

    def __post_init__(self):
        label = f"frame {self.name!r}" if self.name else "frame"
        self.image = _as_array(f"{label}.image", self.image, np.uint8, 3, 3)
        if self.image.shape[0] == 0 or self.image.shape[1] == 0:
            raise InputError(f"{label}.image: empty image of shape {self.image.shape}")
        k = np.asarray(self.intrinsics, dtype=np.float64)
        if k.shape == (4, 4):
            k = k[:3, :3]
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise InputError(f"{label}.intrinsics: expected a finite (3, 3) camera matrix with "
                             f"positive focal lengths, got\n{k}")
        self.intrinsics = k
        self.cam_to_world = check_pose(f"{label}.cam_to_world", self.cam_to_world)
        if self.depth is not None:
            d = np.asarray(self.depth)
            if d.ndim != 2:
                raise InputError(f"{label}.depth: expected shape (H, W), got {d.shape}")
            self.depth = np.ascontiguousarray(d, dtype=np.float32)
        self.name = str(self.name)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


@dataclass(eq=False)
class Scene:
    """A point cloud with optional labels, normals and posed frames.

    Parameters
    ----------
    name : str
        Unique scene name; used as the store key.
    xyz : ndarray of shape (N, 3), dtype float32
        Point coordinates in metres (world frame of the frames' poses).
    rgb : ndarray of shape (N, 3), dtype uint8
        Point colours.
    labels : ndarray of shape (N,), dtype int64, optional
        Class id in ``[0, num_classes)`` or ``-1`` for ignore.
    normals : ndarray of shape (N, 3), dtype float32, optional
        Unit normals.
    frames : list of Frame
        Posed images of the scene (may be empty).
    num_classes : int, optional
        When given, labels are checked against it.
    class_names : tuple of str, optional
        Names of the classes; sets ``num_classes`` when that is not given.
    """

    name: str
    xyz: np.ndarray
    rgb: np.ndarray
    labels: Optional[np.ndarray] = None
    normals: Optional[np.ndarray] = None
    frames: list = field(default_factory=list)
    num_classes: Optional[int] = None
    class_names: Optional[tuple] = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"scene name: expected a non-empty string, got {self.name!r}")
        if any(c in self.name for c in "/\\\0") or self.name.startswith("."):
            raise InputError(f"scene name {self.name!r}: must not contain '/', '\\' or start with '.'")
        p = f"scene {self.name!r}"
        self.xyz = _as_array(f"{p}.xyz", self.xyz, np.float32, 2, 3)
        n = self.xyz.shape[0]
        if n == 0:
            raise InputError(f"{p}: the scene is empty (0 points)")
        if not np.all(np.isfinite(self.xyz)):
            bad = int((~np.isfinite(self.xyz)).any(axis=1).sum())
            raise InputError(f"{p}.xyz: {bad} of {n} points have NaN/inf coordinates")
        rgb = np.asarray(self.rgb)
        if rgb.dtype.kind == "f" and rgb.size and rgb.max() <= 1.0 + 1e-6:
            raise InputError(f"{p}.rgb: got floats in [0, 1]; pass uint8 colours in [0, 255] "
                             "(e.g. (rgb * 255).round().astype(np.uint8))")
        if rgb.dtype.kind in "iuf" and rgb.size and (rgb.min() < 0 or rgb.max() > 255):
            raise InputError(f"{p}.rgb: colours must lie in [0, 255], got range "
                             f"[{rgb.min()}, {rgb.max()}]")
        self.rgb = _as_array(f"{p}.rgb", rgb, np.uint8, 2, 3)
        if self.rgb.shape[0] != n:
            raise InputError(f"{p}.rgb: {self.rgb.shape[0]} colours for {n} points")
        if self.class_names is not None:
            self.class_names = tuple(str(c) for c in self.class_names)
            if self.num_classes is None:
                self.num_classes = len(self.class_names)
            elif self.num_classes != len(self.class_names):
                raise InputError(f"{p}: num_classes={self.num_classes} but "
                                 f"{len(self.class_names)} class names")
        if self.labels is not None:
            self.labels = _as_array(f"{p}.labels", self.labels, np.int64, 1)
            if self.labels.shape[0] != n:
                raise InputError(f"{p}.labels: {self.labels.shape[0]} labels for {n} points")
            if self.labels.size and self.labels.min() < -1:
                raise InputError(f"{p}.labels: ids below -1 found (min {self.labels.min()}); "
                                 "use -1 for ignore")
            if self.num_classes is not None and self.labels.size and self.labels.max() >= self.num_classes:
                raise InputError(f"{p}.labels: id {self.labels.max()} out of range for "
                                 f"{self.num_classes} classes")
        if self.normals is not None:
            self.normals = _as_array(f"{p}.normals", self.normals, np.float32, 2, 3)
            if self.normals.shape[0] != n:
                raise InputError(f"{p}.normals: {self.normals.shape[0]} normals for {n} points")
        self.frames = list(self.frames)
        for i, f in enumerate(self.frames):
            if not isinstance(f, Frame):
                raise InputError(f"{p}.frames[{i}]: expected a Frame, got {type(f).__name__}")

    @property
    def n_points(self) -> int:
        return int(self.xyz.shape[0])

    def __repr__(self) -> str:
        extra = []
        if self.labels is not None:
            extra.append("labels")
        if self.normals is not None:
            extra.append("normals")
        return (f"Scene(name={self.name!r}, n_points={self.n_points}, frames={len(self.frames)}"
                + (", " + ", ".join(extra) if extra else "") + ")")
