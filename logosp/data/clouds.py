"""Point-cloud files as scanners and reconstruction tools write them: PLY, PCD, LAS/LAZ, npy.

:func:`read_point_cloud` reads any of them into one :class:`PointCloud` (float64 ``xyz`` in
file order, optional ``rgb``, optional ``intensity``); nothing is reordered or dropped, so
index ``i`` of the result is point ``i`` of the file.

=========  ===================================================================  ==========
suffix     what is read                                                         library
=========  ===================================================================  ==========
``.ply``   vertex ``x y z``; ``red green blue`` (or ``r g b``, ``diffuse_*``),  plyfile
           ``intensity`` / ``scalar_intensity``; ascii or binary
``.pcd``   fields ``x y z``; ``rgb``/``rgba`` (packed, F or U) or ``r g b``;    pypcd4 for
           ``intensity`` / ``i``; DATA ``ascii``, ``binary``,                   binary,
           ``binary_compressed``                                                own ascii
``.las``   ``x y z`` (scaled and offset), ``red green blue`` (16 or 8 bit),     laspy
``.laz``   ``intensity``                                                        + lazrs
``.npy``   float (N, 3) xyz, (N, 4) xyz + intensity, (N, 6) xyz + rgb, or a     numpy
           structured array with fields ``x y z`` [``red green blue``/``r g b``]
           [``intensity``]; never unpickled
=========  ===================================================================  ==========

PCD bodies in ``DATA ascii`` are parsed here rather than by pypcd4: pypcd4 (1.5) reads an
ascii ``rgb`` column as a number, while PCL writes the packed colour there as an unsigned
integer (``4278190335`` is opaque blue) and Open3D as the float with those bits; it also
splits on single spaces only. Both conventions are read here (an integer token is the bit
pattern, any other token a float whose bits are the colour).

LAS/LAZ and PCD need the optional extra: ``pip install "logosp[scans]"`` (laspy, lazrs,
pypcd4); the error names it when they are missing.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from logosp.data.io import open_binary, read_ply, require_file
from logosp.exceptions import CorruptFileError, InputError
from logosp.utils.atomic import atomic_path
from logosp.utils.fs import RemotePath

__all__ = ["CLOUD_SUFFIXES", "PointCloud", "read_point_cloud", "intensity_to_rgb",
           "write_labelled_ply", "EXTRA_HINT"]

#: File suffixes :func:`read_point_cloud` reads.
CLOUD_SUFFIXES = (".ply", ".pcd", ".las", ".laz", ".npy")
#: How to install the optional readers.
EXTRA_HINT = 'pip install "logosp[scans]"'

_COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"),
                ("diffuse_red", "diffuse_green", "diffuse_blue"))
_INTENSITY_NAMES = ("intensity", "scalar_intensity", "i", "scalar_Intensity", "Intensity")


@dataclass(eq=False)
class PointCloud:
    """The points of one file, in file order.

    Attributes
    ----------
    xyz : ndarray of shape (N, 3), dtype float64
        Coordinates as stored (LAS scale and offset applied); may hold NaN (organised PCDs).
    rgb : ndarray of shape (N, 3), dtype uint8, or None
    intensity : ndarray of shape (N,), dtype float32, or None
    path : Path
    """

    xyz: np.ndarray
    rgb: Optional[np.ndarray]
    intensity: Optional[np.ndarray]
    path: Path

    @property
    def n_points(self) -> int:
        return int(self.xyz.shape[0])


def _colors_to_uint8(rgb: np.ndarray, path: Path) -> np.ndarray:
    """Colours of any integer/float scale as uint8: [0, 1] floats are scaled by 255, 16-bit
    values (max above 255) by 255/65535, 8-bit values kept."""
    rgb = np.asarray(rgb)
    if rgb.size == 0:
        return rgb.astype(np.uint8).reshape(-1, 3)
    if rgb.dtype.kind == "f":
        finite = rgb[np.isfinite(rgb)]
        top = float(finite.max()) if finite.size else 0.0
        rgb = np.nan_to_num(rgb, nan=0.0)
        if top <= 1.0:
            rgb = rgb * 255.0
    lo, hi = float(rgb.min()), float(rgb.max())
    if lo < 0:
        raise CorruptFileError(f"{path}: negative colour values (min {lo})")
    if hi > 65535:
        raise CorruptFileError(f"{path}: colour values above 65535 (max {hi}); not 8- or "
                               "16-bit colours")
    if hi > 255:
        rgb = np.asarray(rgb, dtype=np.float64) * (255.0 / 65535.0)
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def intensity_to_rgb(intensity: np.ndarray) -> np.ndarray:
    """Grey colours from intensities: the 1st-99th percentile range mapped to 0-255.

    Parameters
    ----------
    intensity : ndarray of shape (N,)

    Returns
    -------
    rgb : ndarray of shape (N, 3), dtype uint8
    """
    v = np.asarray(intensity, dtype=np.float64)
    finite = np.isfinite(v)
    if not finite.any():
        return np.full((v.shape[0], 3), 128, np.uint8)
    lo, hi = np.percentile(v[finite], [1.0, 99.0])
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    g = np.where(finite, np.clip((v - lo) * scale, 0, 255), 0.0) if scale else np.full(v.shape, 128.0)
    return np.repeat(np.round(g).astype(np.uint8)[:, None], 3, axis=1)


# ---------------------------------------------------------------------------------- PLY
def _read_ply_cloud(path: Path) -> PointCloud:
    v = read_ply(path)["vertex"]
    missing = [p for p in ("x", "y", "z") if p not in v]
    if missing:
        raise CorruptFileError(f"{path}: PLY vertices lack {missing} (have {sorted(v)})")
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    names = next((c for c in _COLOR_NAMES if all(k in v for k in c)), None)
    rgb = _colors_to_uint8(np.stack([v[k] for k in names], axis=1), path) if names else None
    key = next((k for k in _INTENSITY_NAMES if k in v), None)
    inten = np.asarray(v[key], dtype=np.float32) if key else None
    return PointCloud(xyz, rgb, inten, path)


# ---------------------------------------------------------------------------------- PCD
_PCD_TYPES = {("F", 4): np.float32, ("F", 8): np.float64, ("U", 1): np.uint8,
              ("U", 2): np.uint16, ("U", 4): np.uint32, ("U", 8): np.uint64,
              ("I", 1): np.int8, ("I", 2): np.int16, ("I", 4): np.int32, ("I", 8): np.int64}


def _pcd_header(path: Path, raw: bytes) -> tuple:
    """``(header dict, byte offset of the body)``; keys lower-case, values token lists."""
    header, pos = {}, 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise CorruptFileError(f"{path}: PCD header has no DATA line (not a PCD file?)")
        try:
            line = raw[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise CorruptFileError(f"{path}: PCD header is not ascii text (not a PCD file?)") from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.lower()] = values
        if key.lower() == "data":
            break
    need = [k for k in ("fields", "size", "type", "data") if k not in header]
    if need:
        raise CorruptFileError(f"{path}: PCD header lacks {[k.upper() for k in need]}")
    n = len(header["fields"])
    count = header.get("count", ["1"] * n)
    if len(header["size"]) != n or len(header["type"]) != n or len(count) != n:
        raise CorruptFileError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT have different "
                               "lengths")
    try:
        header["size"] = [int(s) for s in header["size"]]
        header["count"] = [int(c) for c in count]
        points = int(header["points"][0]) if "points" in header else (
            int(header["width"][0]) * int(header.get("height", ["1"])[0]))
    except (ValueError, KeyError, IndexError):
        raise CorruptFileError(f"{path}: PCD header SIZE/COUNT/POINTS are not integers") from None
    header["points"] = points
    for t, s in zip(header["type"], header["size"]):
        if (t, s) not in _PCD_TYPES:
            raise CorruptFileError(f"{path}: PCD field type {t}{s} is not one of F4 F8 U1-8 I1-8")
    return header, pos


def _pcd_ascii(path: Path, header: dict, body: bytes) -> dict:
    """Columns of an ascii PCD body by field name (first element of COUNT > 1 fields)."""
    names, counts = header["fields"], header["count"]
    width = sum(counts)
    tokens = body.split()
    n = header["points"]
    if len(tokens) < n * width:
        raise CorruptFileError(f"{path}: PCD ascii body has {len(tokens)} values, expected "
                               f"{n * width} ({n} points x {width}); the file is truncated")
    table = np.array(tokens[:n * width], dtype=object).reshape(n, width) if n else \
        np.empty((0, width), dtype=object)
    out, col = {}, 0
    for name, t, s, c in zip(names, header["type"], header["size"], counts):
        cells = table[:, col]
        col += c
        try:
            if name in ("rgb", "rgba") and s == 4:
                out[name] = _packed_ascii(cells)
            else:
                out[name] = np.array([float(x) for x in cells], dtype=np.float64)
        except ValueError as exc:
            raise CorruptFileError(f"{path}: PCD field {name!r} has a non-numeric value "
                                   f"({exc})") from None
    return out


def _packed_ascii(cells) -> np.ndarray:
    """Packed colours of ascii tokens as uint32: integer tokens are the bits (PCL's
    writer), other tokens floats whose bits are the colour (Open3D's)."""
    out = np.empty(len(cells), dtype=np.uint32)
    for i, tok in enumerate(cells):
        tok = tok.decode("ascii") if isinstance(tok, bytes) else str(tok)
        if re.fullmatch(r"[+]?\d+", tok):
            out[i] = int(tok) & 0xFFFFFFFF
        else:
            out[i] = np.array(float(tok), dtype=np.float32).view(np.uint32)
    return out


def _pcd_binary(path: Path, header: dict) -> dict:
    try:
        from pypcd4 import PointCloud as PCD
    except ImportError:
        raise InputError(f"{path}: reading binary PCD needs pypcd4; {EXTRA_HINT}") from None
    try:
        pc = PCD.from_fileobj(open_binary(path)) if isinstance(path, RemotePath) else PCD.from_path(path)
        data = pc.pc_data
    except Exception as exc:  # pypcd4 raises ValueError/RuntimeError/pydantic errors
        raise CorruptFileError(f"{path}: cannot read PCD ({type(exc).__name__}: "
                               f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if len(data) != header["points"]:
        raise CorruptFileError(f"{path}: PCD body holds {len(data)} points, header says "
                               f"{header['points']}; the file is truncated")
    out = {}
    for name in data.dtype.names:
        base = name.split("__")[0]
        if base not in out:
            arr = np.asarray(data[name])
            if base in ("rgb", "rgba") and arr.dtype.itemsize == 4:
                arr = arr.view(np.uint32)
            out[base] = arr
    return out


def _read_pcd_cloud(path: Path) -> PointCloud:
    raw = path.read_bytes()
    header, pos = _pcd_header(path, raw)
    mode = header["data"][0].lower() if header["data"] else ""
    if mode == "ascii":
        cols = _pcd_ascii(path, header, raw[pos:])
    elif mode in ("binary", "binary_compressed"):
        cols = _pcd_binary(path, header)
    else:
        raise CorruptFileError(f"{path}: PCD DATA {mode!r} is not ascii, binary or "
                               "binary_compressed")
    missing = [k for k in ("x", "y", "z") if k not in cols]
    if missing:
        raise CorruptFileError(f"{path}: PCD has no {missing} fields (has {list(cols)})")
    xyz = np.stack([np.asarray(cols[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
    rgb = None
    packed = cols.get("rgb", cols.get("rgba"))
    if packed is not None:
        p = np.asarray(packed)
        if p.dtype.kind == "f":  # 8-byte float rgb: not the packed layout
            raise CorruptFileError(f"{path}: PCD rgb field is not 4 bytes (packed 0x00RRGGBB)")
        p = p.astype(np.uint32)
        rgb = np.stack([(p >> 16) & 255, (p >> 8) & 255, p & 255], axis=1).astype(np.uint8)
    elif all(k in cols for k in ("r", "g", "b")):
        rgb = _colors_to_uint8(np.stack([cols[k] for k in ("r", "g", "b")], axis=1), path)
    key = next((k for k in _INTENSITY_NAMES if k in cols), None)
    inten = np.asarray(cols[key], dtype=np.float32) if key else None
    return PointCloud(xyz, rgb, inten, path)


# ------------------------------------------------------------------------------ LAS/LAZ
def _read_las_cloud(path: Path) -> PointCloud:
    try:
        import laspy
    except ImportError:
        raise InputError(f"{path}: reading LAS/LAZ needs laspy (and lazrs for LAZ); "
                         f"{EXTRA_HINT}") from None
    try:
        las = laspy.read(open_binary(path) if isinstance(path, RemotePath) else str(path))
    except Exception as exc:  # laspy raises LaspyException and plain errors on bad files
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "backend" in msg.lower() or ("laz" in msg.lower() and "decompress" in msg.lower()):
            raise InputError(f"{path}: reading LAZ needs lazrs ({msg}); {EXTRA_HINT}") from None
        raise CorruptFileError(f"{path}: cannot read LAS/LAZ ({type(exc).__name__}: {msg})") from None
    if len(las.points) != las.header.point_count:
        # laspy reads a truncated file's remaining points without complaint.
        raise CorruptFileError(f"{path}: LAS header declares {las.header.point_count} points, "
                               f"the file holds {len(las.points)}; it is truncated or damaged")
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1).astype(np.float64)
    dims = set(las.point_format.dimension_names)
    rgb = None
    if {"red", "green", "blue"} <= dims:
        rgb = _colors_to_uint8(np.stack([np.asarray(las.red), np.asarray(las.green),
                                         np.asarray(las.blue)], axis=1), path)
    inten = np.asarray(las.intensity, dtype=np.float32) if "intensity" in dims else None
    return PointCloud(xyz, rgb, inten, path)


# ---------------------------------------------------------------------------------- npy
def _read_npy_cloud(path: Path) -> PointCloud:
    try:
        arr = np.load(open_binary(path) if isinstance(path, RemotePath) else path,
                      allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise CorruptFileError(f"{path}: cannot read .npy ({exc}); object arrays are never "
                               "unpickled") from None
    if arr.dtype.names:
        names = arr.dtype.names
        if not all(k in names for k in ("x", "y", "z")):
            raise CorruptFileError(f"{path}: structured .npy lacks x y z fields (has {names})")
        xyz = np.stack([arr[k] for k in ("x", "y", "z")], axis=1).astype(np.float64)
        cn = next((c for c in _COLOR_NAMES if all(k in names for k in c)), None)
        rgb = _colors_to_uint8(np.stack([arr[k] for k in cn], axis=1), path) if cn else None
        key = next((k for k in _INTENSITY_NAMES if k in names), None)
        inten = np.asarray(arr[key], dtype=np.float32) if key else None
        return PointCloud(xyz, rgb, inten, path)
    if arr.ndim != 2 or arr.shape[1] not in (3, 4, 6) or arr.dtype.kind not in "fiu":
        raise CorruptFileError(f"{path}: expected a numeric (N, 3) xyz, (N, 4) xyz+intensity "
                               f"or (N, 6) xyz+rgb array, got {arr.dtype} {arr.shape}")
    xyz = arr[:, :3].astype(np.float64)
    rgb = _colors_to_uint8(arr[:, 3:6], path) if arr.shape[1] == 6 else None
    inten = arr[:, 3].astype(np.float32) if arr.shape[1] == 4 else None
    return PointCloud(xyz, rgb, inten, path)


_READERS = {".ply": _read_ply_cloud, ".pcd": _read_pcd_cloud, ".las": _read_las_cloud,
            ".laz": _read_las_cloud, ".npy": _read_npy_cloud}


def read_point_cloud(path) -> PointCloud:
    """Read a point-cloud file (suffix picks the format, see the module table).

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    PointCloud
        Every point of the file in file order.

    Raises
    ------
    InputError
        Missing file, unknown suffix, or the optional reader not installed (the message
        says ``pip install "logosp[scans]"``).
    CorruptFileError
        The file cannot be read as its format, or has no x y z.

    Examples
    --------
    >>> import tempfile, pathlib, numpy as np
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.npy"
    >>> np.save(p, np.arange(12, dtype=np.float32).reshape(4, 3))
    >>> c = read_point_cloud(p); c.n_points, c.rgb is None
    (4, True)
    """
    path = require_file(path, "point cloud")
    suffix = path.suffix.lower()
    if suffix not in _READERS:
        raise InputError(f"{path}: unknown point-cloud suffix {suffix!r}; expected one of "
                         f"{list(CLOUD_SUFFIXES)}")
    cloud = _READERS[suffix](path)
    n = cloud.n_points
    if cloud.rgb is not None and cloud.rgb.shape != (n, 3):
        raise CorruptFileError(f"{path}: {cloud.rgb.shape[0]} colours for {n} points")
    if cloud.intensity is not None and cloud.intensity.shape != (n,):
        raise CorruptFileError(f"{path}: {cloud.intensity.shape[0]} intensities for {n} points")
    return cloud


def write_labelled_ply(path, xyz, rgb, labels, *, double: Optional[bool] = None) -> None:
    """Write points with their colour and an int ``label`` property, atomically.

    Parameters
    ----------
    path : str or PathLike
    xyz : ndarray of shape (N, 3)
        Stored as float (or double when ``double``; default: double when any coordinate's
        magnitude exceeds 1e4, where float32 would lose centimetres).
    rgb : ndarray of shape (N, 3), dtype uint8
    labels : ndarray of shape (N,), integer
        Stored as int32 ``label``.
    """
    from plyfile import PlyData, PlyElement

    xyz = np.asarray(xyz, dtype=np.float64)
    rgb = np.asarray(rgb)
    labels = np.asarray(labels)
    n = xyz.shape[0]
    if xyz.shape != (n, 3) or rgb.shape != (n, 3) or labels.shape != (n,):
        raise InputError(f"write_labelled_ply: expected xyz (N, 3), rgb (N, 3), labels (N,); "
                         f"got {xyz.shape}, {rgb.shape}, {labels.shape}")
    if double is None:
        finite = xyz[np.isfinite(xyz)]
        double = bool(finite.size and np.abs(finite).max() > 1e4)
    ft = "f8" if double else "f4"
    vert = np.empty(n, dtype=[("x", ft), ("y", ft), ("z", ft), ("red", "u1"), ("green", "u1"),
                              ("blue", "u1"), ("label", "i4")])
    vert["x"], vert["y"], vert["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    vert["label"] = labels
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vert, "vertex")], byte_order="<").write(str(tmp))
