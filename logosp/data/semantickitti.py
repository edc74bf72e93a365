"""SemanticKITTI readers: the official ``.bin``/``.label`` layout and a ``.npy`` export.

Official layout::

    ROOT/sequences/<NN>/velodyne/<frame>.bin   # float32 (N, 4) x y z remission
    ROOT/sequences/<NN>/labels/<frame>.label   # uint32 (N,): lower 16 bits semantic id,
                                               # upper 16 bits instance id

Semantic ids go through the official ``learning_map`` (``semantic-kitti.yaml``) to learning
ids 0..19, where 0 is ignore; learning id ``k >= 1`` becomes class ``k - 1`` of
:data:`~logosp.data.classes.SEMANTICKITTI_CLASSES`.

``.npy`` export (the real sample in ``../shared/data/semantickitti``)::

    ROOT/sequences/<NN>/<frame>_points.npy     # float32 (N, 3+) x y z [remission]
    ROOT/sequences/<NN>/<frame>_labels.npy     # int (N,) or (N, 1) learning ids 0..19

Scene names are ``<NN>_<frame>`` (e.g. ``08_000700``). LiDAR scans have no colour: ``rgb``
is the remission as grey (``round(255 * clip(remission, 0, 1))`` in all three channels) when
the file has it, else zeros.

Camera (KITTI odometry colour camera, optional, both layouts)::

    ROOT/sequences/<NN>/image_2/<frame>.png    # left colour camera
    ROOT/sequences/<NN>/calib.txt              # "P2: 12 numbers" and "Tr: 12 numbers"

Where both exist the scan gets the image as its one :class:`~logosp.data.scene.Frame`
(intrinsics ``P2[:, :3]``; LiDAR-to-camera ``[I | K^-1 P2[:, 3]] @ Tr``, ``Tr`` being the
LiDAR to rectified camera-0 transform of the odometry benchmark), and every point the camera
sees takes its colour from the image (the others keep the remission grey). Without images
the scan has no frames: the dataset jobs then train without distillation and say so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from logosp.data.io import (check_finite, check_image_size, read_binary, read_image, read_npy,
                             require_file)
from logosp.data.classes import SEMANTICKITTI_CLASSES
from logosp.data.scene import Frame, Scene
from logosp.exceptions import CorruptFileError, InputError

__all__ = [
    "SemanticKITTIReader",
    "SemanticKITTINpyReader",
    "SEMANTICKITTI_LEARNING_MAP",
    "SEMANTICKITTI_SPLITS",
    "semantickitti_labels",
    "read_kitti_calib",
]

#: Official ``learning_map`` of ``semantic-kitti.yaml``: raw semantic id -> learning id (0 = ignore).
SEMANTICKITTI_LEARNING_MAP = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8,
    40: 9, 44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17,
    80: 18, 81: 19, 99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}

#: Official sequence splits.
SEMANTICKITTI_SPLITS = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "val": ("08",),
    "test": tuple(f"{i:02d}" for i in range(11, 22)),
}

_LUT = np.full(260, -2, dtype=np.int64)  # -2 marks ids absent from the map
for _raw, _learn in SEMANTICKITTI_LEARNING_MAP.items():
    _LUT[_raw] = _learn - 1


def semantickitti_labels(raw, *, source: str = "labels") -> np.ndarray:
    """Map raw ``.label`` values (uint32, instance in the upper 16 bits) to class ids.

    Parameters
    ----------
    raw : array-like of int, shape (N,)
    source : str
        Names the input in error messages (e.g. the file path).

    Returns
    -------
    labels : ndarray of shape (N,), dtype int64
        Class index into ``SEMANTICKITTI_CLASSES`` or -1 (unlabelled, outlier, other-structure,
        other-object).

    Raises
    ------
    CorruptFileError
        A semantic id not in the official learning map.

    Examples
    --------
    >>> semantickitti_labels(np.array([10, 40 | (7 << 16), 0, 252], np.uint32)).tolist()
    [0, 8, -1, 0]
    """
    sem = (np.asarray(raw).astype(np.uint32) & 0xFFFF).astype(np.int64)
    out = np.full(sem.shape, -2, dtype=np.int64)
    ok = sem < len(_LUT)
    out[ok] = _LUT[sem[ok]]
    bad = out == -2
    if bad.any():
        raise CorruptFileError(f"{source}: semantic ids {np.unique(sem[bad])[:10].tolist()} are not "
                               "in the SemanticKITTI learning_map (not a SemanticKITTI .label?)")
    return out


def _split_sequences(split: str) -> tuple:
    if split == "all":
        return tuple(f"{i:02d}" for i in range(22))
    if split in SEMANTICKITTI_SPLITS:
        return SEMANTICKITTI_SPLITS[split]
    if split.isdigit() and len(split) <= 2:
        return (f"{int(split):02d}",)
    raise InputError(f"split: expected train, val, test, all or a sequence number like '08' "
                     f"for SemanticKITTI, got {split!r}")


def _parse_id(scene_id: str):
    seq, sep, frame = scene_id.partition("_")
    if not sep or not seq.isdigit() or not frame:
        raise InputError(f"scene id: expected '<sequence>_<frame>' like '08_000700', got {scene_id!r}")
    return seq, frame


def _grey(remission: np.ndarray) -> np.ndarray:
    g = np.round(255.0 * np.clip(remission, 0.0, 1.0)).astype(np.uint8)
    return np.repeat(g[:, None], 3, axis=1)


def read_kitti_calib(path) -> tuple:
    """``(K, lidar_to_cam)`` of the colour camera 2 from an odometry ``calib.txt``.

    Returns
    -------
    k : ndarray of shape (3, 3), dtype float64
        ``P2[:, :3]``.
    lidar_to_cam : ndarray of shape (4, 4), dtype float64
        ``[I | K^-1 P2[:, 3]] @ Tr``: LiDAR points into camera 2 (x right, y down, z ahead).
    """
    path = require_file(path, "KITTI odometry calibration (calib.txt with P2: and Tr:)")
    rows = {}
    for line in path.read_text().splitlines():
        key, sep, rest = line.partition(":")
        if sep:
            try:
                rows[key.strip()] = np.array(rest.split(), dtype=np.float64)
            except ValueError:
                raise CorruptFileError(f"{path}: {key.strip()}: is not 12 numbers") from None
    for key in ("P2", "Tr"):
        if key not in rows or rows[key].size != 12 or not np.all(np.isfinite(rows[key])):
            raise CorruptFileError(f"{path}: needs a line '{key}: ' with 12 finite numbers "
                                   "(the odometry benchmark's calib.txt)")
    p2 = rows["P2"].reshape(3, 4)
    k = p2[:, :3].copy()
    rect = np.eye(4)
    try:
        rect[:3, 3] = np.linalg.solve(k, p2[:, 3])
    except np.linalg.LinAlgError:
        raise CorruptFileError(f"{path}: P2's left 3x3 block is singular") from None
    tr = np.eye(4)
    tr[:3] = rows["Tr"].reshape(3, 4)
    return k, rect @ tr


def _camera(sdir: Path, frame: str, image_size):
    """The image_2 frame of a scan, or None when the sequence has no images."""
    ipath = sdir / "image_2" / f"{frame}.png"
    if not ipath.is_file():
        if (sdir / "image_2").is_dir():
            raise InputError(f"{ipath}: missing colour image of scan {sdir.name}_{frame} "
                             "(image_2/ holds others)")
        return None
    k, lidar_to_cam = read_kitti_calib(sdir / "calib.txt")
    image = read_image(ipath)
    if image_size is not None and tuple(image_size) != (image.shape[1], image.shape[0]):
        sx, sy = image_size[0] / image.shape[1], image_size[1] / image.shape[0]
        image = read_image(ipath, size=tuple(image_size))
        k = k.copy()
        k[0] *= sx
        k[1] *= sy
    return Frame(image=image, intrinsics=k, cam_to_world=np.linalg.inv(lidar_to_cam),
                 name=f"image_2/{frame}")


def _colour_from(frame, xyz: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Points the camera sees take the pixel colour (nearest pixel); others keep ``rgb``."""
    w2c = np.linalg.inv(frame.cam_to_world)
    p = xyz.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = p[:, 2]
    front = z > 0.1
    k = frame.intrinsics
    u = np.full(len(z), -1, np.int64)
    v = np.full(len(z), -1, np.int64)
    u[front] = np.floor(k[0, 0] * p[front, 0] / z[front] + k[0, 2]).astype(np.int64)
    v[front] = np.floor(k[1, 1] * p[front, 1] / z[front] + k[1, 2]).astype(np.int64)
    h, w = frame.image.shape[:2]
    seen = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = rgb.copy()
    out[seen] = frame.image[v[seen], u[seen]]
    return out


