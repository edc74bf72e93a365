"""Registry of dataset readers: (dataset, format) → a reader class.

Every reader has the same small interface:

- ``Reader(root, **options)`` validates ``root`` and the options;
- ``reader.scene_ids(split) -> list of str`` lists the scenes of a split;
- ``reader.read(scene_id) -> Scene`` reads one scene, validated, labels in the evaluated
  class ids (``-1`` ignore);
- ``reader.options() -> dict`` the settings that shape the scenes;
- ``reader.dataset``, ``reader.format``, ``reader.splits``.

Readers are picklable, so one can be shipped to Ray tasks that each read a scene.

=============  ========  ==========================================================
dataset        format    layout
=============  ========  ==========================================================
scannet        raw       ScanNet v2 release (``scans/<scene>/..._vh_clean_2.ply``)
scannet        toolkit   detection-toolkit export (``vert.npy`` + infos pickle)
s3dis          raw       ``Stanford3dDataset_v1.2_Aligned_Version`` (+ 2D-3D-S frames)
nuscenes       raw       v1.0 release (``v1.0-*/*.json``, ``samples/``, ``lidarseg/``)
nuscenes       info      detection-toolkit info pickles (``data_list``)
semantickitti  raw       ``sequences/NN/velodyne/*.bin`` + ``labels/*.label``
semantickitti  npy       ``sequences/NN/<frame>_points.npy`` + ``_labels.npy``
scans          raw       your own ``<scan>.ply|pcd|las|laz|npy`` (+ ``<scan>/`` frames)
=============  ========  ==========================================================
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Optional

from logosp.data.nuscenes import NuScenesInfoReader, NuScenesReader
from logosp.data.s3dis import S3DISReader
from logosp.data.scans import ScansReader
from logosp.data.scannet import ScanNetRawReader, ScanNetToolkitReader
from logosp.data.semantickitti import SemanticKITTINpyReader, SemanticKITTIReader
from logosp.exceptions import ConfigError, InputError

__all__ = ["READERS", "get_reader", "detect_format", "reader_options"]

#: (dataset, format) → reader class.
READERS = {
    ("scannet", "raw"): ScanNetRawReader,
    ("scannet", "toolkit"): ScanNetToolkitReader,
    ("s3dis", "raw"): S3DISReader,
    ("nuscenes", "raw"): NuScenesReader,
    ("nuscenes", "info"): NuScenesInfoReader,
    ("semantickitti", "raw"): SemanticKITTIReader,
    ("semantickitti", "npy"): SemanticKITTINpyReader,
    ("scans", "raw"): ScansReader,
}


def _datasets() -> list:
    return sorted({d for d, _ in READERS})


def detect_format(dataset: str, root) -> str:
    """Guess the format of the dataset at ``root`` from its files.

    Raises
    ------
    InputError
        When no known layout is found (the message lists what was looked for).
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"root: {root} is not a directory")
    if dataset == "scannet":
        if (root / "scans").is_dir() or any(root.glob("*/*_vh_clean_2.ply")):
            return "raw"
        if any(root.glob("*/vert.npy")) or any(root.glob("*_vert.npy")) or \
                (root / "scannet_instance_data").is_dir():
            return "toolkit"
        looked = "scans/ or */<scene>_vh_clean_2.ply (raw), */vert.npy or scannet_instance_data/ (toolkit)"
    elif dataset in ("s3dis", "scans"):
        return "raw"
    elif dataset == "nuscenes":
        if any(root.glob("v1.0-*/sample.json")):
            return "raw"
        if any(root.glob("*.pkl")):
            return "info"
        looked = "v1.0-*/sample.json (raw) or *.pkl info files (info)"
    elif dataset == "semantickitti":
        if any(root.glob("sequences/*/velodyne")):
            return "raw"
        if any(root.glob("sequences/*/*_points.npy")):
            return "npy"
        looked = "sequences/*/velodyne/ (raw) or sequences/*/*_points.npy (npy)"
    else:
        raise ConfigError(f"dataset: unknown dataset {dataset!r}; expected one of {_datasets()}")
    raise InputError(f"{root}: no {dataset} data found (looked for {looked})")


def reader_options(dataset: str, format: str) -> tuple:
    """Names of the keyword options the reader of (dataset, format) accepts."""
    cls = _lookup(dataset, format)
    params = inspect.signature(cls.__init__).parameters
    return tuple(n for n, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY)


def _lookup(dataset: str, format: str):
    if not isinstance(dataset, str) or dataset.lower() not in _datasets():
        raise ConfigError(f"dataset: unknown dataset {dataset!r}; expected one of {_datasets()}")
    key = (dataset.lower(), format)
    if key not in READERS:
        formats = sorted(f for d, f in READERS if d == key[0])
        raise ConfigError(f"format: {dataset} has no {format!r} reader; expected one of {formats}")
    return READERS[key]


def get_reader(dataset: str, root, format: Optional[str] = None, **options):
    """Make the reader of ``dataset`` in ``format`` (detected from ``root`` when None).

    Parameters
    ----------
    dataset : {"scannet", "s3dis", "nuscenes", "semantickitti", "scans"}
    root : str or PathLike
        The dataset folder, as its owners publish it (see each reader).
    format : str, optional
        One of the formats of the table in the module docstring.
    **options
        Keyword options of the reader (e.g. ``frame_stride=20`` for ScanNet raw).

    Returns
    -------
    reader
        An instance with ``scene_ids(split)`` and ``read(scene_id)``.

    Raises
    ------
    ConfigError
        Unknown dataset, format, or an option the reader does not take.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp()); (root / "sequences").mkdir()
    >>> get_reader("semantickitti", root, "npy").scene_ids("val")
    []
    """
    dataset = dataset.lower() if isinstance(dataset, str) else dataset
    if format is None:
        _lookup(dataset, "raw")
        format = detect_format(dataset, root)
    cls = _lookup(dataset, format)
    allowed = reader_options(dataset, format)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ConfigError(f"options: {unknown} do not apply to the {dataset} {format} reader; "
                          f"it accepts {list(allowed)}")
    return cls(root, **options)
