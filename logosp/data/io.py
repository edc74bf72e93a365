"""File readers shared by the dataset readers: PLY, images, 16-bit PNGs, raw binaries, json,
text matrices and pickles, each raising an error that names the file.

Readers find files by each dataset's own layout; everything here takes a path and either
returns arrays of a documented shape and dtype or raises:

- :class:`~logosp.exceptions.InputError` when a required file is missing (the message names
  the path and what it should hold);
- :class:`~logosp.exceptions.CorruptFileError` when a file exists but cannot be read as the
  format it should have (truncated binary, PLY without colours, malformed json, ...).

Every reader takes local paths and object-store URIs (``s3://``, ``gs://``;
:mod:`logosp.utils.fs`) alike: an object is read from the bucket into memory
(:func:`open_binary`), never copied to a local file first.

The writers tests and benchmarks use to produce the datasets' raw layouts are in
:mod:`logosp.testing.layouts`.
"""

from __future__ import annotations

import _compat_pickle
import io
import json
import os
import pickle
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from logosp.exceptions import CorruptFileError, InputError
from logosp.utils.fs import RemotePath, as_path

__all__ = [
    "check_image_size",
    "open_binary",
    "require_file",
    "read_ply",
    "read_ply_vertices",
    "read_image",
    "read_png_uint16",
    "read_binary",
    "read_json",
    "read_matrix_txt",
    "read_pickle",
    "read_npy",
    "check_finite",
    "SAFE_PICKLE_GLOBALS",
]


def require_file(path, what: str) -> Path:
    """Return ``path`` as a Path (a :class:`~logosp.utils.fs.RemotePath` for a URI), or raise
    InputError saying which file is missing.

    Parameters
    ----------
    path : str or PathLike
    what : str
        What the file should hold, e.g. ``"ScanNet mesh (<scene>_vh_clean_2.ply)"``.
    """
    path = as_path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing {what}")
    return path


def open_binary(path):
    """``path`` open for binary reading: a local file, or an object's bytes read from the
    bucket in one request into memory (seekable; no local copy)."""
    path = as_path(path)
    if isinstance(path, RemotePath):
        return io.BytesIO(path.read_bytes())
    return open(path, "rb")


def _source(path):
    """What a third-party reader opens: a local path as ``str`` (as before), an object as
    an in-memory file."""
    return open_binary(path) if isinstance(path, RemotePath) else str(path)