class _SemanticKITTIBase:
    """What both layouts share: the options, the scan listing, the optional image_2 camera
    and the scene. A layout names where its scans lie in a sequence's folder."""

    dataset = "semantickitti"
    splits = ("train", "val", "test", "all")
    #: A sequence's scans: ``<sequence>/<_scan_dir>/<frame><_scan_suffix>``.
    _scan_dir: str
    _scan_suffix: str

    def __init__(self, root, *, max_distance=None, load_frames: bool = True, image_size=None):
        self.root = Path(root)
        if not (self.root / "sequences").is_dir():
            raise InputError(f"root: {self.root} has no sequences/ folder (expected the "
                             "SemanticKITTI dataset root)")
        if max_distance is not None and not max_distance > 0:
            raise InputError(f"max_distance: expected a positive number or None, got {max_distance!r}")
        self.max_distance = max_distance
        self.load_frames = bool(load_frames)
        self.image_size = check_image_size(image_size)

    def options(self) -> dict:
        return {"max_distance": self.max_distance, "load_frames": self.load_frames,
                "image_size": self.image_size}

    def scene_ids(self, split: str = "all") -> list:
        ids = []
        for seq in _split_sequences(split):
            sdir = self.root / "sequences" / seq / self._scan_dir
            if sdir.is_dir():
                ids += [f"{seq}_{p.name[:-len(self._scan_suffix)]}"
                        for p in sorted(sdir.glob(f"*{self._scan_suffix}"))]
        return ids

    def has_frames(self, scene_ids) -> bool:
        """True when some of ``scene_ids`` has an ``image_2`` image (and frames are loaded)."""
        if not self.load_frames:
            return False
        for sid in scene_ids:
            seq, frame = _parse_id(sid)
            if (self.root / "sequences" / seq / "image_2" / f"{frame}.png").is_file():
                return True
        return False

    def _scene(self, scene_id: str, sdir: Path, frame: str, pts, rgb, labels) -> Scene:
        """The scan (``pts``: x y z [remission ...]) as a Scene: labels beyond
        ``max_distance`` ignored, coloured by the camera (its one frame) where there is one."""
        if labels is not None and self.max_distance is not None:
            # The distance in the file's own dtype, before the float32 cast of xyz.
            labels[np.linalg.norm(pts[:, :3], axis=1) > self.max_distance] = -1
        xyz = pts[:, :3].astype(np.float32, copy=False)
        cam = _camera(sdir, frame, self.image_size) if self.load_frames else None
        frames = []
        if cam is not None:
            rgb, frames = _colour_from(cam, xyz, rgb), [cam]
        return Scene(name=scene_id, xyz=xyz, rgb=rgb, labels=labels, frames=frames,
                     class_names=SEMANTICKITTI_CLASSES)


