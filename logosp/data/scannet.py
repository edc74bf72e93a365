"""ScanNet v2 readers: the raw release layout and the detection toolkit's export.

Raw layout (what ``download-scannet.py`` and the ``.sens`` reader produce)::

    ROOT/scannetv2-labels.combined.tsv
    ROOT/scannetv2_{train,val,test}.txt              # optional split lists
    ROOT/scans/<scene>/<scene>_vh_clean_2.ply        # mesh vertices x y z red green blue
    ROOT/scans/<scene>/<scene>_vh_clean_2.0.010000.segs.json
    ROOT/scans/<scene>/<scene>.aggregation.json      # (or <scene>_vh_clean.aggregation.json)
    ROOT/scans/<scene>/<scene>.txt                   # axisAlignment = 16 numbers
    ROOT/scans/<scene>/color/<i>.jpg  depth/<i>.png  pose/<i>.txt
    ROOT/scans/<scene>/intrinsic/intrinsic_color.txt intrinsic_depth.txt

(``scans_test/`` holds unlabelled test scenes; scene folders directly under ``ROOT`` work
too.) Labels follow the benchmark: each vertex's segment → its aggregation group's raw
category → NYU40 id through the tsv → one of the 20 evaluated classes
(:data:`~logosp.data.classes.SCANNET_NYU40_IDS`), anything else ``-1``.

Toolkit layout (the real sample in ``../shared/data/scannet``)::

    ROOT/<scene>/vert.npy                 # float32 (N, 6) x y z r g b, axis-aligned
    ROOT/<scene>/sem_label_nyu40.npy      # NYU40 id per vertex, 0 = unannotated
    ROOT/<scene>/scannet_infos.pkl        # intrinsics, raw camera-to-world poses, annos
    ROOT/<scene>/color/<i>.jpg

or mmdetection3d's ``ROOT/scannet_instance_data/<scene>_{vert,sem_label}.npy`` with
``ROOT/scannet_infos_<split>.pkl`` and ``ROOT/posed_images/<scene>/``.

``ROOT`` (and ``label_map_file``, ``frames_root``) may be a bucket prefix (``s3://``,
``gs://``, :mod:`logosp.utils.fs`): every file is read from the bucket into memory, one
object at a time, never copied to a local disk first.
"""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from logosp.data.io import (
    check_image_size,
    _natural_key,
    read_image,
    read_json,
    read_matrix_txt,
    read_npy,
    read_pickle,
    read_ply_vertices,
    read_png_uint16,
    require_file,
)
from logosp.data.classes import SCANNET_CLASSES, SCANNET_NYU40_IDS
from logosp.data.scene import Frame, Scene
from logosp.exceptions import CorruptFileError, InputError, LogospError
from logosp.utils.fs import as_path

__all__ = [
    "ScanNetRawReader",
    "ScanNetToolkitReader",
    "read_scannet_label_map",
    "nyu40_to_scannet20",
]

log = logging.getLogger("logosp.data")

_SPLITS = ("train", "val", "test", "all")
LABEL_MAP_FILE = "scannetv2-labels.combined.tsv"


def nyu40_to_scannet20(nyu40_ids) -> np.ndarray:
    """Map NYU40 ids (0 = unannotated, 1..40) to the 20 evaluated classes, others ``-1``.

    Parameters
    ----------
    nyu40_ids : array-like of int, shape (N,)

    Returns
    -------
    labels : ndarray of shape (N,), dtype int64
        Index into :data:`~logosp.data.classes.SCANNET_CLASSES`, or -1.

    Raises
    ------
    InputError
        An id outside 0..40.

    Examples
    --------
    >>> nyu40_to_scannet20([0, 1, 2, 13, 39]).tolist()
    [-1, 0, 1, -1, 19]
    """
    ids = np.asarray(nyu40_ids)
    if ids.size and (ids.min() < 0 or ids.max() > 40):
        bad = ids[(ids < 0) | (ids > 40)]
        raise InputError(f"nyu40_ids: NYU40 ids must lie in 0..40 (0 = unannotated); got "
                         f"{np.unique(bad)[:10].tolist()}")
    lut = np.full(41, -1, dtype=np.int64)
    lut[list(SCANNET_NYU40_IDS)] = np.arange(len(SCANNET_NYU40_IDS))
    return lut[ids.astype(np.int64)]


