"""A scene store on disk: one folder of Parquet shards per scene, written atomically.

Layout::

    STORE/
      store.json                 # format version and dataset attributes (class names, ...)
      manifest.json              # summary of finished scenes, refreshed by write_manifest()
      scenes/<name>/points.parquet   # x y z r g b [label] [nx ny nz]
      scenes/<name>/frames.parquet   # one row per posed frame (image, depth, intrinsics, pose)
      scenes/<name>/<key>.parquet    # per-scene arrays: features, superpoints, ...
      scenes/<name>/scene.json       # completion marker, written last (sizes, checksums)

Every file is written to a temporary sibling and renamed, and ``scene.json`` is written
after the shards it describes, so a killed writer leaves either a finished scene or one
that :meth:`SceneStore.has` reports as missing; a rerun rewrites it. Reading checks each
shard against the marker and raises :class:`~logosp.exceptions.CorruptFileError` naming
the file when it is truncated or unreadable.

``SceneStore("s3://bucket/prefix")`` (or ``gs://``) is an :class:`ObjectSceneStore`: the
same interface on an object store, where objects cannot be renamed or locked, so each
scene's shards go under a version prefix and ``scene.json`` is the commit object (its
docstring has the layout and the one-writer-per-scene rule).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import stat
import time
import uuid
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from logosp.data.scene import Frame, Scene
from logosp.exceptions import CorruptFileError, InputError, LogospError, WriteError
from logosp.utils.atomic import atomic_path, atomic_write_text
from logosp.utils.fs import RemotePath, as_path, is_uri
from logosp.utils.hashing import file_sha256

__all__ = ["ObjectSceneStore", "SceneStore", "STORE_FORMAT_VERSION"]

STORE_FORMAT_VERSION = 1
_MARKER = "scene.json"
_RESERVED = {"points", "frames", "scene"}
_COMPRESSION = "zstd"
_LOAD_ATTEMPTS = 8   # reads of a scene that concurrent writers keep replacing


def _replaced(dir_fd: int, path: Path) -> bool:
    """Whether the folder open as ``dir_fd`` is no longer the one at ``path``."""
    try:
        now = os.stat(path)
    except OSError:
        return True
    was = os.fstat(dir_fd)
    return (now.st_dev, now.st_ino) != (was.st_dev, was.st_ino)


def _canonical(meta) -> str:
    """JSON text of ``meta`` with sorted keys: equal dicts compare equal as strings."""
    return json.dumps(meta, sort_keys=True, default=_json_default)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _write_table(path: Path, table: pa.Table) -> None:
    with atomic_path(path) as tmp:
        # Fixed writer options and no wall-clock metadata keep shards byte-identical
        # for identical input, whichever worker wrote them.
        pq.write_table(table, tmp, compression=_COMPRESSION, use_dictionary=False,
                       write_statistics=False, store_schema=True)


def _read_table(path: Path, expected_size: Optional[int] = None, *,
                dir_fd: Optional[int] = None, sha256: Optional[str] = None) -> pa.Table:
    """Read the Parquet shard at ``path`` through one open file: its size (and checksum)
    are checked on, and Arrow reads from, that file, so a rename or unlink of the path
    meanwhile cannot mix two files. With ``dir_fd`` (an open scene folder), ``path.name``
    is opened in that folder, whatever the folder is called by now."""
    def opener(_path, flags):
        return os.open(path.name if dir_fd is not None else path, flags, dir_fd=dir_fd)

    missing = f"{path}: missing shard (the scene is incomplete; rewrite it)"
    if isinstance(path, RemotePath):
        return _read_object_table(path, expected_size, sha256, missing)
    try:
        fh = open(path, "rb", opener=opener)  # noqa: SIM115 - closed by the `with` below
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
        raise CorruptFileError(missing) from None
    with fh:
        st = os.fstat(fh.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise CorruptFileError(missing)
        if expected_size is not None and st.st_size != expected_size:
            raise CorruptFileError(f"{path}: size {st.st_size} bytes, expected "
                                   f"{expected_size} (truncated or modified shard)")
        data = fh.read()
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise CorruptFileError(f"{path}: checksum mismatch (corrupt or modified shard)")
    return _parse_table(path, data)


def _parse_table(path, data: bytes) -> pa.Table:
    """The Parquet table of a shard's bytes (read by :func:`_read_table`), decoded on the
    calling thread."""
    try:
        # Not pq.read_table: it starts Arrow's thread pools, and a process that exits
        # beside their threads aborts now and then ("terminate called without an active
        # exception", apache/arrow#34314, #36980) after its work is done, its exit status
        # lost. A command's scenes are read one at a time, each small: one thread suffices.
        return pq.ParquetFile(pa.BufferReader(data)).read(use_threads=False)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise CorruptFileError(f"{path}: cannot read Parquet shard ({_one_line(exc)})") from None


def _read_object_table(path: RemotePath, expected_size: Optional[int], sha256: Optional[str],
                       missing: str) -> pa.Table:
    """:func:`_read_table` of an object: one GET, checked and parsed in memory (an object is
    replaced whole, so the bytes read are one version of it)."""
    try:
        with path.open("rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise CorruptFileError(missing) from None
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise CorruptFileError(f"{path}: checksum mismatch (corrupt or modified shard)")
    if expected_size is not None and len(data) != expected_size:
        raise CorruptFileError(f"{path}: size {len(data)} bytes, expected {expected_size} "
                               "(truncated or modified shard)")
    return _parse_table(path, data)


def _one_line(exc) -> str:
    """An exception's text on one line (Arrow's messages carry newlines)."""
    return " ".join(str(exc).split())


def _array_to_table(array: np.ndarray, meta: dict) -> pa.Table:
    flat = np.ascontiguousarray(array).reshape(array.shape[0], -1) if array.ndim > 1 else array
    if array.ndim == 1:
        col = pa.array(flat)
    else:
        values = pa.array(flat.reshape(-1))
        col = pa.FixedSizeListArray.from_arrays(values, flat.shape[1])
    info = {"dtype": array.dtype.str, "shape": list(array.shape), "meta": json.loads(_canonical(meta))}
    schema = pa.schema([pa.field("value", col.type)], metadata={"logosp": _canonical(info)})
    return pa.Table.from_arrays([col], schema=schema)


def _points_table(scene: Scene) -> pa.Table:
    """The ``points.parquet`` table of ``scene``: x y z r g b [label] [nx ny nz], with the
    scene's name and classes in the schema metadata."""
    cols = {"x": scene.xyz[:, 0], "y": scene.xyz[:, 1], "z": scene.xyz[:, 2],
            "r": scene.rgb[:, 0], "g": scene.rgb[:, 1], "b": scene.rgb[:, 2]}
    if scene.labels is not None:
        cols["label"] = scene.labels
    if scene.normals is not None:
        cols.update(nx=scene.normals[:, 0], ny=scene.normals[:, 1], nz=scene.normals[:, 2])
    info = {"name": scene.name, "num_classes": scene.num_classes,
            "class_names": list(scene.class_names) if scene.class_names else None}
    table = pa.table({k: pa.array(np.ascontiguousarray(v)) for k, v in cols.items()})
    return table.replace_schema_metadata({"logosp": _canonical(info)})


