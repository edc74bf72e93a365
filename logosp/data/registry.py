"""The dataset registry: what a dataset is, declared once, in the dataset's own module.

Each dataset module (:mod:`logosp.data.scannet`, :mod:`~logosp.data.s3dis`,
:mod:`~logosp.data.nuscenes`, :mod:`~logosp.data.semantickitti`, :mod:`~logosp.data.scans`
and the embedded demo's :mod:`~logosp.data.synthetic`) ends with a ``DATASET =``
:class:`Dataset` declaration: its layouts and their readers, how a layout is recognised, the
default splits, the class table, capabilities (frames, labels, intensity), the image size the
encoder reads, the superpoint preset and any command-line flag of its own. Everything that
used to be a per-dataset table (the reader table, the format detection, the default splits,
the class tables, the feature settings, the superpoint presets, the jobs' extra flags) is read
from here.

A reader (one per layout) implements :class:`Reader`; readers are picklable, so one can be
shipped to the Ray tasks that each read a scene.

Adding a dataset is one module that declares a :class:`Dataset` and a call to
:func:`register` (the README's "Adding a dataset" shows a complete one); in the process that
registered it, the job runner (:func:`logosp.cli.run.job_main`,
:func:`logosp.pipeline.run_job`), the readers and the config presets pick it up. (The
``logosp`` command lists the built-in datasets; a new one in logosp itself is a module added
to ``_BUILTIN``.)

Examples
--------
>>> from logosp.data.registry import get_dataset
>>> ds = get_dataset("nuscenes")
>>> ds.splits, ds.formats_list(), ds.capabilities()["frames"]
(('train', 'val'), ['raw', 'info'], True)
"""

from __future__ import annotations

import argparse
import importlib
import inspect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Protocol, Sequence, runtime_checkable

from logosp.exceptions import ConfigError, InputError
from logosp.utils.fs import as_path

__all__ = ["Dataset", "Flag", "Reader", "ReaderOption", "SourceReader", "dataset_names", "get_dataset",
           "register", "unregister"]


@runtime_checkable
class Reader(Protocol):
    """The interface of a dataset reader (one class per layout of a dataset).

    ``Reader(root, **options)`` validates ``root`` and the keyword-only options (their
    annotations and defaults are the options :meth:`Dataset.reader_options` lists).
    """

    dataset: str
    format: str
    splits: tuple
    root: Path

    def scene_ids(self, split: str = "all") -> list:
        """Scene ids of ``split`` (one of :attr:`splits`), in a fixed order."""

    def read(self, scene_id: str):
        """One :class:`~logosp.data.scene.Scene`, validated; labels in the evaluated class
        ids (``-1`` ignore)."""

    def options(self) -> dict:
        """The settings that shape the scenes (recorded in the store; resume key)."""

    def has_frames(self, scene_ids: Sequence[str]) -> bool:
        """True when some of ``scene_ids`` comes with posed camera frames that are read."""


@runtime_checkable
class SourceReader(Reader, Protocol):
    """A reader whose scenes are files the user gave (:attr:`Dataset.source_points`)."""

    def cloud_path(self, scene_id: str) -> Path:
        """The file the scene was read from."""

    def source_points(self, scene_id: str) -> tuple:
        """``(cloud, rgb, kept)``: every point of the file in file order, the colours the
        scene uses, and which points the scene keeps (bool, one per file point)."""


@dataclass(frozen=True)
class ReaderOption:
    """One keyword option of a reader: ``name``, its annotation (``type``) and ``default``."""

    name: str
    type: Any
    default: Any


@dataclass(frozen=True)
class Flag:
    """A job flag of one dataset that sets one reader option.

    Parameters
    ----------
    flag : str
        e.g. ``"--version"``.
    option : str
        The reader option it sets.
    help : str
    type : callable, optional
        Parses the command-line text (default: kept as a string).
    default : object, optional
        Used when the flag is not given (None: the reader's own default).
    metavar : str, optional
    """

    flag: str
    option: str
    help: str
    type: Optional[Callable] = None
    default: Any = None
    metavar: Optional[str] = None

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        kw = {"default": self.default, "help": self.help, "dest": self.dest}
        if self.type is not None:
            kw["type"] = self.type
        if self.metavar:
            kw["metavar"] = self.metavar
        parser.add_argument(self.flag, **kw)


