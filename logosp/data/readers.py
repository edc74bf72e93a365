"""Dataset readers by name: :func:`get_reader` and the layout detection, read from the
dataset registry (:mod:`logosp.data.registry`), where each dataset declares its layouts.

Every reader implements :class:`logosp.data.registry.Reader`: ``Reader(root, **options)``
validates ``root`` and the options; ``scene_ids(split)``, ``read(scene_id)``,
``options()``, ``has_frames(scene_ids)``, and ``dataset``, ``format``, ``splits``.

=============  =========  ==========================================================
dataset        format     layout
=============  =========  ==========================================================
scannet        raw        ScanNet v2 release (``scans/<scene>/..._vh_clean_2.ply``)
scannet        toolkit    detection-toolkit export (``vert.npy`` + infos pickle)
s3dis          raw        ``Stanford3dDataset_v1.2_Aligned_Version`` (+ 2D-3D-S frames)
nuscenes       raw        v1.0 release (``v1.0-*/*.json``, ``samples/``, ``lidarseg/``)
nuscenes       info       detection-toolkit info pickles (``data_list``)
semantickitti  raw        ``sequences/NN/velodyne/*.bin`` + ``labels/*.label``
semantickitti  npy        ``sequences/NN/<frame>_points.npy`` + ``_labels.npy``
scans          raw        your own ``<scan>.ply|pcd|las|laz|npy`` (+ ``<scan>/`` frames)
demo           generated  the embedded demo's procedural rooms (no folder)
=============  =========  ==========================================================
"""

from __future__ import annotations

from typing import Optional

from logosp.data.registry import get_dataset

__all__ = ["get_reader", "detect_format", "reader_options"]


def detect_format(dataset: str, root) -> str:
    """Guess the format of the dataset at ``root`` from its files.

    Raises
    ------
    ConfigError
        Unknown dataset.
    InputError
        When no known layout is found (the message lists what was looked for).
    """
    return get_dataset(dataset).detect_format(root)


def reader_options(dataset: str, format: str) -> tuple:
    """Names of the keyword options the reader of (dataset, format) accepts."""
    return tuple(o.name for o in get_dataset(dataset).reader_options(format))


def get_reader(dataset: str, root, format: Optional[str] = None, **options):
    """Make the reader of ``dataset`` in ``format`` (detected from ``root`` when None).

    Parameters
    ----------
    dataset : str
        A registered dataset (:func:`logosp.data.registry.dataset_names`): scannet, s3dis,
        nuscenes, semantickitti, scans, demo, or one you registered.
    root : str or PathLike
        The dataset folder, as its owners publish it (see each reader).
    format : str, optional
        One of the formats of the table in the module docstring.
    **options
        Keyword options of the reader (e.g. ``frame_stride=20`` for ScanNet raw).

    Returns
    -------
    reader : logosp.data.registry.Reader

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
    return get_dataset(dataset).reader(root, format, **options)
