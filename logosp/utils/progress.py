"""Progress bars on a terminal only: off when stderr is not a TTY (a Ray job's log, CI, a
file) or when ``LOGOSP_NO_PROGRESS`` is set; callers log one line per stage/epoch instead.

Where a long job is now: ``progress.json`` stage markers (:func:`write_progress`), written
at the entry of each stage (a store's per-scene steps, a training run's phases, epochs and
pseudo-labels), so that a user (or a test that kills the job) can see which stage it is in
and how far it got.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Iterable, Optional, TypeVar

from tqdm.auto import tqdm

__all__ = ["PROGRESS_FILE", "progress", "read_progress", "write_progress"]

#: The stage marker's file name, in the folder of what it describes (a store, a run folder).
PROGRESS_FILE = "progress.json"

T = TypeVar("T")


def progress(iterable: Iterable[T] | None = None, *, desc: str = "", total: int | None = None,
             disable: bool | None = None, unit: str = "it", leave: bool = True) -> tqdm:
    """Wrap ``iterable`` in a tqdm bar written to stderr.

    Parameters
    ----------
    iterable : iterable, optional
        What to iterate; ``None`` gives a manual bar (call ``update``).
    desc : str
        Label shown before the bar.
    total : int, optional
        Length when ``iterable`` has none.
    disable : bool, optional
        True forces the bar off. By default (None) it is off when the environment variable
        ``LOGOSP_NO_PROGRESS`` is set and otherwise follows tqdm's own TTY detection: no bar
        unless stderr is a terminal, so logs hold no bar fragments.
    """
    if disable is None and os.environ.get("LOGOSP_NO_PROGRESS"):
        disable = True
    elif disable is False:
        disable = None  # even when asked, never draw a bar into a file or pipe
    return tqdm(iterable, desc=desc, total=total, disable=disable, unit=unit,
                leave=leave, file=sys.stderr, dynamic_ncols=True, mininterval=0.5)


def write_progress(folder, stage: str, **state) -> None:
    """Record that ``stage`` was entered: ``folder/progress.json`` becomes ``{"stage": stage,
    **state, "pid": ..., "time": ...}``, replaced atomically (a reader never sees half a
    file).

    Parameters
    ----------
    folder : str or PathLike
        The store or run folder the stage works on (local or ``s3://``/``gs://``).
    stage : str
        e.g. ``"prepare"``, ``"distill"``, ``"pseudo_labels"``, ``"done"``.
    **state
        JSON values saying how far the work is at this entry (``scenes_done``,
        ``epochs_done``, ``round``, ``scene``, ...).
    """
    from logosp.utils.atomic import atomic_write_text

    record = {"stage": stage, **state, "pid": os.getpid(), "time": round(time.time(), 3)}
    atomic_write_text(f"{str(folder).rstrip('/')}/{PROGRESS_FILE}",
                      json.dumps(record, sort_keys=False) + "\n")


def read_progress(folder) -> Optional[dict]:
    """The last stage marker :func:`write_progress` left in the local ``folder`` (None when
    there is none yet)."""
    try:
        return json.loads((Path(folder) / PROGRESS_FILE).read_text())
    except FileNotFoundError:
        return None