def read_scannet_label_map(path, *, label_from: str = "raw_category",
                           label_to: str = "nyu40id") -> dict:
    """Read ``scannetv2-labels.combined.tsv`` as ``{raw category: NYU40 id}``.

    Parameters
    ----------
    path : str or PathLike
    label_from, label_to : str
        Column names (the benchmark uses ``raw_category`` → ``nyu40id``).

    Returns
    -------
    mapping : dict of str to int
    """
    path = require_file(path, f"ScanNet label map ({LABEL_MAP_FILE})")
    try:
        # Read whole (a local file or an object, one request): csv wants untranslated
        # newlines, as open(newline="") gives.
        with io.StringIO(path.read_bytes().decode("utf-8"), newline="") as fh:
            reader = csv.DictReader(fh, delimiter="\t")
            cols = reader.fieldnames or []
            if label_from not in cols or label_to not in cols:
                raise CorruptFileError(f"{path}: label map needs columns {label_from!r} and "
                                       f"{label_to!r}; has {cols}")
            mapping = {}
            for i, row in enumerate(reader, start=2):
                try:
                    mapping[row[label_from]] = int(row[label_to])
                except (TypeError, ValueError):
                    raise CorruptFileError(f"{path}: line {i}: {label_to}={row[label_to]!r} is "
                                           "not an integer") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise CorruptFileError(f"{path}: not a UTF-8 tab-separated label map ({exc})") from None
    return mapping


def _read_axis_alignment(path: Path) -> np.ndarray:
    """The ``axisAlignment`` 4x4 matrix of a ``<scene>.txt`` (identity when absent)."""
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise CorruptFileError(f"{path}: scene meta file is not text ({exc})") from None
    for line in text.splitlines():
        if line.strip().startswith("axisAlignment"):
            try:
                values = np.array(line.split("=", 1)[1].split(), dtype=np.float64)
            except (IndexError, ValueError):
                raise CorruptFileError(f"{path}: malformed axisAlignment line {line!r}") from None
            if values.size != 16:
                raise CorruptFileError(f"{path}: axisAlignment has {values.size} numbers, "
                                       "expected 16")
            return values.reshape(4, 4)
    return np.eye(4)


def scale_intrinsics(k: np.ndarray, src_wh, dst_wh) -> np.ndarray:
    """The 3x3 pinhole intrinsics ``k`` of an image of size ``src_wh`` (width, height)
    rescaled to an image of size ``dst_wh``; float64."""
    k = np.array(k[:3, :3], dtype=np.float64)
    sx, sy = dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]
    k[0] *= sx
    k[1] *= sy
    return k


def _check_stride(frame_stride) -> int:
    if isinstance(frame_stride, bool) or not isinstance(frame_stride, (int, np.integer)) or frame_stride < 1:
        raise InputError(f"frame_stride: expected a positive int, got {frame_stride!r}")
    return int(frame_stride)


def _valid_pose(path, pose) -> bool:
    """False (with a log line) for ScanNet's invalid poses: any non-finite entry."""
    if not np.all(np.isfinite(pose)):
        log.debug("%s: invalid pose (non-finite entries); frame skipped", path)
        return False
    return True