class SemanticKITTIReader(_SemanticKITTIBase):
    """Read SemanticKITTI scans from the official ``velodyne``/``labels`` layout.

    Parameters
    ----------
    root : str or PathLike
        Folder holding ``sequences/``.
    max_distance : float, optional
        Label points farther than this (metres, from the sensor) ``-1``; default keep all.
    load_frames : bool, default=True
        Attach the ``image_2`` colour image (where the sequence has one) and colour the
        points it sees.
    image_size : (width, height), optional
        Resize the images, scaling the intrinsics.

    Notes
    -----
    Test sequences (11-21) have no ``labels/``: their scenes get ``labels=None``.
    """

    format = "raw"
    _scan_dir, _scan_suffix = "velodyne", ".bin"

    def read(self, scene_id: str) -> Scene:
        seq, frame = _parse_id(scene_id)
        sdir = self.root / "sequences" / seq
        pts = read_binary(sdir / "velodyne" / f"{frame}.bin", np.float32, 4,
                          what="SemanticKITTI scan (float32 x y z remission)")
        if pts.shape[0] == 0:
            raise CorruptFileError(f"{sdir / 'velodyne' / (frame + '.bin')}: empty scan (0 points)")
        check_finite(sdir / "velodyne" / f"{frame}.bin", pts, "SemanticKITTI scan")
        labels = None
        lpath = sdir / "labels" / f"{frame}.label"
        if lpath.is_file() or (sdir / "labels").is_dir():
            raw = read_binary(lpath, np.uint32, 1, expected_rows=pts.shape[0],
                              what="SemanticKITTI labels (uint32 per point)")
            labels = semantickitti_labels(raw, source=str(lpath))
        return self._scene(scene_id, sdir, frame, pts, _grey(pts[:, 3]), labels)