# ----------------------------------------------------------------------------- PLY
def read_ply(path) -> dict:
    """Read a PLY file (ascii or binary) into arrays.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    data : dict
        ``data["vertex"]`` maps each vertex property name to an ndarray of shape (n_vertices,);
        ``data["faces"]`` is an int64 ndarray of shape (n_faces, 3) for triangle meshes, or
        None when the file has no ``face`` element.

    Raises
    ------
    InputError
        The file does not exist.
    CorruptFileError
        The file is not a readable PLY or has no ``vertex`` element.
    """
    from plyfile import PlyData, PlyParseError

    path = require_file(path, "PLY file")
    try:
        ply = PlyData.read(_source(path))
    except (PlyParseError, ValueError, EOFError, OSError, IndexError, KeyError,
            UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: cannot read PLY ({type(exc).__name__}: {exc})") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise CorruptFileError(f"{path}: PLY has no 'vertex' element (elements: {names})")
    _check_binary_ply_size(path, ply)
    vert = ply["vertex"].data
    out = {"vertex": {p: np.asarray(vert[p]) for p in vert.dtype.names}, "faces": None}
    if "face" in names and ply["face"].count:
        fdata = ply["face"].data
        key = "vertex_indices" if "vertex_indices" in fdata.dtype.names else fdata.dtype.names[0]
        try:
            faces = np.stack([np.asarray(f, dtype=np.int64) for f in fdata[key]])
        except ValueError:
            raise CorruptFileError(f"{path}: faces are not all triangles") from None
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise CorruptFileError(f"{path}: expected triangle faces, got shape {faces.shape}")
        out["faces"] = faces
    return out


def _check_binary_ply_size(path: Path, ply) -> None:
    """A binary PLY of fixed-size rows has exactly header + rows x row size bytes; any other
    size means bytes were lost or inserted, which would shift every later value silently
    (plyfile ignores trailing data)."""
    from plyfile import PlyListProperty

    if ply.text or any(isinstance(p, PlyListProperty) for e in ply.elements
                       for p in e.properties):
        return
    with open_binary(path) as fh:
        head = fh.read(1 << 16)
    end = head.find(b"end_header")
    if end < 0:
        return
    body_start = head.index(b"\n", end) + 1
    need = sum(e.count * e.dtype().itemsize for e in ply.elements)
    have = path.stat().st_size - body_start
    if have != need:
        raise CorruptFileError(f"{path}: binary PLY body holds {have} bytes, its header declares "
                               f"{need}; the file is truncated or damaged")


def read_ply_vertices(path, *, require_colors: bool = True):
    """Vertex coordinates and colours of a PLY mesh or point cloud.

    Parameters
    ----------
    path : str or PathLike
    require_colors : bool, default=True
        When true a PLY without ``red green blue`` properties raises; when false such a file
        gives ``rgb=None``.

    Returns
    -------
    xyz : ndarray of shape (n_vertices, 3), dtype float32
    rgb : ndarray of shape (n_vertices, 3), dtype uint8, or None

    Raises
    ------
    CorruptFileError
        Missing ``x y z`` (or colour) properties, or colours outside [0, 255].
    """
    data = read_ply(path)
    v = data["vertex"]
    missing = [p for p in ("x", "y", "z") if p not in v]
    if missing:
        raise CorruptFileError(f"{path}: PLY vertices lack {missing} (have {sorted(v)})")
    try:
        xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    except (TypeError, ValueError) as exc:
        raise CorruptFileError(f"{path}: PLY x y z are not numbers ({exc})") from None
    check_finite(path, xyz, "PLY vertex coordinates")
    names = next((c for c in (("red", "green", "blue"), ("r", "g", "b"),
                              ("diffuse_red", "diffuse_green", "diffuse_blue"))
                  if all(k in v for k in c)), None)
    if names is None:
        if require_colors:
            raise CorruptFileError(f"{path}: PLY vertices have no colours (need red/green/blue "
                                   f"properties; have {sorted(v)})")
        return xyz, None
    rgb = np.stack([v[k] for k in names], axis=1)
    if rgb.dtype.kind not in "iuf":
        raise CorruptFileError(f"{path}: PLY colours have dtype {rgb.dtype}, expected numbers")
    check_finite(path, rgb, "PLY vertex colours")
    if rgb.dtype.kind == "f":
        # Some writers store colours as floats in [0, 1].
        rgb = rgb * 255.0 if rgb.size and rgb.max() <= 1.0 else rgb
        rgb = np.round(rgb)
    if rgb.size and (rgb.min() < 0 or rgb.max() > 255):
        raise CorruptFileError(f"{path}: colours outside [0, 255] "
                               f"(range [{rgb.min()}, {rgb.max()}])")
    return xyz, rgb.astype(np.uint8)


# -------------------------------------------------------------------------- images
def read_image(path, *, size: Optional[Sequence[int]] = None) -> np.ndarray:
    """Read a colour image as RGB.

    Parameters
    ----------
    path : str or PathLike
    size : (width, height), optional
        Resize with bilinear filtering to this size.

    Returns
    -------
    image : ndarray of shape (H, W, 3), dtype uint8
    """
    from PIL import Image, UnidentifiedImageError

    path = require_file(path, "image")
    try:
        with Image.open(_source(path)) as im:
            im = im.convert("RGB")
            if size is not None:
                im = im.resize((int(size[0]), int(size[1])), Image.BILINEAR)
            return np.asarray(im, dtype=np.uint8).copy()
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise CorruptFileError(f"{path}: cannot read image ({exc})") from None


def read_png_uint16(path) -> np.ndarray:
    """Read a single-channel 16-bit PNG (depth maps) without any rescaling.

    Returns
    -------
    image : ndarray of shape (H, W), dtype uint16

    Raises
    ------
    CorruptFileError
        Unreadable file, or an image that is not single-channel 16-bit (an 8-bit or RGB
        "depth" would give wrong metres silently).
    """
    from PIL import Image, UnidentifiedImageError

    path = require_file(path, "16-bit depth PNG")
    try:
        with Image.open(_source(path)) as im:
            mode = im.mode
            arr = np.asarray(im)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise CorruptFileError(f"{path}: cannot read PNG ({exc})") from None
    if mode not in ("I;16", "I;16B", "I;16L", "I") or arr.ndim != 2:
        raise CorruptFileError(f"{path}: expected a single-channel 16-bit PNG, got mode "
                               f"{mode!r} with shape {arr.shape}")
    if arr.dtype != np.uint16:
        if arr.size and (arr.min() < 0 or arr.max() > 65535):
            raise CorruptFileError(f"{path}: values outside the uint16 range")
        arr = arr.astype(np.uint16)
    return np.ascontiguousarray(arr)


# ------------------------------------------------------------------------ binaries
def read_binary(path, dtype, n_columns: int = 1, *, expected_rows: Optional[int] = None,
                what: str = "binary file") -> np.ndarray:
    """Read a headerless binary array with size checks.

    Parameters
    ----------
    path : str or PathLike
    dtype : numpy dtype
        Element type, e.g. ``np.float32`` for LiDAR sweeps, ``np.uint32`` for labels.
    n_columns : int, default=1
        Values per row (5 for nuScenes ``.pcd.bin``, 4 for KITTI ``.bin``).
    expected_rows : int, optional
        When given, the number of rows must match (e.g. one label per point).
    what : str
        Used in messages.

    Returns
    -------
    array : ndarray of shape (n_rows, n_columns), or (n_rows,) when ``n_columns == 1``

    Raises
    ------
    CorruptFileError
        The size is not a whole number of rows (truncated file), or the row count differs
        from ``expected_rows``.
    """
    path = require_file(path, what)
    dtype = np.dtype(dtype)
    row = dtype.itemsize * int(n_columns)
    size = path.stat().st_size
    if size % row:
        raise CorruptFileError(
            f"{path}: {what} of {size} bytes is not a whole number of {n_columns} x "
            f"{dtype.name} rows ({row} bytes each); the file is truncated or not this format")
    n = size // row
    if expected_rows is not None and n != expected_rows:
        raise CorruptFileError(f"{path}: {what} has {n} rows, expected {expected_rows} "
                               "(one per point)")
    if isinstance(path, RemotePath):
        arr = np.frombuffer(path.read_bytes(), dtype=dtype).copy()
    else:
        arr = np.fromfile(path, dtype=dtype)
    return arr if n_columns == 1 else arr.reshape(n, n_columns)


# ----------------------------------------------------------------------------- .npy
def read_npy(path, *, what: str = ".npy file", kinds: str = "biuf",
             ndim: Optional[Sequence[int]] = None, min_columns: Optional[int] = None,
             finite: bool = False) -> np.ndarray:
    """Read a ``.npy`` array, checking its header against the file before reading the data.

    Parameters
    ----------
    path : str or PathLike
    what : str
        What the file holds; used in messages.
    kinds : str, default="biuf"
        Allowed numpy dtype kinds (``"f"`` floats, ``"iu"`` integers, ``"b"`` booleans).
        Object arrays (pickled data) are always refused.
    ndim : sequence of int, optional
        Allowed numbers of dimensions.
    min_columns : int, optional
        For 2-D arrays, the fewest columns accepted (e.g. 3 for x y z).
    finite : bool, default=False
        Refuse NaN/inf values (coordinates).

    Returns
    -------
    array : ndarray of the file's shape and dtype

    Raises
    ------
    InputError
        The file does not exist.
    CorruptFileError
        Not a ``.npy`` file, a header that does not match the file's size (truncated or
        padded), a dtype, shape or value outside what is asked for.
    """
    path = require_file(path, what)
    fmt = np.lib.format
    try:
        size = path.stat().st_size
        with open_binary(path) as fh:
            version = fmt.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, fortran, dtype = fmt.read_array_header_2_0(fh)
            else:
                shape, fortran, dtype = fmt._read_array_header(fh, version)
            if dtype.hasobject:
                raise CorruptFileError(f"{path}: {what} holds Python objects (dtype {dtype}); "
                                       "only numeric arrays are read (no pickled data)")
            count = int(np.prod(shape, dtype=np.int64)) if shape else 1
            need = count * dtype.itemsize
            have = size - fh.tell()
            if have != need:
                raise CorruptFileError(
                    f"{path}: {what} header declares {dtype.str} {tuple(shape)} ({need} bytes) "
                    f"but the file holds {have} bytes of data; the file is "
                    f"{'truncated' if have < need else 'padded or not this format'}")
            arr = (np.frombuffer(fh.read(need), dtype=dtype, count=count).copy()
                   if isinstance(fh, io.BytesIO) else np.fromfile(fh, dtype=dtype, count=count))
    except CorruptFileError:
        raise
    except (ValueError, OSError, EOFError, SyntaxError, TypeError, OverflowError,
            MemoryError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: cannot read {what} as .npy "
                               f"({type(exc).__name__}: {exc})") from None
    arr = arr.reshape(shape, order="F" if fortran else "C")
    if dtype.kind not in kinds:
        raise CorruptFileError(f"{path}: {what} has dtype {dtype}, expected kind(s) {kinds!r}")
    if ndim is not None and arr.ndim not in tuple(ndim):
        raise CorruptFileError(f"{path}: {what} has shape {arr.shape}, expected "
                               f"{' or '.join(f'{d}-D' for d in ndim)}")
    if min_columns is not None and (arr.ndim != 2 or arr.shape[1] < min_columns):
        raise CorruptFileError(f"{path}: {what} has shape {arr.shape}, expected (N, >= "
                               f"{min_columns})")
    if finite:
        check_finite(path, arr, what)
    return np.ascontiguousarray(arr)


def check_finite(path, array, what: str) -> None:
    """Raise CorruptFileError naming ``path`` when a float ``array`` holds NaN/inf."""
    array = np.asarray(array)
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        rows = array.reshape(array.shape[0], -1) if array.ndim else array.reshape(1, 1)
        bad = int((~np.isfinite(rows)).any(axis=1).sum())
        raise CorruptFileError(f"{path}: {what} has NaN/inf values in {bad} of {len(rows)} rows")


# ---------------------------------------------------------------------- text, json
def read_json(path, *, what: str = "json file"):
    """Parse a json file; errors name the file."""
    path = require_file(path, what)
    try:
        with open_binary(path) as fh:
            return json.loads(fh.read())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: {what} is not valid JSON ({exc})") from None


def read_matrix_txt(path, shape: Sequence[int], *, what: str = "matrix") -> np.ndarray:
    """Read whitespace-separated numbers (e.g. a 4x4 pose) into float64 of ``shape``.

    Non-finite values such as ``-inf`` are returned as read; callers decide (ScanNet marks
    invalid poses with ``-inf``).
    """
    path = require_file(path, what)
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: {what} is not whitespace-separated numbers ({exc})") from None
    if values.size != int(np.prod(shape)):
        raise CorruptFileError(f"{path}: {what} has {values.size} numbers, expected "
                               f"{int(np.prod(shape))} for shape {tuple(shape)}")
    return values.reshape(shape)


#: The globals a detection-toolkit info pickle may name: numpy arrays, scalars and dtypes
#: (under numpy 1's and numpy 2's module names), the codec numpy uses for raw bytes in
#: protocol 2, and a few inert builtin containers. Nothing here can run other code.
SAFE_PICKLE_GLOBALS = frozenset({
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"),
    ("builtins", "slice"), ("builtins", "bytearray"),
    ("collections", "OrderedDict"),
})


class _RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only :data:`SAFE_PICKLE_GLOBALS`.

    Code runs in a pickle only through a global it names (a callable for ``REDUCE`` or a
    class for ``BUILD``/``NEWOBJ``); refusing every other global in :meth:`find_class` stops
    a payload before any of its calls happen.
    """

    def __init__(self, fh, path: Path, what: str):
        super().__init__(fh)
        self._path, self._what = path, what

    def find_class(self, module, name):
        # Python 2 names, which protocols 0-2 write (``__builtin__.set``).
        module, name = _compat_pickle.NAME_MAPPING.get(
            (module, name), (_compat_pickle.IMPORT_MAPPING.get(module, module), name))
        if (module, name) not in SAFE_PICKLE_GLOBALS:
            raise CorruptFileError(
                f"{self._path}: {self._what} refers to {module}.{name}, which an info pickle "
                "never needs (only numpy arrays and plain Python values are read); refusing "
                "to load it, since unpickling it could run code")
        import importlib
        return getattr(importlib.import_module(module), name)

    def persistent_load(self, pid):
        raise CorruptFileError(f"{self._path}: {self._what} uses persistent ids, which an info "
                               "pickle never does; refusing to load it")


def read_pickle(path, *, what: str = "pickle file"):
    """Load a detection-toolkit info pickle without running any code from it.

    Only plain Python values (dict, list, tuple, str, numbers, None, sets) and numpy arrays,
    scalars and dtypes are admitted (:data:`SAFE_PICKLE_GLOBALS`); a pickle naming any other
    global -- a class, a function, a ``__reduce__`` payload -- is refused before it can run.

    Parameters
    ----------
    path : str or PathLike
    what : str
        Used in messages.

    Raises
    ------
    InputError
        The file does not exist.
    CorruptFileError
        The file is truncated or not a pickle, or names a global outside the allowed set
        (the message names the file and the global).
    """
    path = require_file(path, what)
    try:
        with open_binary(path) as fh:
            return _RestrictedUnpickler(fh, path, what).load()
    except CorruptFileError:
        raise
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, KeyError,
            ValueError, TypeError, OverflowError, MemoryError, RecursionError,
            UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: cannot unpickle {what} ({type(exc).__name__}: {exc})") from None


def _natural_key(path: os.PathLike):
    """Sort key ordering ``2.jpg`` before ``10.jpg`` (numeric stems), then by name."""
    stem = as_path(path).stem
    return (0, int(stem), "") if stem.isdigit() else (1, 0, stem)


def check_image_size(image_size) -> Optional[tuple]:
    """A reader's ``image_size`` option: ``None`` (frames at their stored size) or a positive
    ``(width, height)`` pair, returned as a tuple of two ints."""
    if image_size is None:
        return None
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"image_size: expected (width, height), got {image_size!r}") from None
    if w < 1 or h < 1:
        raise InputError(f"image_size: expected positive (width, height), got {image_size!r}")
    return (w, h)