def _frames_table(frames) -> pa.Table:
    """The ``frames.parquet`` table: one row per frame (image and depth as raw bytes)."""
    return pa.table({
        "name": pa.array([f.name for f in frames], pa.string()),
        "height": pa.array([f.height for f in frames], pa.int32()),
        "width": pa.array([f.width for f in frames], pa.int32()),
        "image": pa.array([f.image.tobytes() for f in frames], pa.binary()),
        "depth_height": pa.array([f.depth.shape[0] if f.depth is not None else None
                                  for f in frames], pa.int32()),
        "depth_width": pa.array([f.depth.shape[1] if f.depth is not None else None
                                 for f in frames], pa.int32()),
        "depth": pa.array([f.depth.tobytes() if f.depth is not None else None
                           for f in frames], pa.binary()),
        "intrinsics": pa.array([f.intrinsics.reshape(-1).tolist() for f in frames],
                               pa.list_(pa.float64(), 9)),
        "cam_to_world": pa.array([f.cam_to_world.reshape(-1).tolist() for f in frames],
                                 pa.list_(pa.float64(), 16)),
    })


def _decode_scene(name: str, table: pa.Table, path, ft: Optional[dict], fpath) -> Scene:
    """The :class:`Scene` of a points table (read from ``path``) and, unless None, the
    frames table ``ft`` as a pydict (read from ``fpath``).

    Raises
    ------
    CorruptFileError
        A shard that does not hold what the store wrote, naming it.
    """
    cols = {c: table.column(c).to_numpy() for c in table.column_names}
    try:
        info = json.loads((table.schema.metadata or {}).get(b"logosp", b"{}"))
        xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
        rgb = np.stack([cols["r"], cols["g"], cols["b"]], axis=1)
    except (KeyError, json.JSONDecodeError) as exc:
        raise CorruptFileError(f"{path}: not a logosp points shard ({exc})") from None
    normals = (np.stack([cols["nx"], cols["ny"], cols["nz"]], axis=1)
               if "nx" in cols else None)
    frame_list = []
    if ft is not None:
        try:
            for i in range(len(ft["name"])):
                h, w = ft["height"][i], ft["width"][i]
                image = np.frombuffer(ft["image"][i], np.uint8).reshape(h, w, 3)
                depth = None
                if ft["depth"][i] is not None:
                    depth = np.frombuffer(ft["depth"][i], np.float32).reshape(
                        ft["depth_height"][i], ft["depth_width"][i])
                frame_list.append(Frame(
                    image=image.copy(), depth=None if depth is None else depth.copy(),
                    intrinsics=np.asarray(ft["intrinsics"][i]).reshape(3, 3),
                    cam_to_world=np.asarray(ft["cam_to_world"][i]).reshape(4, 4),
                    name=ft["name"][i]))
        except (KeyError, ValueError, TypeError) as exc:
            # InputError (a ValueError) too: a frame that fails validation was damaged
            # after it was written from a validated scene.
            raise CorruptFileError(f"{fpath}: malformed frame row ({_one_line(exc)})") from None
    try:
        return Scene(name=name, xyz=xyz, rgb=rgb, labels=cols.get("label"), normals=normals,
                     frames=frame_list, num_classes=info.get("num_classes"),
                     class_names=tuple(info["class_names"]) if info.get("class_names") else None)
    except (InputError, TypeError) as exc:
        # Shards are written from validated scenes: invalid values mean a damaged shard.
        raise CorruptFileError(f"{path}: damaged points shard ({_one_line(exc)}); rewrite "
                               "the scene") from None