class ScanNetRawReader:
    """Read ScanNet v2 scenes from the raw release layout.

    Parameters
    ----------
    root : str or PathLike
        Folder holding ``scans/`` (or scene folders) and the label map tsv.
    frame_stride : int, default=20
        Keep frames whose numeric id is a multiple of this (the authors use every 20th
        frame). Works on full ``.sens`` exports and on ones already exported with a skip.
    load_frames : bool, default=True
        Read posed frames when ``color/`` and ``pose/`` exist.
    camera : {"depth", "color"}, default="depth"
        ``"depth"``: colour images resized to the depth camera's resolution with
        ``intrinsic_depth.txt`` (the usual ScanNet practice, and the authors': fx = fy ≈ 577.9,
        cx = 319.5, cy = 239.5 at 640x480). ``"color"``: native colour images with
        ``intrinsic_color.txt`` (depth then sampled proportionally, which is approximate
        because the two cameras differ slightly).
    image_size : (width, height), optional
        Final image size (the authors store 320x240); intrinsics are scaled to it. Depth
        keeps its own resolution.
    align_axes : bool, default=False
        Apply ``axisAlignment`` from ``<scene>.txt`` to the vertices and the poses (as the
        detection toolkit does). Off by default: the authors' segmentation code works in the
        raw mesh frame.
    label_map_file : str or PathLike, optional
        Default ``ROOT/scannetv2-labels.combined.tsv``.
    frames_root : str or PathLike, optional
        Where the ``.sens`` exports live as ``<frames_root>/<scene>/{color,depth,pose,
        intrinsic}``; default inside each scene folder.

    Notes
    -----
    Frames with a non-finite pose (real ScanNet marks tracking failures with ``-inf``) are
    skipped and logged on the ``logosp.data`` logger. A colour frame whose pose or depth
    file is missing raises, naming the file. Depth is stored in metres (uint16 mm / 1000).
    """

    dataset = "scannet"
    format = "raw"
    splits = _SPLITS

    def __init__(self, root, *, frame_stride: int = 20, load_frames: bool = True,
                 camera: str = "depth", image_size: Optional[Sequence[int]] = None,
                 align_axes: bool = False, label_map_file=None, frames_root=None):
        self.root = as_path(root)  # a folder or a bucket prefix (s3://, gs://)
        if not self.root.is_dir():
            raise InputError(f"root: {self.root} is not a directory (expected the ScanNet "
                             "folder holding scans/)")
        self.frame_stride = _check_stride(frame_stride)
        self.load_frames = bool(load_frames)
        if camera not in ("depth", "color"):
            raise InputError(f"camera: expected 'depth' or 'color', got {camera!r}")
        self.camera = camera
        self.image_size = check_image_size(image_size)
        self.align_axes = bool(align_axes)
        self.label_map_file = (as_path(label_map_file) if label_map_file
                               else self.root / LABEL_MAP_FILE)
        self.frames_root = as_path(frames_root) if frames_root else None
        self._label_map = None

    def has_frames(self, scene_ids) -> bool:
        """True when frames are read (``options()["load_frames"]``: asked for, and the
        layout holds posed images)."""
        return bool(self.options()["load_frames"]) and bool(list(scene_ids))

    def options(self) -> dict:
        """The settings that shape the scenes (for resume checks and summaries)."""
        return {"frame_stride": self.frame_stride, "load_frames": self.load_frames,
                "camera": self.camera, "image_size": self.image_size,
                "align_axes": self.align_axes}

    # ------------------------------------------------------------------ listing
    def _scene_dirs(self) -> dict:
        found = {}
        for parent in (self.root / "scans", self.root / "scans_test", self.root):
            if not parent.is_dir():
                continue
            for d in sorted(parent.iterdir()):
                # The mesh's own check only (no is_dir first): on a bucket each check is
                # a request, and a file is never a folder holding a mesh.
                if (d / f"{d.name}_vh_clean_2.ply").is_file():
                    found.setdefault(d.name, d)
        return found

    def scene_ids(self, split: str = "all") -> list:
        """Scene ids of ``split``: ``train``/``val``/``test`` from ``scannetv2_<split>.txt``
        in ROOT (only the scenes present), or ``all`` scenes found."""
        if split not in _SPLITS:
            raise InputError(f"split: expected one of {_SPLITS} for ScanNet, got {split!r}")
        dirs = self._scene_dirs()
        if split == "all":
            return sorted(dirs)
        listing = self.root / f"scannetv2_{split}.txt"
        if not listing.is_file():
            raise InputError(f"{listing}: missing ScanNet split list for split {split!r} (the "
                             "benchmark's scannetv2_<split>.txt); use split='all' or add it")
        wanted = [s.strip() for s in listing.read_text().split() if s.strip()]
        missing = [s for s in wanted if s not in dirs]
        if missing:
            log.warning("%s: %d of %d scenes not found under %s (first: %s)", listing,
                        len(missing), len(wanted), self.root, missing[0])
        return [s for s in wanted if s in dirs]

    def _scene_dir(self, scene_id: str) -> Path:
        for parent in (self.root / "scans", self.root / "scans_test", self.root):
            d = parent / scene_id
            if d.is_dir():
                return d
        raise InputError(f"{self.root}: no scene folder {scene_id!r} under scans/, scans_test/ "
                         "or the root")

    # ------------------------------------------------------------------ reading
    def label_map(self) -> dict:
        if self._label_map is None:
            self._label_map = read_scannet_label_map(self.label_map_file)
        return self._label_map

    def read_labels(self, scene_dir: Path, n_vertices: int) -> Optional[np.ndarray]:
        """Per-vertex evaluated class ids (int64, -1 ignore), or None for unlabelled scenes."""
        sid = scene_dir.name
        segs_path = scene_dir / f"{sid}_vh_clean_2.0.010000.segs.json"
        agg_path = next((p for p in (scene_dir / f"{sid}.aggregation.json",
                                     scene_dir / f"{sid}_vh_clean.aggregation.json") if p.is_file()),
                        None)
        if agg_path is None and not segs_path.is_file():
            return None  # a test scene: no annotation
        if agg_path is None:
            raise InputError(f"{scene_dir / (sid + '.aggregation.json')}: missing ScanNet "
                             f"aggregation file (segments exist in {segs_path.name})")
        segs = read_json(segs_path, what="ScanNet segments file")
        agg = read_json(agg_path, what="ScanNet aggregation file")
        try:
            seg = np.asarray(segs["segIndices"], dtype=np.int64)
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise CorruptFileError(f"{segs_path}: missing or malformed segIndices "
                                   f"({type(exc).__name__}: {exc})") from None
        groups = agg.get("segGroups") if isinstance(agg, dict) else None
        if not isinstance(groups, list) or not all(isinstance(g, dict) for g in groups):
            raise CorruptFileError(f"{agg_path}: missing or malformed segGroups (expected a "
                                   "list of objects)")
        if seg.ndim != 1 or seg.shape[0] != n_vertices:
            raise CorruptFileError(f"{segs_path}: {seg.shape[0] if seg.ndim == 1 else seg.shape} "
                                   f"segment indices for {n_vertices} mesh vertices")
        mapping = self.label_map()
        lut = nyu40_to_scannet20(np.arange(41))
        uniq, inv = np.unique(seg, return_inverse=True)
        seg_label = np.full(len(uniq), -1, dtype=np.int64)
        for g in groups:  # later groups win on overlap, as in the benchmark's export code
            try:
                label, segments = g["label"], np.asarray(g["segments"], dtype=np.int64)
                if segments.ndim != 1 or not isinstance(label, str):
                    raise ValueError("label must be a string and segments a list of ints")
            except (KeyError, TypeError, ValueError, OverflowError) as exc:
                raise CorruptFileError(f"{agg_path}: malformed segGroup ({exc})") from None
            if label not in mapping:
                raise CorruptFileError(
                    f"{agg_path}: raw category {label!r} (object {g.get('objectId')}) is not in "
                    f"the label map {self.label_map_file}")
            nyu = mapping[label]
            if not 0 <= nyu <= 40:
                raise CorruptFileError(f"{self.label_map_file}: NYU40 id {nyu} of {label!r} is "
                                       "outside 0..40")
            pos = np.searchsorted(uniq, segments)
            ok = (pos < len(uniq)) & (uniq[np.minimum(pos, len(uniq) - 1)] == segments)
            if not ok.all():
                raise CorruptFileError(f"{agg_path}: object {g.get('objectId')} ({label!r}) "
                                       f"refers to segment ids absent from {segs_path.name}: "
                                       f"{segments[~ok][:5].tolist()}")
            seg_label[pos] = lut[nyu]
        return seg_label[inv]

    def read_frames(self, scene_dir: Path, transform: Optional[np.ndarray]) -> list:
        """The posed frames of a scene (possibly empty), poses left-multiplied by ``transform``."""
        fdir = self.frames_root / scene_dir.name if self.frames_root else scene_dir
        cdir, pdir, ddir = fdir / "color", fdir / "pose", fdir / "depth"
        if not cdir.is_dir():
            return []
        if not pdir.is_dir():
            raise InputError(f"{pdir}: missing pose folder for the frames in {cdir}")
        colors = sorted((p for p in cdir.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")
                         and p.stem.isdigit()), key=_natural_key)
        colors = [p for p in colors if int(p.stem) % self.frame_stride == 0]
        if not colors:
            return []
        has_depth = ddir.is_dir()
        use_depth_cam = self.camera == "depth" and has_depth
        k_name = "intrinsic_depth.txt" if use_depth_cam else "intrinsic_color.txt"
        k_full = read_matrix_txt(fdir / "intrinsic" / k_name, (4, 4), what="ScanNet intrinsics")
        frames = []
        for cpath in colors:
            ppath = pdir / f"{cpath.stem}.txt"
            if not ppath.is_file():
                raise InputError(f"{ppath}: missing pose of frame {cpath}")
            pose = read_matrix_txt(ppath, (4, 4), what="ScanNet pose")
            if not _valid_pose(ppath, pose):
                continue
            depth = None
            if has_depth:
                dpath = ddir / f"{cpath.stem}.png"
                if not dpath.is_file():
                    raise InputError(f"{dpath}: missing depth of frame {cpath}")
                depth = read_png_uint16(dpath).astype(np.float32) / 1000.0
            image = read_image(cpath)
            native = (image.shape[1], image.shape[0])
            # The intrinsics file describes the camera at its own resolution: the depth
            # map's for the depth camera, the colour image's otherwise.
            cam_wh = (depth.shape[1], depth.shape[0]) if use_depth_cam else native
            k = k_full[:3, :3].copy()
            out_wh = self.image_size or cam_wh
            if out_wh != native:
                image = read_image(cpath, size=out_wh)
            k = scale_intrinsics(k, cam_wh, out_wh)
            if transform is not None:
                pose = transform @ pose
            try:
                frames.append(Frame(image=image, intrinsics=k, cam_to_world=pose, depth=depth,
                                    name=cpath.stem))
            except InputError as exc:
                raise CorruptFileError(f"{ppath} (intrinsics {fdir / 'intrinsic' / k_name}): "
                                       f"{exc}") from None
        if not frames:
            log.warning("%s: all %d poses of the selected frames are invalid (non-finite); "
                        "scene %s is kept without frames", pdir, len(colors), scene_dir.name)
        return frames

    def read(self, scene_id: str) -> Scene:
        """Read one scene into a validated :class:`~logosp.data.Scene`."""
        d = self._scene_dir(scene_id)
        ply = require_file(d / f"{scene_id}_vh_clean_2.ply", "ScanNet mesh (<scene>_vh_clean_2.ply)")
        xyz, rgb = read_ply_vertices(ply, require_colors=True)
        if xyz.shape[0] == 0:
            raise CorruptFileError(f"{ply}: the mesh has no vertices (empty scene)")
        labels = self.read_labels(d, xyz.shape[0])
        transform = None
        if self.align_axes:
            meta = require_file(d / f"{scene_id}.txt", "ScanNet scene meta file with axisAlignment")
            transform = _read_axis_alignment(meta)
            xyz = (xyz.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)
        frames = self.read_frames(d, transform) if self.load_frames else []
        return Scene(name=scene_id, xyz=xyz, rgb=rgb, labels=labels, frames=frames,
                     class_names=SCANNET_CLASSES)


