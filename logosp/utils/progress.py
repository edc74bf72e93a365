"""Progress bars on a terminal only: off when stderr is not a TTY (a Ray job's log, CI, a
file) or when ``LOGOSP_NO_PROGRESS`` is set; callers log one line per stage/epoch instead."""

from __future__ import annotations

import os
import sys
from typing import Iterable, TypeVar

from tqdm.auto import tqdm

__all__ = ["progress"]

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