class SemanticKITTINpyReader(_SemanticKITTIBase):
    """Read SemanticKITTI scans exported as ``<frame>_points.npy`` + ``<frame>_labels.npy``
    (learning ids 0..19; 0 → -1, ``k`` → ``k - 1``).

    Parameters
    ----------
    root : str or PathLike
        Folder holding ``sequences/<NN>/``.
    max_distance, load_frames, image_size
        As in :class:`SemanticKITTIReader`.
    """

    format = "npy"
    _scan_dir, _scan_suffix = "", "_points.npy"

    def read(self, scene_id: str) -> Scene:
        seq, frame = _parse_id(scene_id)
        sdir = self.root / "sequences" / seq
        ppath = require_file(sdir / f"{frame}_points.npy", "SemanticKITTI points (.npy)")
        pts = read_npy(ppath, what="SemanticKITTI points ((N, 3) or (N, 4))", kinds="fiu",
                       min_columns=3, finite=True)
        if pts.shape[0] == 0:
            raise CorruptFileError(f"{ppath}: empty scan (0 points)")
        rgb = _grey(pts[:, 3]) if pts.shape[1] >= 4 else np.zeros((pts.shape[0], 3), np.uint8)
        labels = None
        lpath = sdir / f"{frame}_labels.npy"
        if lpath.is_file():
            learn = read_npy(lpath, what="SemanticKITTI learning ids", kinds="iu",
                             ndim=(1, 2)).reshape(-1)
            if learn.shape[0] != pts.shape[0]:
                raise CorruptFileError(f"{lpath}: {learn.shape[0]} labels for {pts.shape[0]} points")
            if learn.size and (learn.min() < 0 or learn.max() > 19):
                raise CorruptFileError(f"{lpath}: learning ids must lie in 0..19, got range "
                                       f"[{learn.min()}, {learn.max()}]")
            labels = learn.astype(np.int64) - 1
        return self._scene(scene_id, sdir, frame, pts, rgb, labels)


# ------------------------------------------------------------------------- registry
from logosp.data.registry import Dataset  # noqa: E402  (registry imports this module lazily)

#: SemanticKITTI in the registry (:mod:`logosp.data.registry`). Not in the paper: outdoor
#: settings, RANSAC ground and Euclidean clusters (0.2 m) at 5 cm voxels; DINOv2 on the
#: colour camera (image_2, 1241x376, fed at 1246x378) where present.
DATASET = Dataset(
    name="semantickitti", title="SemanticKITTI",
    formats={"raw": SemanticKITTIReader, "npy": SemanticKITTINpyReader},
    layouts={"raw": ("sequences/*/velodyne",),
             "npy": ("sequences/*/*_points.npy",)},
    splits=("train", "val"), classes=SEMANTICKITTI_CLASSES, frames=True, labels=True,
    intensity=True, image_size=(378, 1246),
    superpoints={"method": "ransac_euclidean", "voxel_size": 0.05,
                 "distance_threshold": 0.2, "cluster_radius": 0.2})