@dataclass(frozen=True)
class Dataset:
    """A dataset as the whole library sees it (module docstring).

    Parameters
    ----------
    name : str
        Lower-case identifier (``logosp run NAME``, presets ``NAME-paper``).
    title : str
        How people write it ("ScanNet v2").
    formats : mapping of str to reader class
        Layout name -> :class:`Reader` class; the first is the one assumed when
        ``detect`` finds nothing to choose between.
    layouts : mapping of str to tuple of str, optional
        Format -> glob patterns under the root (``"sequences/*/velodyne"``); the first
        format with a match is the layout found. Empty: the dataset has one layout.
    detect : callable, optional
        ``detect(root: Path) -> format or None``, for layouts globs cannot tell apart
        (instead of ``layouts``).
    looked_for : str
        What ``detect`` looks for, for the error when it finds none (made from ``layouts``
        when empty).
    splits : (str, str)
        Default (training, evaluation) splits of the jobs.
    classes : tuple of str, optional
        The evaluated classes (index = stored label id). None: the user chooses the class
        count (``--classes N``; your own scans).
    frames, labels, intensity : bool
        Whether the dataset can come with posed camera frames, labels, lidar intensity.
    needs_root : bool
        False for a generated dataset (the demo): ``root`` is ignored.
    image_size : (int, int), optional
        (height, width) the DINOv2 encoder reads the frames at (multiples of 14); None: each
        frame's own size. The config presets' ``projection.input_size``.
    superpoints : mapping
        The ``<name>-paper`` presets' :class:`~logosp.config.SuperpointConfig` fields that
        differ from the defaults (the method, voxel size and parameters).
    flags : tuple of Flag
        Dataset-specific job flags, each setting one reader option.
    preset : mapping
        For a dataset added outside logosp: ``section.field`` -> value overrides of its
        default presets (ScanNet's indoor schedule at the dataset's class count; e.g.
        ``{"grouper.n_groups": 10, "network.voxel_size": 0.1}``). The built-in datasets'
        presets are written out in :mod:`logosp.config`.
    source_points : bool
        The reader maps scenes back to their files (:class:`SourceReader`): predictions are
        written for every point of the file, in file order, and errors name the file.
    torch_threads : int, optional
        Torch threads of the job's own process when ``LOGOSP_TORCH_THREADS`` is not set;
        None: every CPU the process is given (:func:`logosp.utils.threads.
        limit_torch_threads`). The demo's is 1: its small layers run no faster on more
        threads here, and one thread gives its documented metrics on any machine
        (benchmarks/README.md, "the demo's thread count").
    """

    name: str
    title: str
    formats: Mapping[str, type]
    layouts: Mapping[str, tuple] = field(default_factory=dict)
    detect: Optional[Callable[[Path], Optional[str]]] = None
    looked_for: str = ""
    splits: tuple = ("train", "val")
    classes: Optional[tuple] = None
    frames: bool = True
    labels: bool = True
    intensity: bool = False
    needs_root: bool = True
    image_size: Optional[tuple] = None
    superpoints: Mapping[str, Any] = field(default_factory=dict)
    flags: tuple = ()
    preset: Mapping[str, Any] = field(default_factory=dict)
    source_points: bool = False
    torch_threads: Optional[int] = None

    # ----------------------------------------------------------------- layouts
    def formats_list(self) -> list:
        return list(self.formats)

    def detect_format(self, root) -> str:
        """The layout of the dataset at ``root``.

        Raises
        ------
        InputError
            ``root`` is not a folder, or holds no known layout (the message lists what was
            looked for).
        """
        if not self.needs_root:
            return self.formats_list()[0]
        root = as_path(root)  # a folder, or a bucket prefix (s3://, gs://)
        if not root.is_dir():
            raise InputError(f"root: {root} is not a directory")
        if self.detect is not None:
            found = self.detect(root)
        elif self.layouts:
            found = next((f for f, globs in self.layouts.items()
                          if any(any(root.glob(g)) for g in globs)), None)
        else:
            return self.formats_list()[0]
        if found is None:
            looked = self.looked_for or " or ".join(
                f"{' or '.join(globs)} ({f})" for f, globs in self.layouts.items())
            raise InputError(f"{root}: no {self.name} data found (looked for {looked})")
        return found

    def reader_class(self, format: str) -> type:
        if format not in self.formats:
            raise ConfigError(f"format: {self.name} has no {format!r} reader; expected one of "
                              f"{sorted(self.formats)}")
        return self.formats[format]

    def reader_options(self, format: str) -> tuple:
        """The keyword options of the ``format`` reader, as :class:`ReaderOption` s."""
        params = inspect.signature(self.reader_class(format).__init__).parameters
        return tuple(ReaderOption(n, p.annotation, p.default) for n, p in params.items()
                     if p.kind is inspect.Parameter.KEYWORD_ONLY)

    def reader(self, root, format: Optional[str] = None, **options):
        """A reader of the dataset at ``root`` (layout detected when ``format`` is None).

        Raises
        ------
        ConfigError
            Unknown format, or an option the reader does not take.
        InputError
            ``root`` holds no known layout.
        """
        format = self.detect_format(root) if format is None else format
        cls = self.reader_class(format)
        allowed = [o.name for o in self.reader_options(format)]
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise ConfigError(f"options: {unknown} do not apply to the {self.name} {format} "
                              f"reader; it accepts {allowed}")
        return cls(root, **options)

    # ---------------------------------------------------------------- settings
    def class_names(self) -> tuple:
        if self.classes is None:
            raise ConfigError(f"dataset: {self.name} has no class table (the class count is "
                              "yours: --classes N)")
        return tuple(self.classes)

    def capabilities(self) -> dict:
        return {"frames": self.frames, "labels": self.labels, "intensity": self.intensity,
                "class_table": self.classes is not None, "needs_root": self.needs_root}

    def reader_flags(self, args) -> dict:
        """Reader options set by the dataset's :attr:`flags` in parsed ``args``."""
        out = {}
        for f in self.flags:
            value = getattr(args, f.dest, None)
            if value is not None:
                out[f.option] = value
        return out


