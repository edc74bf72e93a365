"""nuScenes readers: the v1.0 release layout (json tables read directly) and the info-pickle
format of the detection toolkit (the real sample in ``../shared/data/nuscenes_demo``).

Release layout::

    ROOT/v1.0-{mini,trainval,test}/{sample,sample_data,calibrated_sensor,sensor,ego_pose,
                                    scene,category,lidarseg}.json
    ROOT/samples/LIDAR_TOP/<name>.pcd.bin      # float32 (N, 5) x y z intensity ring
    ROOT/samples/CAM_<SIDE>/<name>.jpg         # six cameras, 1600x900
    ROOT/lidarseg/v1.0-*/<token>_lidarseg.bin  # uint8 (N,) lidarseg class index

One scene = one keyframe (``sample``), named by its sample token. Points stay in the LiDAR
frame, which is the scene's world frame; each camera's pose is the camera-to-LiDAR transform
through the ego poses at both timestamps (``inv(lidar2cam)`` in the toolkit's terms), its
intrinsics ``camera_intrinsic`` (``cam2img``). There is no depth. Labels are the 32 lidarseg
categories mapped to the 16 evaluated classes by :data:`NUSCENES_GENERAL_TO_16` (the official
lidarseg challenge mapping); points farther than ``max_distance`` (50 m, Euclidean from the
LiDAR) are labelled ``-1``, as the authors ignore them. ``rgb`` is the LiDAR intensity
(0..255) as grey in all three channels.

The json tables are read once (by whichever process lists or reads first) and condensed into
a per-sample index, which is all that travels to Ray workers.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np

from logosp.data.io import (
    check_image_size,
    check_finite,
    read_binary,
    read_image,
    read_json,
    read_pickle,
    require_file,
)
from logosp.data.classes import NUSCENES_CLASSES
from logosp.data.scene import Frame, Scene
from logosp.exceptions import CorruptFileError, InputError
from logosp.utils.fs import as_path

__all__ = [
    "NuScenesReader",
    "NuScenesInfoReader",
    "NUSCENES_CATEGORIES",
    "NUSCENES_GENERAL_TO_16",
    "NUSCENES_CAMERAS",
    "nuscenes_labels",
    "nuscenes_split_scenes",
]

log = logging.getLogger("logosp.data")

#: The 32 lidarseg categories in the order of their ``index`` in ``category.json``.
NUSCENES_CATEGORIES = (
    "noise", "animal", "human.pedestrian.adult", "human.pedestrian.child",
    "human.pedestrian.construction_worker", "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone",
    "static_object.bicycle_rack", "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid",
    "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
    "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
    "static.other", "static.vegetation", "vehicle.ego",
)

#: Official lidarseg mapping of general categories to the 16 evaluated classes; every other
#: category (noise, animal, personal mobility, stroller, wheelchair, debris,
#: pushable/pullable, bicycle rack, ambulance, police vehicle, static.other, ego) is ignore.
NUSCENES_GENERAL_TO_16 = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
    "flat.driveable_surface": "driveable_surface",
    "flat.other": "other_flat",
    "flat.sidewalk": "sidewalk",
    "flat.terrain": "terrain",
    "static.manmade": "manmade",
    "static.vegetation": "vegetation",
}

NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK",
                    "CAM_BACK_LEFT", "CAM_FRONT_LEFT")

#: Scenes of the official v1.0-mini splits.
_MINI_SPLITS = {
    "mini_train": ("scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796",
                   "scene-1077", "scene-1094", "scene-1100"),
    "mini_val": ("scene-0103", "scene-0916"),
}


def nuscenes_split_scenes(split: str) -> tuple:
    """Scene names of an official nuScenes split.

    Parameters
    ----------
    split : {"train", "val", "test", "mini_train", "mini_val"}
        ``train``/``val`` (700/150 scenes of v1.0-trainval) and ``test`` (150 scenes of
        v1.0-test) are the lists of nuscenes-devkit's ``nuscenes/utils/splits.py``
        (``train`` = ``train_detect`` + ``train_track``), shipped as
        ``logosp/data/splits/nuscenes_<split>.txt``.

    Returns
    -------
    names : tuple of str
        Sorted scene names such as ``"scene-0001"``.

    Examples
    --------
    >>> len(nuscenes_split_scenes("train")), len(nuscenes_split_scenes("val"))
    (700, 150)
    """
    if split in _MINI_SPLITS:
        return tuple(sorted(_MINI_SPLITS[split]))
    if split not in ("train", "val", "test"):
        raise InputError(f"split: expected train, val, test, mini_train or mini_val, got "
                         f"{split!r}")
    from importlib.resources import files

    text = files("logosp.data").joinpath("splits", f"nuscenes_{split}.txt").read_text()
    return tuple(sorted(text.split()))


def _lut_from_names(names) -> np.ndarray:
    lut = np.full(256, -2, dtype=np.int64)  # -2: index not defined by category.json
    for idx, name in names.items():
        lut[idx] = (NUSCENES_CLASSES.index(NUSCENES_GENERAL_TO_16[name])
                    if name in NUSCENES_GENERAL_TO_16 else -1)
    return lut


_DEFAULT_LUT = _lut_from_names(dict(enumerate(NUSCENES_CATEGORIES)))


def nuscenes_labels(raw, *, lut: Optional[np.ndarray] = None, source: str = "labels") -> np.ndarray:
    """Map lidarseg category indices (uint8) to the 16 evaluated classes (-1 ignore).

    Parameters
    ----------
    raw : array-like of int, shape (N,)
    lut : ndarray of shape (256,), optional
        Index → class table built from a ``category.json``; default the standard 32
        categories (:data:`NUSCENES_CATEGORIES`).
    source : str
        Names the input in errors.

    Examples
    --------
    >>> nuscenes_labels([0, 17, 24, 30, 31]).tolist()
    [-1, 3, 10, 15, -1]
    """
    lut = _DEFAULT_LUT if lut is None else lut
    raw = np.asarray(raw).astype(np.int64)
    if raw.size and (raw.min() < 0 or raw.max() > 255):
        raise CorruptFileError(f"{source}: lidarseg indices must be uint8")
    out = lut[raw]
    if (out == -2).any():
        raise CorruptFileError(f"{source}: lidarseg indices {np.unique(raw[out == -2])[:10].tolist()} "
                               "are not categories of this nuScenes version")
    return out


def _quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(n) or n < 1e-12:
        raise InputError(f"rotation: invalid quaternion {list(q)}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _transform(record, where) -> np.ndarray:
    try:
        t = np.eye(4)
        t[:3, :3] = _quat_to_matrix(record["rotation"])
        t[:3, 3] = np.asarray(record["translation"], dtype=np.float64)
    except (KeyError, TypeError, ValueError, InputError) as exc:
        raise CorruptFileError(f"{where}: malformed rotation/translation ({exc})") from None
    return t


def _points_rgb(pts: np.ndarray) -> np.ndarray:
    g = np.round(np.clip(pts[:, 3], 0, 255)).astype(np.uint8)
    return np.repeat(g[:, None], 3, axis=1)


def _check_distance(max_distance):
    if max_distance is not None and not max_distance > 0:
        raise InputError(f"max_distance: expected a positive number or None, got {max_distance!r}")
    return None if max_distance is None else float(max_distance)


def _frame(path: Path, k, cam_to_world, image_size, name, source=None) -> Frame:
    """One camera frame; a calibration that is not a valid camera raises naming ``source``
    (the file it came from)."""
    image = read_image(path)
    try:
        k = np.array(k, dtype=np.float64)
        if k.ndim != 2 or k.shape[0] < 3 or k.shape[1] < 3:
            raise InputError(f"{name}: camera matrix of shape {k.shape}, expected (3, 3)")
        k = k[:3, :3]
        if image_size and image_size != (image.shape[1], image.shape[0]):
            sx, sy = image_size[0] / image.shape[1], image_size[1] / image.shape[0]
            image = read_image(path, size=image_size)
            k[0] *= sx
            k[1] *= sy
        return Frame(image=image, intrinsics=k, cam_to_world=cam_to_world, name=name)
    except (InputError, TypeError, ValueError) as exc:
        if isinstance(exc, CorruptFileError):
            raise
        raise CorruptFileError(f"{source or path}: calibration of {name}: {exc}") from None


class NuScenesReader:
    """Read nuScenes keyframes from the v1.0 release layout (lidarseg labels when present).

    Parameters
    ----------
    root : str or PathLike
        The dataset root holding ``samples/`` and ``v1.0-*/``.
    version : str, optional
        ``v1.0-mini``, ``v1.0-trainval`` or ``v1.0-test``; default the only one present.
    max_distance : float or None, default=50.0
        Points farther than this (metres from the LiDAR) are labelled -1.
    load_frames : bool, default=True
        Attach the six camera images.
    image_size : (width, height), optional
        Resize camera images (the authors feed 798x448), scaling the intrinsics.

    Notes
    -----
    Splits: ``all`` (every sample of ``version``), ``mini_train``/``mini_val`` (the official
    mini splits), and ``train``/``val``/``test``: on a v1.0-mini tree ``train``/``val`` are
    ``mini_train``/``mini_val``; on the others they are the official 700/150/150 scene lists
    of nuscenes-devkit, shipped with logosp (:func:`nuscenes_split_scenes`; no devkit
    needed). A file ``ROOT/splits/<split>.txt`` (one scene name per line) replaces the
    official list of that split.
    """

    dataset = "nuscenes"
    format = "raw"
    splits = ("all", "train", "val", "test", "mini_train", "mini_val")

    def __init__(self, root, *, version: Optional[str] = None, max_distance=50.0,
                 load_frames: bool = True, image_size=None):
        self.root = as_path(root)  # a folder or a bucket prefix (s3://, gs://)
        if not self.root.is_dir():
            raise InputError(f"root: {self.root} is not a directory")
        if version is None:
            found = sorted(p.name for p in self.root.glob("v1.0-*") if (p / "sample.json").is_file())
            if len(found) != 1:
                raise InputError(f"{self.root}: expected exactly one nuScenes table folder "
                                 f"v1.0-*/sample.json, found {found or 'none'}; pass version= (the "
                                 "jobs' --version)")
            version = found[0]
        elif not (self.root / str(version) / "sample.json").is_file():
            found = sorted(p.name for p in self.root.glob("v1.0-*") if (p / "sample.json").is_file())
            raise InputError(f"{self.root / str(version)}: no nuScenes tables of version "
                             f"{version!r} (found {found or 'none'})")
        self.version = version
        self.max_distance = _check_distance(max_distance)
        self.load_frames = bool(load_frames)
        self.image_size = check_image_size(image_size)
        self._index = None

    def has_frames(self, scene_ids) -> bool:
        """True when frames are read (``options()["load_frames"]``: asked for, and the
        layout holds posed images)."""
        return bool(self.options()["load_frames"]) and bool(list(scene_ids))

    def options(self) -> dict:
        return {"version": self.version, "max_distance": self.max_distance,
                "load_frames": self.load_frames, "image_size": self.image_size}

    def __getstate__(self):
        # Workers need the condensed index only; build it before pickling so that each
        # worker does not reparse the (large) json tables.
        self.index()
        return self.__dict__

    def _table(self, name: str, required: bool = True):
        path = self.root / self.version / f"{name}.json"
        if not path.is_file():
            if required:
                raise InputError(f"{path}: missing nuScenes table {name}.json")
            return None
        table = read_json(path, what=f"nuScenes table {name}.json")
        if not isinstance(table, list):
            raise CorruptFileError(f"{path}: expected a json list of records")
        return table

    def index(self) -> dict:
        """``{sample token: {scene, timestamp, lidar, cams, lidarseg}}`` built from the tables."""
        if self._index is not None:
            return self._index
        tdir = self.root / self.version
        try:
            sensors = {r["token"]: r["channel"] for r in self._table("sensor")}
            calib = {r["token"]: r for r in self._table("calibrated_sensor")}
            ego = {r["token"]: r for r in self._table("ego_pose")}
            scenes = {r["token"]: r["name"] for r in self._table("scene")}
            samples = self._table("sample")
            by_sample = {}
            for sd in self._table("sample_data"):
                if not sd.get("is_key_frame", False):
                    continue
                channel = sensors[calib[sd["calibrated_sensor_token"]]["sensor_token"]]
                by_sample.setdefault(sd["sample_token"], {})[channel] = sd
            lidarseg = {r["sample_data_token"]: r["filename"]
                        for r in (self._table("lidarseg", required=False) or [])}
            categories = self._table("category", required=False)
        except (KeyError, TypeError) as exc:
            raise CorruptFileError(f"{tdir}: nuScenes tables reference a missing record or "
                                   f"field ({exc})") from None
        lut = None
        if categories and all("index" in c for c in categories):
            lut = _lut_from_names({int(c["index"]): c["name"] for c in categories})
        index = {}
        for s in samples:
            sds = by_sample.get(s["token"], {})
            if "LIDAR_TOP" not in sds:
                raise CorruptFileError(f"{tdir / 'sample_data.json'}: sample {s['token']} has no "
                                       "LIDAR_TOP keyframe")

            def pose(sd):
                return (_transform(calib[sd["calibrated_sensor_token"]], tdir / "calibrated_sensor.json"),
                        _transform(ego[sd["ego_pose_token"]], tdir / "ego_pose.json"))

            lid = sds["LIDAR_TOP"]
            l2e, e2g_l = pose(lid)
            world_to_lidar = np.linalg.inv(e2g_l @ l2e)
            cams = {}
            for ch in NUSCENES_CAMERAS:
                if ch not in sds:
                    continue
                c2e, e2g_c = pose(sds[ch])
                k = calib[sds[ch]["calibrated_sensor_token"]].get("camera_intrinsic")
                cams[ch] = {"filename": sds[ch]["filename"], "k": np.asarray(k, dtype=np.float64),
                            "cam_to_lidar": world_to_lidar @ e2g_c @ c2e}
            index[s["token"]] = {"scene": scenes.get(s["scene_token"], ""),
                                 "timestamp": s.get("timestamp", 0),
                                 "lidar": lid["filename"], "lidar_token": lid["token"],
                                 "cams": cams,
                                 "lidarseg": lidarseg.get(lid["token"]), "lut": lut}
        self._index = index
        return index

    def _split_scenes(self, split: str):
        if split == "all":
            return None
        if split in _MINI_SPLITS:
            return set(_MINI_SPLITS[split])
        if split in ("train", "val", "test"):
            listing = self.root / "splits" / f"{split}.txt"
            if listing.is_file():  # the user's own scene list wins
                return set(listing.read_text().split())
            if self.version == "v1.0-mini":
                if split == "test":
                    raise InputError("split: v1.0-mini has no test scenes; use train, val "
                                     "(its official mini_train/mini_val) or all")
                return set(_MINI_SPLITS[f"mini_{split}"])
            return set(nuscenes_split_scenes(split))
        raise InputError(f"split: expected one of {self.splits} for nuScenes, got {split!r}")

    def scene_ids(self, split: str = "all") -> list:
        keep = self._split_scenes(split)
        idx = self.index()
        toks = [t for t, v in idx.items() if keep is None or v["scene"] in keep]
        return sorted(toks, key=lambda t: (idx[t]["scene"], idx[t]["timestamp"], t))

    def lidar_token(self, scene_id: str) -> str:
        """The token of the sample's LIDAR_TOP ``sample_data`` (what a lidarseg file is named
        by)."""
        entry = self.index().get(scene_id)
        if entry is None:
            raise InputError(f"{self.root / self.version}: no sample with token {scene_id!r}")
        return entry["lidar_token"]

    def read(self, scene_id: str) -> Scene:
        entry = self.index().get(scene_id)
        if entry is None:
            raise InputError(f"{self.root / self.version}: no sample with token {scene_id!r}")
        lpath = self.root / entry["lidar"]
        pts = read_binary(lpath, np.float32, 5, what="nuScenes LiDAR sweep (float32 x y z "
                          "intensity ring)")
        if pts.shape[0] == 0:
            raise CorruptFileError(f"{lpath}: empty sweep (0 points)")
        check_finite(lpath, pts, "nuScenes LiDAR sweep")
        labels = None
        if entry["lidarseg"]:
            spath = self.root / entry["lidarseg"]
            raw = read_binary(spath, np.uint8, 1, expected_rows=pts.shape[0],
                              what="nuScenes lidarseg labels (uint8 per point)")
            labels = nuscenes_labels(raw, lut=entry["lut"], source=str(spath))
            if self.max_distance is not None:
                labels[np.linalg.norm(pts[:, :3], axis=1) > self.max_distance] = -1
        frames = []
        if self.load_frames:
            for ch, cam in entry["cams"].items():
                path = require_file(self.root / cam["filename"], f"{ch} image of sample {scene_id}")
                frames.append(_frame(path, cam["k"], cam["cam_to_lidar"], self.image_size, ch,
                                     source=self.root / self.version))
        return Scene(name=scene_id, xyz=pts[:, :3], rgb=_points_rgb(pts), labels=labels,
                     frames=frames, class_names=NUSCENES_CLASSES)


class NuScenesInfoReader:
    """Read nuScenes keyframes listed in the detection toolkit's info pickles
    (``data_list[i]`` with ``lidar_points`` and ``images[CAM]``).

    Parameters
    ----------
    root : str or PathLike
        Folder with the ``*.pkl`` info files; data files are looked up at ``ROOT/<path>``,
        then ``ROOT/samples/<channel>/<path>``.
    max_distance : float or None, default=50.0
        As in :class:`NuScenesReader` (applies when the infos name lidarseg masks).
    load_frames : bool, default=True
    image_size : (width, height), optional

    Notes
    -----
    Each camera's pose is ``inv(lidar2cam)``, its intrinsics ``cam2img``. Entries with a
    ``pts_semantic_mask_path`` (lidarseg) get labels; others (the real sample) have
    ``labels=None``. Split ``all`` uses every pickle in ROOT; another split uses
    ``*infos_<split>.pkl``.
    """

    dataset = "nuscenes"
    format = "info"

    def __init__(self, root, *, max_distance=50.0, load_frames: bool = True, image_size=None):
        self.root = as_path(root)  # a folder or a bucket prefix (s3://, gs://)
        if not self.root.is_dir():
            raise InputError(f"root: {self.root} is not a directory")
        self.max_distance = _check_distance(max_distance)
        self.load_frames = bool(load_frames)
        self.image_size = check_image_size(image_size)
        self._entries = {}

    splits = ("all", "train", "val", "test")

    def has_frames(self, scene_ids) -> bool:
        """True when frames are read (``options()["load_frames"]``: asked for, and the
        layout holds posed images)."""
        return bool(self.options()["load_frames"]) and bool(list(scene_ids))

    def options(self) -> dict:
        return {"max_distance": self.max_distance, "load_frames": self.load_frames,
                "image_size": self.image_size}

    def _pickles(self, split: str) -> list:
        if split == "all":
            files = sorted(self.root.glob("*.pkl"))
        else:
            files = sorted(self.root.glob(f"*infos_{split}.pkl"))
        if not files:
            raise InputError(f"{self.root}: no info pickle for split {split!r} "
                             f"({'*.pkl' if split == 'all' else f'*infos_{split}.pkl'})")
        return files

    def _load(self, path: Path) -> list:
        obj = read_pickle(path, what="nuScenes infos")
        entries = obj.get("data_list") if isinstance(obj, dict) else obj
        if not isinstance(entries, list):
            raise CorruptFileError(f"{path}: expected a dict with 'data_list' (or a list of infos)")
        for i, e in enumerate(entries):
            if not isinstance(e, dict) or "lidar_points" not in e or "token" not in e:
                raise CorruptFileError(f"{path}: data_list[{i}] lacks 'token'/'lidar_points'")
        return entries

    def scene_ids(self, split: str = "all") -> list:
        ids = []
        for path in self._pickles(split):
            for e in self._load(path):
                self._entries[str(e["token"])] = (e, path)
                ids.append(str(e["token"]))
        return ids

    def _find(self, rel: str, channel: str) -> Path:
        rel = Path(rel)
        for c in (self.root / rel, self.root / "samples" / channel / rel.name):
            if c.is_file():
                return c
        raise InputError(f"{self.root / rel}: missing {channel} file named in the infos (also "
                         f"looked in {self.root / 'samples' / channel})")

    def lidar_token(self, scene_id: str) -> str:
        """The LIDAR_TOP ``sample_data`` token of an entry: its ``lidar_points``'
        ``sample_data_token``, else the name of its lidarseg mask (``<token>_lidarseg.bin``).

        Raises
        ------
        InputError
            An entry with neither (the infos of an unlabelled split).
        """
        if scene_id not in self._entries:
            self.scene_ids("all")
        if scene_id not in self._entries:
            raise InputError(f"{self.root}: no info entry with token {scene_id!r}")
        e, ipath = self._entries[scene_id]
        lidar = e.get("lidar_points") if isinstance(e.get("lidar_points"), dict) else {}
        if lidar.get("sample_data_token"):
            return str(lidar["sample_data_token"])
        mask = Path(str(e.get("pts_semantic_mask_path") or "")).name
        if mask.endswith("_lidarseg.bin"):
            return mask[:-len("_lidarseg.bin")]
        raise InputError(f"{ipath}: entry {scene_id} names no LIDAR_TOP sample_data token "
                         "(lidar_points.sample_data_token or a lidarseg mask); export from "
                         "the v1.0 release layout instead")

    def read(self, scene_id: str) -> Scene:
        if scene_id not in self._entries:
            self.scene_ids("all")
        if scene_id not in self._entries:
            raise InputError(f"{self.root}: no info entry with token {scene_id!r}")
        e, ipath = self._entries[scene_id]
        try:
            lidar = e["lidar_points"]
            lpath = self._find(lidar["lidar_path"], "LIDAR_TOP")
            n_feats = int(lidar.get("num_pts_feats", 5))
            if n_feats < 4:
                raise ValueError(f"num_pts_feats={n_feats} < 4 (need x y z intensity)")
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as exc:
            raise CorruptFileError(f"{ipath}: malformed lidar_points of {scene_id} ({exc})") from None
        pts = read_binary(lpath, np.float32, n_feats, what=f"nuScenes LiDAR sweep (float32 x "
                          f"{n_feats})")
        if pts.shape[0] == 0:
            raise CorruptFileError(f"{lpath}: empty sweep (0 points)")
        check_finite(lpath, pts[:, :4], "nuScenes LiDAR sweep (x y z intensity)")
        labels = None
        if e.get("pts_semantic_mask_path"):
            spath = self._find(e["pts_semantic_mask_path"], "lidarseg")
            raw = read_binary(spath, np.uint8, 1, expected_rows=pts.shape[0],
                              what="nuScenes lidarseg labels (uint8 per point)")
            labels = nuscenes_labels(raw, source=str(spath))
            if self.max_distance is not None:
                labels[np.linalg.norm(pts[:, :3], axis=1) > self.max_distance] = -1
        frames = []
        if self.load_frames:
            for ch in NUSCENES_CAMERAS:
                images = e.get("images") or {}
                cam = images.get(ch) if isinstance(images, dict) else None
                if cam is None:
                    continue
                try:
                    l2c = np.asarray(cam["lidar2cam"], dtype=np.float64)
                    k = np.asarray(cam["cam2img"], dtype=np.float64)
                    img = str(cam["img_path"])
                except (KeyError, TypeError, ValueError) as exc:
                    raise CorruptFileError(f"{ipath}: images[{ch}] of {scene_id} lacks "
                                           f"lidar2cam/cam2img/img_path ({exc})") from None
                if (l2c.shape != (4, 4) or not np.all(np.isfinite(l2c))
                        or abs(np.linalg.det(l2c)) < 1e-12):
                    raise CorruptFileError(f"{ipath}: images[{ch}].lidar2cam of {scene_id} is not "
                                           f"a finite invertible 4x4 matrix")
                frames.append(_frame(self._find(img, ch), k, np.linalg.inv(l2c), self.image_size,
                                     ch, source=ipath))
        return Scene(name=scene_id, xyz=pts[:, :3], rgb=_points_rgb(pts), labels=labels,
                     frames=frames, class_names=NUSCENES_CLASSES)


# ------------------------------------------------------------------------- registry
from logosp.data.registry import Dataset, Flag  # noqa: E402  (imported lazily by the registry)

#: nuScenes in the registry (:mod:`logosp.data.registry`). Paper: points within 0.2 m of the
#: plane are ground (the authors' script uses 0.1).
DATASET = Dataset(
    name="nuscenes", title="nuScenes-lidarseg",
    formats={"raw": NuScenesReader, "info": NuScenesInfoReader},
    layouts={"raw": ("v1.0-*/sample.json",), "info": ("*.pkl",)},
    splits=("train", "val"), classes=NUSCENES_CLASSES, frames=True, labels=True,
    intensity=True, image_size=(448, 798),
    superpoints={"method": "ransac_euclidean", "voxel_size": 0.15,
                 "distance_threshold": 0.2, "cluster_radius": 0.2},
    flags=(Flag("--version", "version",
                "v1.0-mini, v1.0-trainval or v1.0-test (default: the one under --root)"),))