class SceneStore:
    """Per-scene Parquet shards with atomic writes, corruption checks and resume.

    Parameters
    ----------
    path : str or PathLike
        Root folder; created (with ``store.json``) when it does not exist and ``create``
        is true.
    create : bool, default=True
        When false, a missing store raises ``FileNotFoundError``-like
        :class:`~logosp.exceptions.CorruptFileError`.
    verify : {"size", "sha256", "none"}, default="size"
        How shards are checked against the marker when read: file size (cheap, catches
        truncation), full checksum, or not at all.

    Examples
    --------
    >>> import numpy as np, tempfile
    >>> from logosp.data import Scene
    >>> store = SceneStore(tempfile.mkdtemp())
    >>> store.write(Scene("s0", np.zeros((4, 3)), np.zeros((4, 3), np.uint8)))
    >>> store.names(), store.load("s0").n_points
    (['s0'], 4)
    """

    def __new__(cls, path=None, *args, **kwargs):
        # An object-store URI gets the store without locks or renames (ObjectSceneStore).
        if cls is SceneStore and is_uri(path):
            cls = ObjectSceneStore
        return super().__new__(cls)

    def __init__(self, path, *, create: bool = True, verify: str = "size"):
        self.path = as_path(path)
        if verify not in ("size", "sha256", "none"):
            raise InputError(f"verify: expected 'size', 'sha256' or 'none', got {verify!r}")
        self.verify = verify
        info = self.path / "store.json"
        if info.is_file():
            try:
                meta = json.loads(info.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise CorruptFileError(f"{info}: not valid JSON ({exc})") from None
            if meta.get("format") != "logosp-store":
                raise CorruptFileError(f"{info}: not a logosp scene store")
            if meta.get("version", 0) > STORE_FORMAT_VERSION:
                raise CorruptFileError(f"{info}: store format version {meta.get('version')} is "
                                       f"newer than this logosp ({STORE_FORMAT_VERSION})")
        elif create:
            if self.path.exists() and not self.path.is_dir():
                raise InputError(f"{self.path}: exists and is not a directory")
            self.path.mkdir(parents=True, exist_ok=True)
            atomic_write_text(info, _canonical({"format": "logosp-store",
                                                "version": STORE_FORMAT_VERSION, "attrs": {}}))
        else:
            raise CorruptFileError(f"{self.path}: no scene store here (missing store.json); "
                                   "create one with `logosp prepare` or SceneStore(path)")

    # ------------------------------------------------------------------ store attributes
    @property
    def attrs(self) -> dict:
        """Dataset-level attributes (e.g. ``dataset``, ``class_names``) from ``store.json``."""
        return dict(json.loads((self.path / "store.json").read_text()).get("attrs", {}))

    def set_attrs(self, **attrs) -> None:
        """Merge ``attrs`` (JSON-serialisable) into ``store.json`` atomically."""
        with self._lock(self.path / ".store.lock"):  # read-modify-write: one process at a time
            merged = self.attrs
            merged.update(attrs)
            atomic_write_text(self.path / "store.json", _canonical(
                {"format": "logosp-store", "version": STORE_FORMAT_VERSION, "attrs": merged}))

    @staticmethod
    @contextlib.contextmanager
    def _lock(path: Path):
        """An exclusive ``flock`` on ``path`` (created): writers of one scene, or of
        ``store.json``, from any process on this machine take turns. (``flock`` is per host
        on most network file systems: stores shared by several nodes rely on every scene
        being written by one task at a time, which the jobs guarantee.)"""
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a+b") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)

    # ------------------------------------------------------------------------- scenes
    def _dir(self, name: str) -> Path:
        if not isinstance(name, str) or not name or "/" in name or "\\" in name or name.startswith("."):
            raise InputError(f"scene name: invalid store key {name!r}")
        return self.path / "scenes" / name

    def _marker(self, name: str) -> Optional[dict]:
        path = self._dir(name) / _MARKER
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CorruptFileError(f"{path}: corrupt scene marker ({exc}); delete the scene "
                                   "folder and rewrite it") from None

    def has(self, name: str) -> bool:
        """Whether scene ``name`` was written completely."""
        return (self._dir(name) / _MARKER).is_file()

    def names(self) -> list:
        """Sorted names of the finished scenes."""
        root = self.path / "scenes"
        if not root.is_dir():
            return []
        # Dot-folders are scenes being written (or left by a killed writer): not scenes.
        return sorted(p.parent.name for p in root.glob(f"*/{_MARKER}")
                      if not p.parent.name.startswith("."))

    def __len__(self) -> int:
        return len(self.names())

    def __contains__(self, name: str) -> bool:
        return self.has(name)

    def write(self, scene: Scene) -> None:
        """Write ``scene`` (points, labels, normals, frames) atomically, replacing any
        previous version. Per-scene arrays of a replaced scene are removed, since they
        described the old points.

        The scene is written whole into a hidden sibling folder, then swapped in by two
        renames, under a per-scene lock: two processes writing one scene take turns (the
        second replaces the first's complete version), a killed writer leaves only a hidden
        folder (removed by the next writer), and a failed write (disk full) leaves the
        previous version in place.

        Raises
        ------
        WriteError
            The scene could not be written (the message says the store keeps its previous
            version of it).
        """
        if not isinstance(scene, Scene):
            raise InputError(f"scene: expected a logosp.data.Scene, got {type(scene).__name__}")
        final = self._dir(scene.name)
        final.parent.mkdir(parents=True, exist_ok=True)
        with self._lock(final.parent / f".{scene.name}.lock"):
            own = re.compile(rf"\.{re.escape(scene.name)}\.[0-9a-f]{{8}}\.tmp")
            for stale in final.parent.glob(f".{scene.name}.*.tmp"):
                if own.fullmatch(stale.name):  # a killed writer's (we hold the lock)
                    shutil.rmtree(stale, ignore_errors=True)
            tmp = final.parent / f".{scene.name}.{uuid.uuid4().hex[:8]}.tmp"
            try:
                tmp.mkdir()
                self._write_scene_files(scene, tmp)
                if final.exists():
                    old = final.parent / f".{scene.name}.{uuid.uuid4().hex[:8]}.tmp"
                    os.rename(final, old)   # between the renames has() is False: redo,
                    os.rename(tmp, final)   # never a mix of old and new shards
                    shutil.rmtree(old, ignore_errors=True)
                else:
                    os.rename(tmp, final)
            except OSError as exc:
                shutil.rmtree(tmp, ignore_errors=True)
                if isinstance(exc, LogospError) and not isinstance(exc, WriteError):
                    raise
                kept = ("the store keeps its previous version of it" if (final / _MARKER).is_file()
                        else "it is not in the store")
                cause = exc.__cause__ if isinstance(exc, WriteError) and exc.__cause__ else exc
                raise WriteError(f"{self.path}: cannot write scene {scene.name!r} "
                                 f"({getattr(cause, 'strerror', None) or cause}); {kept}") from exc

    def _write_scene_files(self, scene: Scene, d: Path) -> None:
        _write_table(d / "points.parquet", _points_table(scene))
        _write_table(d / "frames.parquet", _frames_table(scene.frames))
        self._write_marker(scene.name, d, n_points=scene.n_points, n_frames=len(scene.frames))

    def _write_marker(self, name: str, d: Optional[Path] = None, **fields) -> None:
        d = self._dir(name) if d is None else d
        old = (self._marker(name) or {}) if d == self._dir(name) else {}
        files = {}
        for shard in ("points.parquet", "frames.parquet"):
            p = d / shard
            files[shard] = {"size": p.stat().st_size, "sha256": file_sha256(p)}
        marker = {"name": name, "n_points": old.get("n_points"), "n_frames": old.get("n_frames"),
                  "files": files, "format_version": STORE_FORMAT_VERSION}
        marker.update(fields)
        atomic_write_text(d / _MARKER, _canonical(marker))

    def _check(self, name: str, shard: str) -> Path:
        marker = self._marker(name)
        if marker is None:
            raise CorruptFileError(f"{self._dir(name)}: scene {name!r} is not in the store "
                                   f"(no {_MARKER}); known scenes: {len(self.names())}")
        path = self._dir(name) / shard
        entry = marker["files"].get(shard)
        if entry is not None and self.verify == "sha256" and path.is_file():
            if file_sha256(path) != entry["sha256"]:
                raise CorruptFileError(f"{path}: checksum mismatch (corrupt or modified shard)")
        return path

    def info(self, name: str) -> dict:
        """The completion marker of ``name``: ``n_points``, ``n_frames``, shard sizes."""
        marker = self._marker(name)
        if marker is None:
            raise CorruptFileError(f"{self._dir(name)}: scene {name!r} is not in the store")
        return marker

    def load(self, name: str, *, frames: bool = True) -> Scene:
        """Read scene ``name`` back; ``frames=False`` skips the (large) frame shard.

        The scene folder is opened once and the marker and every shard are read through
        that open folder, so a concurrent :meth:`write` (which swaps in a new folder) gives
        either the whole old version or, read again, the whole new one: never a mix.
        """
        d = self._dir(name)
        for attempt in range(_LOAD_ATTEMPTS):
            try:
                dir_fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
            except (FileNotFoundError, NotADirectoryError):
                # Between a writer's two renames the scene is briefly absent: wait for it
                # while a write of it is in progress (a hidden sibling folder exists).
                if attempt == _LOAD_ATTEMPTS - 1 or not self._being_written(name):
                    raise CorruptFileError(f"{d}: scene {name!r} is not in the store") from None
                time.sleep(0.002 * (attempt + 1))
                continue
            try:
                return self._load_from(name, d, dir_fd, frames)
            except CorruptFileError:
                # A writer swapped (or deleted) the folder while it was read, and its old
                # copy was being removed: read the folder now at this name instead.
                if attempt == _LOAD_ATTEMPTS - 1 or not _replaced(dir_fd, d):
                    raise
            finally:
                os.close(dir_fd)
        raise AssertionError("unreachable")  # pragma: no cover

    def _being_written(self, name: str) -> bool:
        """Whether a hidden folder of a write of ``name`` (or of a killed one) exists."""
        prefix = f".{name}."
        try:
            with os.scandir(self.path / "scenes") as it:
                return any(e.name.startswith(prefix) and e.name.endswith(".tmp") for e in it)
        except OSError:
            return False

    def _load_from(self, name: str, d: Path, dir_fd: int, frames: bool) -> Scene:
        """:meth:`load` from the open scene folder ``dir_fd`` (found at ``d``)."""
        try:
            mfd = os.open(_MARKER, os.O_RDONLY | os.O_CLOEXEC, dir_fd=dir_fd)
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            raise CorruptFileError(f"{d}: scene {name!r} is not in the store") from None
        with open(mfd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                raise CorruptFileError(f"{d}: scene {name!r} is not in the store")
            raw = fh.read()
        try:
            marker = json.loads(raw.decode())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CorruptFileError(f"{d / _MARKER}: corrupt scene marker ({exc}); delete the "
                                   "scene folder and rewrite it") from None
        size = lambda s: marker["files"][s]["size"] if self.verify != "none" else None  # noqa: E731

        def checksum(shard):
            entry = marker["files"].get(shard)
            return entry["sha256"] if entry is not None and self.verify == "sha256" else None

        path = d / "points.parquet"
        table = _read_table(path, size("points.parquet"), dir_fd=dir_fd,
                            sha256=checksum("points.parquet"))
        if table.num_rows != marker["n_points"]:
            raise CorruptFileError(f"{path}: {table.num_rows} rows, marker says "
                                   f"{marker['n_points']}")
        ft, fpath = None, d / "frames.parquet"
        if frames:
            ft = _read_table(fpath, size("frames.parquet"), dir_fd=dir_fd,
                             sha256=checksum("frames.parquet")).to_pydict()
        return _decode_scene(name, table, path, ft, fpath)

    def delete(self, name: str) -> None:
        """Remove scene ``name`` and all its arrays (no error when absent)."""
        d = self._dir(name)
        if d.exists():
            (d / _MARKER).unlink(missing_ok=True)
            shutil.rmtree(d)

    # ------------------------------------------------------------------------- arrays
    def _array_path(self, name: str, key: str) -> Path:
        if not key.isidentifier() or key in _RESERVED:
            raise InputError(f"array key: {key!r} must be an identifier and not one of "
                             f"{sorted(_RESERVED)}")
        return self._dir(name) / f"{key}.parquet"

    def write_array(self, name: str, key: str, array, meta: Optional[dict] = None) -> None:
        """Store a per-scene array (e.g. ``features`` float16 (N, D), ``superpoints``
        int64 (N,)) atomically, with ``meta`` (JSON-serialisable: the settings that made it,
        used by :meth:`has_array` to decide whether a rerun may skip it)."""
        if not self.has(name):
            raise InputError(f"write_array: scene {name!r} is not in the store; write the "
                             "scene first")
        array = np.asarray(array)
        if array.ndim == 0 or array.shape[0] == 0:
            raise InputError(f"write_array({name!r}, {key!r}): expected a non-empty array with "
                             f"a leading row axis, got shape {array.shape}")
        if array.dtype.kind not in "biuf":
            raise InputError(f"write_array({name!r}, {key!r}): unsupported dtype {array.dtype}")
        _write_table(self._array_path(name, key), _array_to_table(array, meta or {}))

    def delete_array(self, name: str, key: str) -> None:
        """Remove array ``key`` of scene ``name``; no error when the scene or the array is
        absent.

        One unlink of the array's shard (on an object store, one DELETE of the committed
        version's object): atomic, so a reader sees the whole array or none, and the scene
        and its other arrays are untouched.

        Raises
        ------
        InputError
            ``key`` is not an identifier or names one of the scene's own shards (``points``,
            ``frames``, ``scene``), or ``name`` is not a valid scene name.
        """
        self._array_path(name, key).unlink(missing_ok=True)

    def _array_info(self, name: str, key: str) -> dict:
        path = self._array_path(name, key)
        if not path.is_file():
            raise CorruptFileError(f"{path}: no array {key!r} for scene {name!r}")
        try:
            if isinstance(path, RemotePath):
                with path.open("rb") as fh:  # the footer only: a few range reads
                    md = pq.read_schema(fh).metadata or {}
            else:
                md = pq.read_schema(path).metadata or {}
            return json.loads(md[b"logosp"])
        except (pa.ArrowException, OSError, KeyError, json.JSONDecodeError) as exc:
            raise CorruptFileError(f"{path}: cannot read array shard ({_one_line(exc)})") from None

    def has_array(self, name: str, key: str, meta: Optional[dict] = None) -> bool:
        """Whether array ``key`` of ``name`` exists and, when ``meta`` is given, was made with
        exactly these settings. A corrupt shard counts as missing, so a rerun rewrites it."""
        if not self.has(name) or not self._array_path(name, key).is_file():
            return False
        try:
            info = self._array_info(name, key)
        except CorruptFileError:
            return False
        return meta is None or _canonical(info["meta"]) == _canonical(meta)

    def array_meta(self, name: str, key: str) -> dict:
        """The ``meta`` dict stored with array ``key`` of ``name``."""
        return self._array_info(name, key)["meta"]

    def array_shape(self, name: str, key: str) -> tuple:
        """Shape and dtype of array ``key`` of ``name``, from the shard's footer alone."""
        info = self._array_info(name, key)
        return tuple(info["shape"]), np.dtype(info["dtype"])

    def load_array(self, name: str, key: str) -> np.ndarray:
        """Read array ``key`` of scene ``name``."""
        path = self._array_path(name, key)
        info = self._array_info(name, key)
        table = _read_table(path)
        shape, dtype = tuple(info["shape"]), np.dtype(info["dtype"])
        col = table.column("value").combine_chunks()
        try:
            if len(shape) == 1:
                arr = col.to_numpy(zero_copy_only=False)
            else:
                arr = col.flatten().to_numpy(zero_copy_only=False)
            arr = np.ascontiguousarray(arr, dtype=dtype).reshape(shape)
        except ValueError as exc:
            raise CorruptFileError(f"{path}: array shard does not match its shape "
                                   f"{shape} ({exc})") from None
        return arr

    def dask_array(self, key: str, names: Optional[Iterable[str]] = None):
        """A lazy ``dask.array`` concatenating array ``key`` over scenes (rows in the order of
        ``names``, default all scenes), one chunk per scene; nothing is read until computed.

        The distributed grouping's S x D superpoint table is this array
        (:class:`logosp.distributed.DistributedSuperpointGrouping`): computed with Dask on Ray,
        each chunk is read by the Ray task that loads it (``self.load_array``, the store
        pickled with the task), so the store must be where every node sees it.

        Returns
        -------
        array : dask.array.Array of shape (sum of rows, ...)
        names : list of str
            The scenes, in row order.
        """
        import dask
        import dask.array as da

        names = list(self.names() if names is None else names)
        if not names:
            raise InputError(f"dask_array({key!r}): no scenes")
        parts = []
        for n in names:
            shape, dtype = self.array_shape(n, key)
            parts.append(da.from_delayed(dask.delayed(self.load_array)(n, key), shape=shape,
                                         dtype=dtype))
        return da.concatenate(parts, axis=0), names

    # ----------------------------------------------------------------------- manifest
    def manifest(self) -> dict:
        """A summary of the finished scenes: points, frames and arrays of each."""
        scenes = {}
        for n in self.names():
            m = self.info(n)
            arrays = self._arrays(n, m)
            scenes[n] = {"n_points": m["n_points"], "n_frames": m["n_frames"], "arrays": arrays}
        return {"format": "logosp-store", "version": STORE_FORMAT_VERSION,
                "attrs": self.attrs, "n_scenes": len(scenes),
                "n_points": int(sum(s["n_points"] for s in scenes.values())), "scenes": scenes}

    def _arrays(self, name: str, marker: dict) -> list:
        """Sorted keys of the per-scene arrays of ``name``."""
        return sorted(p.stem for p in self._dir(name).glob("*.parquet") if p.stem not in _RESERVED)

    def write_manifest(self) -> dict:
        """Write :meth:`manifest` to ``manifest.json`` atomically and return it."""
        man = self.manifest()
        atomic_write_text(self.path / "manifest.json", json.dumps(man, indent=1, sort_keys=True))
        return man

    def __repr__(self) -> str:
        return f"SceneStore({str(self.path)!r}, scenes={len(self)})"


def _table_bytes(table: pa.Table) -> bytes:
    """The Parquet file of ``table`` in memory, with the writer options of
    :func:`_write_table` (byte-identical shards for identical input)."""
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression=_COMPRESSION, use_dictionary=False,
                   write_statistics=False, store_schema=True)
    return sink.getvalue().to_pybytes()


class ObjectSceneStore(SceneStore):
    """:class:`SceneStore` on an object store (``s3://bucket/prefix``, ``gs://...``; what
    ``SceneStore(uri)`` returns). Same interface and checks; another layout, since objects
    cannot be renamed or locked::

        STORE/store.json, STORE/manifest.json
        STORE/scenes/<name>/scene.json                  # the commit object, written last
        STORE/scenes/<name>/<version>/points.parquet    # shards of one write of the scene
        STORE/scenes/<name>/<version>/frames.parquet
        STORE/scenes/<name>/<version>/<key>.parquet     # per-scene arrays of that version

    A write uploads the shards under a new ``<version>`` prefix, then ``scene.json`` naming
    that version (one PUT, atomic), then removes the other versions. So a reader never sees
    a partial scene (it reads the shards ``scene.json`` names, and a marker is only written
    once they are all there), a killed upload leaves only objects no marker names (removed by
    the next write of the scene), and :meth:`names` (the scenes with a ``scene.json``) is what
    a rerun resumes from. A reader that read a marker just before a rewrite removed its
    version reads the new marker and the new version: never a mix.

    **One writer per scene, no locks.** Object stores have no ``flock`` and no rename: two
    concurrent writers of *one* scene could each remove the other's version. The jobs never
    do that: the scheduler (:func:`~logosp.distributed.scenes.map_scenes`) gives each scene
    to one task, and a task is retried only after its previous attempt ended. Writers of
    different scenes do not interact. ``store.json`` (:meth:`set_attrs`) is written by the
    job's driver only, before the per-scene tasks start.
    """

    def set_attrs(self, **attrs) -> None:
        """Merge ``attrs`` into ``store.json`` (one PUT; the driver is its one writer)."""
        merged = self.attrs
        merged.update(attrs)
        atomic_write_text(self.path / "store.json", _canonical(
            {"format": "logosp-store", "version": STORE_FORMAT_VERSION, "attrs": merged}))

    def names(self) -> list:
        """Sorted names of the committed scenes (those with a ``scene.json``).

        One listing of ``STORE/scenes/`` (ListObjectsV2, 1,000 keys a page; nothing else of
        the bucket), about one request per 150 scenes (a scene is about 6 objects). A
        listing one level deep (``pyarrow.fs`` does one with the ``/`` delimiter) names
        every scene prefix, committed or left by a killed writer, so telling them apart
        would take a request per scene more.
        """
        root = self.path / "scenes"
        return sorted(p.parent.name for p, _ in root.walk_files()
                      if p.name == _MARKER and p.parent.parent == root)

    def _versions(self, name: str) -> list:
        """The version prefixes under scene ``name`` (the committed one and any left over)."""
        return [p for p in self._dir(name).iterdir() if p.name != _MARKER]

    def write(self, scene: Scene) -> None:
        """Write ``scene`` as a new version and commit it with ``scene.json`` (class
        docstring); per-scene arrays of a replaced version go with it.

        Raises
        ------
        WriteError
            An upload failed; the store keeps its previous version of the scene.
        """
        if not isinstance(scene, Scene):
            raise InputError(f"scene: expected a logosp.data.Scene, got {type(scene).__name__}")
        d = self._dir(scene.name)
        version = uuid.uuid4().hex[:16]
        files = {}
        try:
            for shard, table in (("points.parquet", _points_table(scene)),
                                 ("frames.parquet", _frames_table(scene.frames))):
                data = _table_bytes(table)
                (d / version / shard).write_bytes(data)
                files[shard] = {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            marker = {"name": scene.name, "n_points": scene.n_points,
                      "n_frames": len(scene.frames), "files": files,
                      "format_version": STORE_FORMAT_VERSION, "version": version}
            atomic_write_text(d / _MARKER, _canonical(marker))
        except WriteError as exc:
            kept = ("the store keeps its previous version of it" if self.has(scene.name)
                    else "it is not in the store")
            raise WriteError(f"{self.path}: cannot write scene {scene.name!r} ({exc}); "
                             f"{kept}") from exc
        # Committed: the replaced version and any a killed writer left are unreachable.
        for old in self._versions(scene.name):
            if old.name != version:
                old.rmtree()

    def _shard(self, name: str, marker: dict, shard: str) -> RemotePath:
        version = marker.get("version")
        if not version:
            raise CorruptFileError(f"{self._dir(name) / _MARKER}: scene marker names no "
                                   "version; delete the scene and rewrite it")
        return self._dir(name) / version / shard

    def load(self, name: str, *, frames: bool = True) -> Scene:
        """Read scene ``name`` back: the version its ``scene.json`` names (class docstring;
        re-read when a concurrent rewrite removed that version meanwhile)."""
        for attempt in range(_LOAD_ATTEMPTS):
            marker = self._marker(name)
            if marker is None:
                raise CorruptFileError(f"{self._dir(name)}: scene {name!r} is not in the store")
            try:
                return self._load_version(name, marker, frames)
            except CorruptFileError:
                again = self._marker(name)
                if (attempt == _LOAD_ATTEMPTS - 1 or again is None
                        or again.get("version") == marker.get("version")):
                    raise
        raise AssertionError("unreachable")  # pragma: no cover

    def _load_version(self, name: str, marker: dict, frames: bool) -> Scene:
        def read(shard):
            entry = marker["files"][shard]
            return _read_table(self._shard(name, marker, shard),
                               entry["size"] if self.verify != "none" else None,
                               sha256=entry["sha256"] if self.verify == "sha256" else None)

        path = self._shard(name, marker, "points.parquet")
        table = read("points.parquet")
        if table.num_rows != marker["n_points"]:
            raise CorruptFileError(f"{path}: {table.num_rows} rows, marker says "
                                   f"{marker['n_points']}")
        ft = read("frames.parquet").to_pydict() if frames else None
        return _decode_scene(name, table, path, ft, self._shard(name, marker, "frames.parquet"))

    def delete(self, name: str) -> None:
        """Remove scene ``name`` (its marker first, so it is gone at once) and its arrays."""
        (self._dir(name) / _MARKER).unlink(missing_ok=True)
        self._dir(name).rmtree()

    def _array_path(self, name: str, key: str) -> RemotePath:
        if not key.isidentifier() or key in _RESERVED:
            raise InputError(f"array key: {key!r} must be an identifier and not one of "
                             f"{sorted(_RESERVED)}")
        marker = self._marker(name)
        if marker is None:  # no version yet: a path no object can have
            return self._dir(name) / "_uncommitted" / f"{key}.parquet"
        return self._shard(name, marker, f"{key}.parquet")

    def _arrays(self, name: str, marker: dict) -> list:
        base = self._shard(name, marker, "points.parquet").parent
        return sorted(p.stem for p in base.glob("*.parquet") if p.stem not in _RESERVED)
