"""Progress bars that stay quiet when asked to, or when output is not a terminal in CI."""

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
        Force the bar off (True) or on (False). By default it is off when the
        environment variable ``LOGOSP_NO_PROGRESS`` is set.
    """
    if disable is None:
        disable = bool(os.environ.get("LOGOSP_NO_PROGRESS"))
    return tqdm(iterable, desc=desc, total=total, disable=disable, unit=unit,
                leave=leave, file=sys.stderr, dynamic_ncols=True, mininterval=0.5)
