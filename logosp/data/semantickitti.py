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
the file has it, else zeros. No frames are attached (KITTI camera images are not read).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from logosp.data.io import check_finite, read_binary, read_npy, require_file
from logosp.data.classes import SEMANTICKITTI_CLASSES
from logosp.data.scene import Scene
from logosp.exceptions import CorruptFileError, InputError

__all__ = [
    "SemanticKITTIReader",
    "SemanticKITTINpyReader",
    "SEMANTICKITTI_LEARNING_MAP",
    "SEMANTICKITTI_SPLITS",
    "semantickitti_labels",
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


class SemanticKITTIReader:
    """Read SemanticKITTI scans from the official ``velodyne``/``labels`` layout.

    Parameters
    ----------
    root : str or PathLike
        Folder holding ``sequences/``.
    max_distance : float, optional
        Label points farther than this (metres, from the sensor) ``-1``; default keep all.

    Notes
    -----
    Test sequences (11-21) have no ``labels/``: their scenes get ``labels=None``.
    """

    dataset = "semantickitti"
    format = "raw"
    splits = ("train", "val", "test", "all")

    def __init__(self, root, *, max_distance=None):
        self.root = Path(root)
        if not (self.root / "sequences").is_dir():
            raise InputError(f"root: {self.root} has no sequences/ folder (expected the "
                             "SemanticKITTI dataset root)")
        if max_distance is not None and not max_distance > 0:
            raise InputError(f"max_distance: expected a positive number or None, got {max_distance!r}")
        self.max_distance = max_distance

    def options(self) -> dict:
        return {"max_distance": self.max_distance}

    def scene_ids(self, split: str = "all") -> list:
        ids = []
        for seq in _split_sequences(split):
            vdir = self.root / "sequences" / seq / "velodyne"
            if vdir.is_dir():
                ids += [f"{seq}_{p.stem}" for p in sorted(vdir.glob("*.bin"))]
        return ids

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
            if self.max_distance is not None:
                labels[np.linalg.norm(pts[:, :3], axis=1) > self.max_distance] = -1
        return Scene(name=scene_id, xyz=pts[:, :3], rgb=_grey(pts[:, 3]), labels=labels,
                     class_names=SEMANTICKITTI_CLASSES)


class SemanticKITTINpyReader:
    """Read SemanticKITTI scans exported as ``<frame>_points.npy`` + ``<frame>_labels.npy``
    (learning ids 0..19; 0 → -1, ``k`` → ``k - 1``).

    Parameters
    ----------
    root : str or PathLike
        Folder holding ``sequences/<NN>/``.
    max_distance : float, optional
        As in :class:`SemanticKITTIReader`.
    """

    dataset = "semantickitti"
    format = "npy"
    splits = ("train", "val", "test", "all")

    def __init__(self, root, *, max_distance=None):
        self.root = Path(root)
        if not (self.root / "sequences").is_dir():
            raise InputError(f"root: {self.root} has no sequences/ folder")
        if max_distance is not None and not max_distance > 0:
            raise InputError(f"max_distance: expected a positive number or None, got {max_distance!r}")
        self.max_distance = max_distance

    def options(self) -> dict:
        return {"max_distance": self.max_distance}

    def scene_ids(self, split: str = "all") -> list:
        ids = []
        for seq in _split_sequences(split):
            sdir = self.root / "sequences" / seq
            if sdir.is_dir():
                ids += [f"{seq}_{p.name[:-len('_points.npy')]}"
                        for p in sorted(sdir.glob("*_points.npy"))]
        return ids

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
            if self.max_distance is not None:
                labels[np.linalg.norm(pts[:, :3], axis=1) > self.max_distance] = -1
        return Scene(name=scene_id, xyz=pts[:, :3].astype(np.float32), rgb=rgb, labels=labels,
                     class_names=SEMANTICKITTI_CLASSES)