class ScanNetToolkitReader:
    """Read ScanNet scenes exported by the detection toolkit (``vert.npy`` + infos pickle).

    Parameters
    ----------
    root : str or PathLike
        Folder of per-scene folders (the real sample's layout) or mmdetection3d's data root
        (``scannet_instance_data/``, ``scannet_infos_<split>.pkl``, ``posed_images/``).
    aligned : bool, default=True
        Whether the exported vertices are axis-aligned (the sample's are; the infos poses are
        always in raw mesh coordinates). When true every pose becomes
        ``axis_align_matrix @ pose`` so frames and points share a frame.
    frame_stride : int, default=1
        Keep every ``frame_stride``-th frame listed in the infos (the export is already sparse).
    load_frames : bool, default=True
    image_size : (width, height), optional
        Resize images, scaling the intrinsics.

    Notes
    -----
    A depth map ``<stem>.png`` (uint16 mm) next to a frame's image is read when present.
    Frames with non-finite poses are skipped (logged).
    """

    dataset = "scannet"
    format = "toolkit"
    splits = _SPLITS

    def __init__(self, root, *, aligned: bool = True, frame_stride: int = 1,
                 load_frames: bool = True, image_size: Optional[Sequence[int]] = None):
        self.root = as_path(root)  # a folder or a bucket prefix (s3://, gs://)
        if not self.root.is_dir():
            raise InputError(f"root: {self.root} is not a directory")
        self.aligned = bool(aligned)
        self.frame_stride = _check_stride(frame_stride)
        self.load_frames = bool(load_frames)
        self.image_size = check_image_size(image_size)
        self._infos = None

    def has_frames(self, scene_ids) -> bool:
        """True when frames are read (``options()["load_frames"]``: asked for, and the
        layout holds posed images)."""
        return bool(self.options()["load_frames"]) and bool(list(scene_ids))

    def options(self) -> dict:
        return {"aligned": self.aligned, "frame_stride": self.frame_stride,
                "load_frames": self.load_frames, "image_size": self.image_size}

    def _files(self, scene_id: str) -> dict:
        d = self.root / scene_id
        if (d / "vert.npy").is_file():
            sem = next((p for p in (d / "sem_label_nyu40.npy", d / "sem_label.npy") if p.is_file()), None)
            return {"dir": d, "vert": d / "vert.npy", "sem": sem, "info": d / "scannet_infos.pkl"}
        for base in (self.root / "scannet_instance_data", self.root):
            v = base / f"{scene_id}_vert.npy"
            if v.is_file():
                sem = base / f"{scene_id}_sem_label.npy"
                return {"dir": self.root, "vert": v, "sem": sem if sem.is_file() else None,
                        "info": None, "align": base / f"{scene_id}_axis_align_matrix.npy"}
        raise InputError(f"{self.root}: no toolkit export of scene {scene_id!r} (looked for "
                         f"{scene_id}/vert.npy and scannet_instance_data/{scene_id}_vert.npy)")

    def scene_ids(self, split: str = "all") -> list:
        """Scenes found under ROOT; ``train``/``val``/``test`` restrict to the scenes of
        ``scannet_infos_<split>.pkl`` or ``scannetv2_<split>.txt``."""
        if split not in _SPLITS:
            raise InputError(f"split: expected one of {_SPLITS} for ScanNet, got {split!r}")
        found = set()
        for d in self.root.iterdir():
            if (d / "vert.npy").is_file():  # one check per entry (a request on a bucket)
                found.add(d.name)
        for base in (self.root / "scannet_instance_data", self.root):
            if base.is_dir():
                found.update(p.name[:-len("_vert.npy")] for p in base.glob("*_vert.npy"))
        if split == "all":
            return sorted(found)
        pkl = self.root / f"scannet_infos_{split}.pkl"
        txt = self.root / f"scannetv2_{split}.txt"
        if pkl.is_file():
            wanted = [_info_scene(i, pkl) for i in _info_list(read_pickle(pkl, what="infos"), pkl)]
        elif txt.is_file():
            wanted = txt.read_text().split()
        else:
            raise InputError(f"{self.root}: no split list for {split!r} (need {pkl.name} or "
                             f"{txt.name}); use split='all'")
        return [s for s in wanted if s in found]

    def _info(self, scene_id: str, files: dict) -> Optional[dict]:
        if files.get("info") is not None and files["info"].is_file():
            path = files["info"]
            infos = _info_list(read_pickle(path, what="ScanNet infos"), path)
            match = [i for i in infos if _info_scene(i, path) == scene_id]
            if not match and len(infos) == 1:
                match = infos
            return (match[0], path) if match else None
        if self._infos is None:
            self._infos = {}
            for path in sorted(self.root.glob("scannet_infos*.pkl")):
                for i in _info_list(read_pickle(path, what="ScanNet infos"), path):
                    self._infos.setdefault(_info_scene(i, path), (i, path))
        return self._infos.get(scene_id)

    def _image_path(self, rel: str, scene_id: str, files: dict) -> Path:
        rel = Path(rel)
        cands = [self.root / rel, files["dir"] / rel, files["dir"] / "color" / rel.name,
                 self.root / "posed_images" / scene_id / rel.name]
        for c in cands:
            if c.is_file():
                return c
        raise InputError(f"{cands[0]}: missing frame image listed in the infos (also looked in "
                         f"{files['dir'] / 'color'})")

    def read(self, scene_id: str) -> Scene:
        files = self._files(scene_id)
        vert = read_npy(files["vert"], what="ScanNet vertices ((N, 6) x y z r g b)", kinds="fiu",
                        min_columns=6, finite=True)
        if vert.shape[0] == 0:
            raise CorruptFileError(f"{files['vert']}: no vertices (empty scene)")
        labels = None
        if files["sem"] is not None:
            sem = read_npy(files["sem"], what="ScanNet NYU40 labels", kinds="iu",
                           ndim=(1, 2)).reshape(-1)
            if sem.shape[0] != vert.shape[0]:
                raise CorruptFileError(f"{files['sem']}: {sem.shape[0]} labels for "
                                       f"{vert.shape[0]} vertices")
            try:
                labels = nyu40_to_scannet20(sem)
            except InputError as exc:
                raise CorruptFileError(f"{files['sem']}: {exc}") from None
        rgb = vert[:, 3:6]
        if rgb.min() < 0 or rgb.max() > 255:
            raise CorruptFileError(f"{files['vert']}: colours outside [0, 255]")
        frames = []
        found = self._info(scene_id, files) if self.load_frames else None
        if found is not None:
            info, ipath = found
            try:
                frames = self._frames(scene_id, info, ipath, files)
            except LogospError:
                raise
            except (TypeError, ValueError, KeyError, IndexError, AttributeError) as exc:
                # Entries of the wrong type inside the infos (a path that is a number, ...).
                raise CorruptFileError(f"{ipath}: malformed infos of {scene_id!r} "
                                       f"({type(exc).__name__}: {exc})") from None
            _warn_no_frames(scene_id, ipath, info, frames)
        return Scene(name=scene_id, xyz=vert[:, :3].astype(np.float32),
                     rgb=np.round(rgb).astype(np.uint8), labels=labels, frames=frames,
                     class_names=SCANNET_CLASSES)

    def _frames(self, scene_id, info, ipath, files) -> list:
        try:
            k = np.asarray(info["intrinsics"], dtype=np.float64)
            poses = [np.asarray(p, dtype=np.float64) for p in info["extrinsics"]]
            paths = list(info["img_paths"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CorruptFileError(f"{ipath}: infos of {scene_id!r} lack intrinsics/extrinsics/"
                                   f"img_paths ({exc})") from None
        if len(poses) != len(paths):
            raise CorruptFileError(f"{ipath}: {len(poses)} poses for {len(paths)} images")
        align = np.eye(4)
        if self.aligned:
            if isinstance(info.get("annos"), dict) and "axis_align_matrix" in info["annos"]:
                align = np.asarray(info["annos"]["axis_align_matrix"], dtype=np.float64)
            elif files.get("align") is not None and files["align"].is_file():
                align = read_npy(files["align"], what="axis_align_matrix", kinds="f",
                                 finite=True).astype(np.float64)
            else:
                raise CorruptFileError(f"{ipath}: no axis_align_matrix for {scene_id!r}; the "
                                       "aligned vertices cannot be matched to the raw poses "
                                       "(pass aligned=False if the vertices are raw)")
            if align.shape != (4, 4):
                raise CorruptFileError(f"{ipath}: axis_align_matrix has shape {align.shape}")
        frames = []
        for i in range(0, len(paths), self.frame_stride):
            img_path = self._image_path(paths[i], scene_id, files)
            pose = poses[i]
            if pose.shape != (4, 4):
                raise CorruptFileError(f"{ipath}: pose {i} has shape {pose.shape}")
            if not _valid_pose(f"{ipath} pose {i}", pose):
                continue
            image = read_image(img_path)
            native = (image.shape[1], image.shape[0])
            kk = k[:3, :3]
            if self.image_size and self.image_size != native:
                image = read_image(img_path, size=self.image_size)
                kk = scale_intrinsics(k, native, self.image_size)
            dpath = img_path.with_suffix(".png")
            depth = None
            if dpath.is_file() and dpath != img_path:
                depth = read_png_uint16(dpath).astype(np.float32) / 1000.0
            try:
                frames.append(Frame(image=image, intrinsics=kk, cam_to_world=align @ pose,
                                    depth=depth, name=img_path.stem))
            except InputError as exc:
                raise CorruptFileError(f"{ipath}: frame {i} of {scene_id!r}: {exc}") from None
        return frames


def _warn_no_frames(scene_id, ipath, info, frames) -> None:
    """Warn when a scene lists frames but none has a valid pose: it is kept without frames
    (features then mark all its points unseen) rather than failing later."""
    listed = len(info.get("extrinsics", ())) if isinstance(info, dict) else 0
    if listed and not frames:
        log.warning("%s: all %d poses of scene %r are invalid (non-finite); the scene is "
                    "kept without frames", ipath, listed, scene_id)


def _info_list(obj, path) -> list:
    if isinstance(obj, dict):
        obj = obj.get("data_list", obj.get("infos"))
    if not isinstance(obj, list):
        raise CorruptFileError(f"{path}: expected a list of per-scene infos")
    return obj


def _info_scene(info, path) -> str:
    try:
        return str(info["point_cloud"]["lidar_idx"])
    except (KeyError, TypeError):
        raise CorruptFileError(f"{path}: an info entry lacks point_cloud.lidar_idx") from None


# ------------------------------------------------------------------------- registry
from logosp.data.registry import Dataset  # noqa: E402  (registry imports this module lazily)

#: ScanNet v2 in the registry (:mod:`logosp.data.registry`).
DATASET = Dataset(
    name="scannet", title="ScanNet v2",
    formats={"raw": ScanNetRawReader, "toolkit": ScanNetToolkitReader},
    layouts={"raw": ("scans", "*/*_vh_clean_2.ply"),
             "toolkit": ("*/vert.npy", "*_vert.npy", "scannet_instance_data")},
    splits=("train", "val"), classes=SCANNET_CLASSES, frames=True, labels=True,
    image_size=(952, 1274))