_REGISTRY: dict = {}
#: Modules that declare the built-in datasets (imported on first use: the declarations
#: need the reader classes, whose modules need this one).
_BUILTIN = ("scannet", "s3dis", "nuscenes", "semantickitti", "scans", "synthetic")
_state = {"loaded": False, "loading": False}


def _load_builtin() -> None:
    # "loading" stops the recursion through register(); "loaded" is set only once every
    # module imported, so a failed import is retried (and raised) on the next call.
    if _state["loaded"] or _state["loading"]:
        return
    _state["loading"] = True
    try:
        for mod in _BUILTIN:
            register(importlib.import_module(f"logosp.data.{mod}").DATASET, replace=True)
        _state["loaded"] = True
    finally:
        _state["loading"] = False


def register(dataset: Dataset, *, replace: bool = False) -> Dataset:
    """Add ``dataset`` to the registry (``replace=True`` to redefine a name).

    Raises
    ------
    ConfigError
        A name already registered (without ``replace``), or not a :class:`Dataset`.
    """
    if not isinstance(dataset, Dataset):
        raise ConfigError(f"register: expected a logosp.data.registry.Dataset, got "
                          f"{type(dataset).__name__}")
    if not dataset.name or dataset.name != dataset.name.lower() or "-" in dataset.name:
        raise ConfigError(f"register: dataset names are lower case without '-', got "
                          f"{dataset.name!r}")
    if not dataset.formats:
        raise ConfigError(f"register: dataset {dataset.name!r} declares no reader")
    _load_builtin()
    if dataset.name in _REGISTRY and not replace:
        raise ConfigError(f"register: a dataset {dataset.name!r} is registered already "
                          "(replace=True redefines it)")
    _REGISTRY[dataset.name] = dataset
    return dataset


def unregister(name: str) -> None:
    """Remove a dataset (a test's toy dataset); unknown names are ignored."""
    _REGISTRY.pop(name, None)


def dataset_names(*, with_classes: bool = False, with_root: bool = False) -> list:
    """Registered dataset names, sorted; optionally only those with a class table or a root
    folder."""
    _load_builtin()
    return sorted(n for n, d in _REGISTRY.items()
                  if (not with_classes or d.classes is not None)
                  and (not with_root or d.needs_root))


def get_dataset(name: str) -> Dataset:
    """The registered dataset ``name`` (case-insensitive).

    Raises
    ------
    ConfigError
        Unknown name; the message lists the known ones.
    """
    _load_builtin()
    key = name.lower() if isinstance(name, str) else name
    if key not in _REGISTRY:
        raise ConfigError(f"dataset: unknown dataset {name!r}; expected one of "
                          f"{sorted(_REGISTRY)}")
    return _REGISTRY[key]
