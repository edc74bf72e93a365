"""Your own scans: a folder of point clouds, optionally with posed RGB-D frames.

Layout::

    DIR/<scan>.ply | .pcd | .las | .laz | .npy   # one cloud per scan (xyz, rgb or intensity)
    DIR/<scan>.labels.npy                          # optional: int label per point (evaluation only)
    DIR/<scan>/color/<frame>.jpg|.png              # optional posed frames, Open3D's conventions:
    DIR/<scan>/depth/<frame>.png                   #   uint16 millimetres, same names (optional)
    DIR/<scan>/trajectory.log                      #   Open3D log: camera-to-world per frame
    DIR/<scan>/intrinsic.json                      #   Open3D PinholeCameraIntrinsic JSON

The scene name is the cloud's file stem. Frames pair with the trajectory's entries in the
natural order of their file names (``2.jpg`` before ``10.jpg``), as Open3D's RGB-D
integration examples list them; the trajectory must have one entry per colour image. The
intrinsics are those of the colour images (scaled when an image's size differs from the
JSON's ``width`` x ``height``); depth may have another resolution. Cameras look along +z with
x right and y down (Open3D's and this package's :class:`~logosp.data.Frame` convention).

Points with NaN/inf coordinates (organised PCDs mark missing returns so) are left out of the
scene; :meth:`ScansReader.source_points` gives the file's own points and the mask of those
kept, so predictions can be written back for every input point. Clouds far from the origin
(any coordinate above 1e4, e.g. UTM surveys) are shifted by a whole-metre offset before the
float32 scene is made, and the frames' poses with them; :meth:`ScansReader.offset` says by how
much. Colours: the file's rgb, else grey from intensity (1st-99th percentile range), else
mid-grey.

Labels (``<scan>.labels.npy``, one integer per point of the file, negative = ignore) are
used only to evaluate; they must lie below ``num_classes``, which they need.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np

from logosp.data.io import open_binary, read_image, read_json, read_png_uint16
from logosp.data.clouds import CLOUD_SUFFIXES, intensity_to_rgb, read_point_cloud
from logosp.data.scene import Frame, Scene, check_pose
from logosp.exceptions import CorruptFileError, InputError
from logosp.utils.fs import as_path

__all__ = ["ScansReader", "read_trajectory_log", "read_pinhole_intrinsic", "LABELS_SUFFIX"]

log = logging.getLogger("logosp.data")

#: Suffix of the optional per-scan label file.
LABELS_SUFFIX = ".labels.npy"
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_FAR = 1e4  # metres: beyond this float32 keeps less than a centimetre
_DEPTH_SCALE = 1000.0  # Open3D's default depth_scale: uint16 millimetres


def _natural_key(path) -> tuple:
    """Order ``2.jpg`` before ``10.jpg`` (numeric stems first), then by name."""
    stem = as_path(path).stem
    return (0, int(stem), "") if stem.isdigit() else (1, 0, stem)


def read_trajectory_log(path) -> np.ndarray:
    """Camera-to-world poses of an Open3D trajectory log.

    The format (Open3D ``read_pinhole_camera_trajectory`` / Redwood): per frame one line of
    three integers (metadata) followed by the four rows of the 4x4 pose.

    Returns
    -------
    poses : ndarray of shape (n_frames, 4, 4), dtype float64

    Raises
    ------
    CorruptFileError
        Not that layout, or a pose that is not rigid; the message names the entry.
    """
    path = as_path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing trajectory.log (Open3D log: camera-to-world pose "
                         "per frame)")
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except UnicodeDecodeError:
        raise CorruptFileError(f"{path}: not a text file (expected an Open3D trajectory log)") from None
    layout = ("expected per frame a line of 3 integers, then the 4 rows of the 4x4 "
              "camera-to-world pose")
    if len(lines) % 5:
        raise CorruptFileError(f"{path}: {len(lines)} lines is not a whole number of 5-line "
                               f"entries; {layout}")
    poses = []
    for k in range(len(lines) // 5):
        head, rows = lines[5 * k], lines[5 * k + 1:5 * k + 5]
        if len(head) != 3 or any(len(r) != 4 for r in rows):
            raise CorruptFileError(f"{path}: entry {k} (line {5 * k + 1}) is malformed; {layout}")
        try:
            [int(v) for v in head]
            pose = np.array(rows, dtype=np.float64)
        except ValueError:
            raise CorruptFileError(f"{path}: entry {k} (line {5 * k + 1}) is not numeric; "
                                   f"{layout}") from None
        try:
            poses.append(check_pose(f"{path}: entry {k}", pose))
        except InputError as exc:
            raise CorruptFileError(str(exc).splitlines()[0]) from None
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def read_pinhole_intrinsic(path) -> tuple:
    """``(K (3, 3) float64, (width, height))`` of an Open3D PinholeCameraIntrinsic JSON.

    The file holds ``{"width": W, "height": H, "intrinsic_matrix": [9 numbers]}`` with the
    matrix in column-major order (as ``o3d.io.write_pinhole_camera_intrinsic`` writes it).

    Raises
    ------
    CorruptFileError
        Any other content (a bare matrix, another JSON schema, ...).
    """
    path = as_path(path)
    want = ('an Open3D PinholeCameraIntrinsic JSON ({"width": W, "height": H, '
            '"intrinsic_matrix": [9 numbers, column-major]})')
    if not path.is_file():
        other = sorted(p.name for p in path.parent.glob("intrinsic*")) if path.parent.is_dir() else []
        found = f"; found {other}: convert it to {want}" if other else ""
        raise InputError(f"{path}: missing intrinsic.json, {want}{found}")
    try:
        data = read_json(path, what="intrinsic.json")
    except CorruptFileError:
        raise CorruptFileError(f"{path}: not {want}; the file is not JSON at all") from None
    if not isinstance(data, dict) or not {"width", "height", "intrinsic_matrix"} <= set(data):
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise CorruptFileError(f"{path}: not {want}; got {got}")
    try:
        m = np.array(data["intrinsic_matrix"], dtype=np.float64).reshape(-1)
        w, h = int(data["width"]), int(data["height"])
    except (TypeError, ValueError):
        raise CorruptFileError(f"{path}: width/height/intrinsic_matrix are not numbers; "
                               f"expected {want}") from None
    if m.size != 9 or w <= 0 or h <= 0:
        raise CorruptFileError(f"{path}: intrinsic_matrix has {m.size} numbers and size "
                               f"{w}x{h}; expected {want}")
    k = m.reshape(3, 3).T  # column-major
    if not np.allclose(k[2], [0, 0, 1]) or k[0, 0] <= 0 or k[1, 1] <= 0 or not np.isfinite(k).all():
        raise CorruptFileError(f"{path}: intrinsic_matrix is not a pinhole matrix "
                               f"[fx 0 cx; 0 fy cy; 0 0 1] (column-major); got rows {k.tolist()}")
    return k, (w, h)


class ScansReader:
    """Read a folder of your own scans (module docstring for the layout).

    Parameters
    ----------
    root : str or PathLike
        The folder holding ``<scan>.<ply|pcd|las|laz|npy>`` files.
    num_classes : int, optional
        The number of classes you will segment into; labels files are checked against it and
        the store gets the class names ``class_0 ... class_{N-1}``.
    load_frames : bool, default=True
        Read ``<scan>/`` frames when present.
    frame_stride : int, default=1
        Keep every ``frame_stride``-th frame (after the trajectory check).
    """

    dataset = "scans"
    format = "raw"
    splits = ("all",)

    def __init__(self, root, *, num_classes: Optional[int] = None, load_frames: bool = True,
                 frame_stride: int = 1):
        self.root = as_path(root)  # a folder or an object-store prefix (s3://, gs://)
        if not self.root.is_dir():
            raise InputError(f"root: {self.root} is not a directory (expected a folder of "
                             f"{'/'.join(CLOUD_SUFFIXES)} point clouds)")
        if num_classes is not None and (isinstance(num_classes, bool) or not isinstance(
                num_classes, (int, np.integer)) or num_classes < 1):
            raise InputError(f"num_classes: expected a positive int, got {num_classes!r}")
        self.num_classes = None if num_classes is None else int(num_classes)
        if isinstance(frame_stride, bool) or not isinstance(frame_stride, (int, np.integer)) \
                or frame_stride < 1:
            raise InputError(f"frame_stride: expected a positive int, got {frame_stride!r}")
        self.frame_stride = int(frame_stride)
        self.load_frames = bool(load_frames)

    @property
    def class_names(self) -> tuple:
        """``class_0 ... class_{N-1}`` (empty without ``num_classes``)."""
        return tuple(f"class_{i}" for i in range(self.num_classes or 0))

    def has_frames(self, scene_ids) -> bool:
        """True when some of ``scene_ids`` has a ``DIR/<scan>/`` frame folder (and frames
        are loaded)."""
        return any(self.frames_dir(s) is not None for s in scene_ids)

    def options(self) -> dict:
        return {"num_classes": self.num_classes, "load_frames": self.load_frames,
                "frame_stride": self.frame_stride}

    # ------------------------------------------------------------------------ files
    def _clouds(self) -> dict:
        found = {}
        for p in sorted(self.root.iterdir()):
            if not p.is_file() or p.suffix.lower() not in CLOUD_SUFFIXES or p.name.startswith("."):
                continue
            if p.name.lower().endswith(LABELS_SUFFIX):
                continue
            found.setdefault(p.stem, []).append(p)
        return found

    def scene_ids(self, split: str = "all") -> list:
        if split != "all":
            raise InputError(f"split: your own scans have one split, 'all'; got {split!r}")
        return sorted(self._clouds(), key=lambda s: _natural_key(Path(s)))

    def cloud_path(self, scan: str) -> Path:
        """The cloud file of ``scan``."""
        paths = self._clouds().get(scan, [])
        if not paths:
            raise InputError(f"{self.root / scan}: no point cloud named {scan!r} "
                             f"(expected {scan}{'|'.join(CLOUD_SUFFIXES)})")
        if len(paths) > 1:
            raise InputError(f"{paths[0]}: scan {scan!r} has {len(paths)} clouds "
                             f"({', '.join(p.name for p in paths)}); keep one")
        return paths[0]

    def frames_dir(self, scan: str) -> Optional[Path]:
        """``DIR/<scan>/`` when it exists (and frames are loaded), else None."""
        d = self.root / scan
        return d if self.load_frames and d.is_dir() else None

    def labels_path(self, scan: str) -> Path:
        return self.root / f"{scan}{LABELS_SUFFIX}"

    # ------------------------------------------------------------------------ points
    def source_points(self, scan: str) -> tuple:
        """The file's points as read, and which of them the scene keeps.

        Returns
        -------
        cloud : PointCloud
            Every point of the file, in file order.
        rgb : ndarray of shape (N, 3), dtype uint8
            The colours the scene uses (file colour, else grey from intensity, else 128).
        kept : ndarray of shape (N,), dtype bool
            Points with finite coordinates (the scene's points, in order).
        """
        cloud = read_point_cloud(self.cloud_path(scan))
        if cloud.n_points == 0:
            raise CorruptFileError(f"{cloud.path}: the cloud has no points")
        if cloud.rgb is not None:
            rgb = cloud.rgb
        elif cloud.intensity is not None:
            rgb = intensity_to_rgb(cloud.intensity)
        else:
            rgb = np.full((cloud.n_points, 3), 128, np.uint8)
        kept = np.isfinite(cloud.xyz).all(axis=1)
        if not kept.any():
            raise CorruptFileError(f"{cloud.path}: no point has finite coordinates")
        return cloud, rgb, kept

    @staticmethod
    def _offset_of(xyz: np.ndarray) -> np.ndarray:
        if np.abs(xyz).max() <= _FAR:
            return np.zeros(3)
        return np.floor(xyz.min(axis=0))

    def offset(self, scan: str) -> np.ndarray:
        """The shift subtracted from the file's coordinates in the scene (zeros when none)."""
        cloud, _, kept = self.source_points(scan)
        return self._offset_of(cloud.xyz[kept])

    def _labels(self, scan: str, n: int, kept: np.ndarray) -> Optional[np.ndarray]:
        path = self.labels_path(scan)
        if not path.is_file():
            return None
        if self.num_classes is None:
            raise InputError(f"{path}: labels need the number of classes they are ids of; give "
                             "num_classes (--classes N)")
        try:
            with open_binary(path) as fh:
                lab = np.load(fh, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise CorruptFileError(f"{path}: cannot read labels ({exc})") from None
        lab = np.asarray(lab)
        if lab.ndim == 2 and lab.shape[1] == 1:
            lab = lab[:, 0]
        if lab.ndim != 1 or lab.shape[0] != n:
            raise CorruptFileError(f"{path}: expected one label per point of the cloud ({n},), "
                                   f"got shape {lab.shape}")
        if lab.dtype.kind == "f":
            if not np.isfinite(lab).all() or np.any(lab != np.round(lab)):
                raise CorruptFileError(f"{path}: labels must be integers (got non-integral floats)")
        elif lab.dtype.kind not in "iu":
            raise CorruptFileError(f"{path}: labels must be integers, got dtype {lab.dtype}")
        lab = lab.astype(np.int64)
        lab[lab < 0] = -1
        if self.num_classes is not None and lab.size and lab.max() >= self.num_classes:
            raise CorruptFileError(f"{path}: label {int(lab.max())} is not below the "
                                   f"{self.num_classes} classes asked for; use ids 0..."
                                   f"{self.num_classes - 1} and -1 for ignore")
        return lab[kept]

    # ------------------------------------------------------------------------ frames
    def _frames(self, scan: str, offset: np.ndarray) -> list:
        d = self.frames_dir(scan)
        if d is None:
            return []
        cdir = d / "color"
        if not cdir.is_dir():
            raise InputError(f"{cdir}: missing color/ folder of the frames of scan {scan!r} "
                             "(remove the folder to use the scan without frames)")
        images = sorted((p for p in cdir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES),
                        key=_natural_key)
        if not images:
            raise InputError(f"{cdir}: no .jpg/.png colour images")
        poses = read_trajectory_log(d / "trajectory.log")
        if len(poses) != len(images):
            raise CorruptFileError(f"{d / 'trajectory.log'}: {len(poses)} poses but "
                                   f"{len(images)} colour images in {cdir}; the trajectory "
                                   "needs one camera-to-world pose per image")
        k0, (w0, h0) = read_pinhole_intrinsic(d / "intrinsic.json")
        ddir = d / "depth"
        shift = np.eye(4)
        shift[:3, 3] = -offset
        frames = []
        for img_path, pose in list(zip(images, poses))[::self.frame_stride]:
            image = read_image(img_path)
            h, w = image.shape[:2]
            k = k0.copy()
            if (w, h) != (w0, h0):
                # The intrinsics describe the colour camera at (w0, h0): scale to this image.
                k[0] *= w / w0
                k[1] *= h / h0
            depth = None
            if ddir.is_dir():
                dpath = ddir / f"{img_path.stem}.png"
                if not dpath.is_file():
                    raise InputError(f"{dpath}: missing depth frame for {img_path.name} (depth/ "
                                     "must hold a uint16 millimetre PNG per colour image, same "
                                     "name)")
                depth = read_png_uint16(dpath).astype(np.float32) / _DEPTH_SCALE
            frames.append(Frame(image=image, intrinsics=k, cam_to_world=shift @ pose,
                                depth=depth, name=img_path.stem))
        return frames

    # ------------------------------------------------------------------------ scene
    def read(self, scan: str) -> Scene:
        cloud, rgb, kept = self.source_points(scan)
        xyz = cloud.xyz[kept]
        n_bad = int((~kept).sum())
        if n_bad:
            log.info("%s: %d of %d points have NaN/inf coordinates; left out of the scene "
                     "(their predicted label is -1)", cloud.path, n_bad, cloud.n_points)
        offset = self._offset_of(xyz)
        if offset.any():
            log.info("%s: coordinates shifted by %s m in the scene (float32 precision)",
                     cloud.path, offset.tolist())
        labels = self._labels(scan, cloud.n_points, kept)
        frames = self._frames(scan, offset)
        return Scene(name=scan, xyz=(xyz - offset).astype(np.float32), rgb=rgb[kept],
                     labels=labels, frames=frames,
                     class_names=self.class_names if self.num_classes else None)

    def __repr__(self) -> str:
        return f"ScansReader({str(self.root)!r}, num_classes={self.num_classes})"


from logosp.data.registry import Dataset, Flag  # noqa: E402  (imported lazily by the registry)

#: Your own scans in the registry (:mod:`logosp.data.registry`): the class count is the
#: user's (``--classes N``); frames are fed at 476 x 644 (34 x 46 patches), the 4:3 aspect of
#: RGB-D and phone cameras, at half ScanNet's cost per frame.
DATASET = Dataset(
    name="scans", title="your own scans", formats={"raw": ScansReader},
    looked_for=f"<scan>{'|'.join(CLOUD_SUFFIXES)} point clouds",
    splits=("all", "all"), classes=None, frames=True, labels=True, intensity=True,
    image_size=(476, 644), source_points=True,
    flags=(Flag("--frame-stride", "frame_stride", "use every Nth frame of each scan",
                type=int, metavar="N"),))
