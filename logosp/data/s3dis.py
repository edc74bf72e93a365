"""S3DIS reader: ``Stanford3dDataset_v1.2[_Aligned_Version]`` rooms, with 2D-3D-S frames.

Layout::

    ROOT/Area_<N>/<room>/Annotations/<class>_<k>.txt   # "x y z r g b" per line
    ROOT/Area_<N>/Area_<N>_alignmentAngle.txt          # "<room> <degrees>" per line
    FRAMES/area_<N>/data/rgb/camera_<id>_<room>_frame_<i>_domain_rgb.png
    FRAMES/area_<N>/data/depth/..._domain_depth.png    # uint16, 1/512 m, 65535 = none
    FRAMES/area_<N>/data/pose/..._domain_pose.json     # camera_k_matrix, camera_rt_matrix

(``FRAMES`` is the 2D-3D-S ``Stanford2d3dDataset_noXYZ`` folder; Area 5 is split there
into ``area_5a`` and ``area_5b``.) A room's points are the concatenation of its annotation
files in sorted order; the file's class prefix gives the label among the 12 evaluated
classes (:data:`~logosp.data.classes.S3DIS_CLASSES`); ``clutter`` and ``stairs`` (found in a
few rooms) are ignore (-1), as GrowSP and LogoSP treat them.

Scene names are ``Area_<N>_<room>`` (e.g. ``Area_5_office_1``). Splits: ``all``,
``area_<N>`` (one area), ``train``/``val`` (the Area-5 protocol: val = Area 5), and
``fold_<K>_train``/``fold_<K>_val`` for the 6-fold protocol (fold K validates on Area K).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Optional

import numpy as np

from logosp.data.io import check_finite, read_image, read_json, read_png_uint16
from logosp.data.classes import S3DIS_CLASSES
from logosp.data.scene import Frame, Scene
from logosp.exceptions import CorruptFileError, InputError

__all__ = ["S3DISReader", "S3DIS_IGNORED_CLASSES", "s3dis_split_areas"]

log = logging.getLogger("logosp.data")

#: Annotation prefixes read as ignore (-1).
S3DIS_IGNORED_CLASSES = ("clutter", "stairs")
_AREAS = (1, 2, 3, 4, 5, 6)
_CONTROL = bytes(range(0, 9)) + bytes((11, 12)) + bytes(range(14, 32)) + b"\x7f"
_DEPTH_UNITS = 512.0  # 2D-3D-S depth: 1/512 m per unit
_DEPTH_MISSING = 65535


def s3dis_split_areas(split: str) -> tuple:
    """Areas of an S3DIS split name (see the module docstring).

    Examples
    --------
    >>> s3dis_split_areas("train"), s3dis_split_areas("fold_2_val")
    ((1, 2, 3, 4, 6), (2,))
    """
    if split == "all":
        return _AREAS
    m = re.fullmatch(r"(?:area_?)(\d)", split, flags=re.IGNORECASE)
    if m and int(m.group(1)) in _AREAS:
        return (int(m.group(1)),)
    if split in ("train", "val", "test"):
        split = "fold_5_" + ("train" if split == "train" else "val")
    m = re.fullmatch(r"fold_(\d)_(train|val)", split)
    if m and int(m.group(1)) in _AREAS:
        k = int(m.group(1))
        return tuple(a for a in _AREAS if a != k) if m.group(2) == "train" else (k,)
    raise InputError(f"split: expected all, area_<1-6>, train, val or fold_<1-6>_{{train,val}} "
                     f"for S3DIS, got {split!r}")


def _parse_id(scene_id: str):
    m = re.fullmatch(r"Area_(\d)_(.+)", scene_id)
    if not m:
        raise InputError(f"scene id: expected 'Area_<N>_<room>' like 'Area_5_office_1', got "
                         f"{scene_id!r}")
    return int(m.group(1)), m.group(2)


def _read_points_txt(path: Path) -> np.ndarray:
    """``x y z r g b`` lines as float64 (n, 6); stray control bytes (a known defect of one
    S3DIS file) are removed with a log line."""
    data = path.read_bytes()
    cleaned = data.translate(None, _CONTROL)
    if len(cleaned) != len(data):
        log.warning("%s: removed %d stray control bytes", path, len(data) - len(cleaned))
    tokens = cleaned.split()
    if len(tokens) % 6:
        lines = cleaned.splitlines()
        bad = next((i for i, ln in enumerate(lines, 1) if len(ln.split()) not in (0, 6)), None)
        raise CorruptFileError(f"{path}: expected 6 numbers (x y z r g b) per line; line {bad} "
                               f"has {len(lines[bad - 1].split()) if bad else '?'}")
    try:
        arr = np.array(tokens, dtype=np.float64).reshape(-1, 6)
    except ValueError as exc:
        raise CorruptFileError(f"{path}: non-numeric value ({exc})") from None
    check_finite(path, arr, "S3DIS points (x y z r g b)")
    return arr


class S3DISReader:
    """Read S3DIS rooms, optionally with posed 2D-3D-S frames.

    Parameters
    ----------
    root : str or PathLike
        ``Stanford3dDataset_v1.2_Aligned_Version`` (or the unaligned ``v1.2``) folder.
    frames_root : str or PathLike, optional
        The 2D-3D-S folder (``area_<N>/data/{rgb,depth,pose}``); default a sibling
        ``Stanford2d3dDataset_noXYZ`` when it exists, else no frames.
    aligned : bool, optional
        Whether ``root`` is the Aligned_Version, whose rooms are rotated about their centre by
        their alignment angle relative to the 2D-3D-S camera frame; the poses are then rotated
        the same way (angle ``a`` from ``Area_<N>_alignmentAngle.txt``, rotation
        ``(2 - a/180)·π`` about z, as Pointcept aligns the unaligned release). Default: true
        when ``root``'s name contains ``Aligned``.
    frame_stride : int, default=5
        Keep every ``frame_stride``-th frame of each camera (Pointcept's ``rgb_gap``).
    load_frames : bool, default=True
    image_size : (width, height), optional
        Resize images (the authors feed 1078x1078), scaling the intrinsics.

    Notes
    -----
    Depth is in metres (uint16 / 512, 65535 = no measurement → 0). A frame with a
    non-finite pose is skipped (logged); a frame whose pose or depth file is missing raises.
    """

    dataset = "s3dis"
    format = "raw"
    splits = ("all", "train", "val") + tuple(f"area_{a}" for a in _AREAS) + tuple(
        f"fold_{k}_{s}" for k in _AREAS for s in ("train", "val"))

    def __init__(self, root, *, frames_root=None, aligned: Optional[bool] = None,
                 frame_stride: int = 5, load_frames: bool = True, image_size=None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"root: {self.root} is not a directory (expected "
                             "Stanford3dDataset_v1.2_Aligned_Version)")
        if frames_root is None:
            sib = self.root.parent / "Stanford2d3dDataset_noXYZ"
            frames_root = sib if sib.is_dir() else None
        self.frames_root = Path(frames_root) if frames_root is not None else None
        if self.frames_root is not None and not self.frames_root.is_dir():
            raise InputError(f"frames_root: {self.frames_root} is not a directory")
        self.aligned = ("aligned" in self.root.name.lower()) if aligned is None else bool(aligned)
        if isinstance(frame_stride, bool) or not isinstance(frame_stride, (int, np.integer)) or frame_stride < 1:
            raise InputError(f"frame_stride: expected a positive int, got {frame_stride!r}")
        self.frame_stride = int(frame_stride)
        self.load_frames = bool(load_frames)
        if image_size is not None:
            try:
                image_size = tuple(int(v) for v in image_size)
            except (TypeError, ValueError):
                raise InputError(f"image_size: expected (width, height), got {image_size!r}") from None
            if len(image_size) != 2 or min(image_size) < 1:
                raise InputError(f"image_size: expected positive (width, height), got {image_size!r}")
        self.image_size = image_size

    def has_frames(self, scene_ids) -> bool:
        """True when frames are read (``options()["load_frames"]``: asked for, and the
        layout holds posed images)."""
        return bool(self.options()["load_frames"]) and bool(list(scene_ids))

    def options(self) -> dict:
        return {"aligned": self.aligned, "frame_stride": self.frame_stride,
                "load_frames": self.load_frames and self.frames_root is not None,
                "image_size": self.image_size}

    def scene_ids(self, split: str = "all") -> list:
        ids = []
        for a in s3dis_split_areas(split):
            adir = self.root / f"Area_{a}"
            if adir.is_dir():
                ids += [f"Area_{a}_{d.name}" for d in sorted(adir.iterdir())
                        if (d / "Annotations").is_dir()]
        return ids

    def read(self, scene_id: str) -> Scene:
        area, room = _parse_id(scene_id)
        adir = self.root / f"Area_{area}" / room / "Annotations"
        if not adir.is_dir():
            raise InputError(f"{adir}: missing S3DIS annotation folder of room {scene_id!r}")
        files = sorted(p for p in adir.iterdir() if p.suffix == ".txt")
        if not files:
            raise CorruptFileError(f"{adir}: no annotation files (empty room)")
        parts, labels = [], []
        for f in files:
            cls = f.stem.rsplit("_", 1)[0]
            if cls in S3DIS_CLASSES:
                lab = S3DIS_CLASSES.index(cls)
            elif cls in S3DIS_IGNORED_CLASSES:
                lab = -1
            else:
                raise CorruptFileError(f"{f}: unknown S3DIS class {cls!r} (expected one of "
                                       f"{S3DIS_CLASSES + S3DIS_IGNORED_CLASSES})")
            pts = _read_points_txt(f)
            parts.append(pts)
            labels.append(np.full(len(pts), lab, dtype=np.int64))
        pts = np.concatenate(parts)
        if len(pts) == 0:
            raise CorruptFileError(f"{adir}: annotation files hold no points (empty room)")
        rgb = pts[:, 3:6]
        if rgb.min() < 0 or rgb.max() > 255:
            raise CorruptFileError(f"{adir}: colours outside [0, 255]")
        xyz = pts[:, :3].astype(np.float32)
        frames = self._frames(area, room, xyz) if self.load_frames and self.frames_root else []
        return Scene(name=scene_id, xyz=xyz, rgb=np.round(rgb).astype(np.uint8),
                     labels=np.concatenate(labels), frames=frames, class_names=S3DIS_CLASSES)

    # ------------------------------------------------------------------- frames
    def _alignment(self, area: int, room: str, xyz: np.ndarray) -> np.ndarray:
        """Transform taking 2D-3D-S camera poses into the room's point frame."""
        if not self.aligned:
            return np.eye(4)
        path = self.root / f"Area_{area}" / f"Area_{area}_alignmentAngle.txt"
        if not path.is_file():
            raise InputError(f"{path}: missing alignment angles, needed to place 2D-3D-S frames in "
                             "the Aligned_Version rooms (pass aligned=False for the unaligned "
                             "release)")
        angle = None
        try:
            text = path.read_text()
        except UnicodeDecodeError as exc:
            raise CorruptFileError(f"{path}: alignment angles are not text ({exc})") from None
        for line in text.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] == room:
                try:
                    angle = float(parts[1])
                except ValueError:
                    raise CorruptFileError(f"{path}: angle {parts[1]!r} of {room} is not a number") from None
        if angle is None:
            raise CorruptFileError(f"{path}: no alignment angle for room {room!r}")
        theta = (2.0 - angle / 180.0) * np.pi
        c, s = np.cos(theta), np.sin(theta)
        rot = np.eye(4)
        rot[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        # The rotation is about the room's bounding-box centre, which (for the 90-degree
        # multiples used) is the same before and after rotating.
        centre = (xyz.max(axis=0).astype(np.float64) + xyz.min(axis=0)) / 2
        shift, back = np.eye(4), np.eye(4)
        shift[:3, 3], back[:3, 3] = -centre, centre
        return back @ rot @ shift

    def _frame_files(self, area: int, room: str) -> list:
        areas = [f"area_{area}"] if area != 5 else ["area_5a", "area_5b", "area_5"]
        found = []
        pat = re.compile(rf"camera_(.+?)_{re.escape(room)}_frame_(\d+)_domain_pose\.json")
        for a in areas:
            pdir = self.frames_root / a / "data" / "pose"
            if not pdir.is_dir():
                continue
            for p in pdir.iterdir():
                m = pat.fullmatch(p.name)
                if m:
                    found.append((m.group(1), int(m.group(2)), p))
        found.sort(key=lambda t: (t[0], t[1]))
        keep, count = [], {}
        for cam, i, p in found:
            n = count.get(cam, 0)
            count[cam] = n + 1
            if n % self.frame_stride == 0:
                keep.append((cam, i, p))
        return keep

    def _frames(self, area: int, room: str, xyz: np.ndarray) -> list:
        files = self._frame_files(area, room)
        if not files:
            return []
        align = self._alignment(area, room, xyz)
        frames = []
        for cam, i, ppath in files:
            base = ppath.name[:-len("_domain_pose.json")]
            rgb_path = ppath.parent.parent / "rgb" / f"{base}_domain_rgb.png"
            depth_path = ppath.parent.parent / "depth" / f"{base}_domain_depth.png"
            pose = read_json(ppath, what="2D-3D-S pose")
            try:
                k = np.asarray(pose["camera_k_matrix"], dtype=np.float64)
                rt = np.asarray(pose["camera_rt_matrix"], dtype=np.float64)
            except (KeyError, TypeError, ValueError) as exc:
                raise CorruptFileError(f"{ppath}: lacks camera_k_matrix/camera_rt_matrix ({exc})") from None
            if k.shape != (3, 3) or rt.shape not in ((3, 4), (4, 4)):
                raise CorruptFileError(f"{ppath}: camera_k_matrix {k.shape} / camera_rt_matrix "
                                       f"{rt.shape}, expected (3, 3) / (3, 4)")
            if not np.all(np.isfinite(rt)):
                log.debug("%s: invalid pose (non-finite entries); frame skipped", ppath)
                continue
            w2c = np.eye(4)
            w2c[:3, :] = rt[:3]
            if not rgb_path.is_file():
                raise InputError(f"{rgb_path}: missing rgb image of pose {ppath} (under {self.frames_root})")
            image = read_image(rgb_path)
            native = (image.shape[1], image.shape[0])
            if self.image_size and self.image_size != native:
                image = read_image(rgb_path, size=self.image_size)
                k = k.copy()
                k[0] *= self.image_size[0] / native[0]
                k[1] *= self.image_size[1] / native[1]
            depth = None
            if depth_path.parent.is_dir():
                if not depth_path.is_file():
                    raise InputError(f"{depth_path}: missing depth of frame {rgb_path}")
                raw = read_png_uint16(depth_path)
                depth = np.where(raw == _DEPTH_MISSING, 0, raw).astype(np.float32) / _DEPTH_UNITS
            try:
                frames.append(Frame(image=image, intrinsics=k,
                                    cam_to_world=align @ np.linalg.inv(w2c), depth=depth,
                                    name=f"{cam}_{i}"))
            except (InputError, np.linalg.LinAlgError) as exc:
                raise CorruptFileError(f"{ppath}: not a valid camera ({exc})") from None
        if not frames:
            log.warning("%s: all %d poses of room %s are invalid (non-finite); the room is kept "
                        "without frames", files[0][2].parent, len(files), room)
        return frames


from logosp.data.registry import Dataset  # noqa: E402  (registry imports this module lazily)

#: S3DIS in the registry (:mod:`logosp.data.registry`): one layout, nothing to detect. The
#: authors' S3DIS smoothness (3 degrees), on the finer cut + merge.
DATASET = Dataset(
    name="s3dis", title="S3DIS", formats={"raw": S3DISReader},
    splits=("train", "val"), classes=S3DIS_CLASSES, frames=True, labels=True,
    image_size=(1078, 1078), superpoints={"smoothness_threshold": 3.0})
