"""Argument checks shared by the stages, with messages that name the argument."""

from __future__ import annotations

import numbers

import numpy as np

from logosp.exceptions import InputError

__all__ = ["check_int", "integer_ids"]


def check_int(name: str, value, minimum: int = 0) -> int:
    """``value`` as an int, or :class:`~logosp.exceptions.InputError` naming ``name``.

    Parameters
    ----------
    name : str
        The argument's name, first in the message.
    value : object
        Must be an integral number (not a bool) ``>= minimum``.
    minimum : int, default=0

    Returns
    -------
    int
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise InputError(f"{name}: must be >= {minimum}, got {value}")
    return int(value)


def integer_ids(name: str, arr: np.ndarray) -> np.ndarray:
    """Id array ``arr`` as int64, or :class:`~logosp.exceptions.InputError` naming ``name``.

    Integer arrays are taken as they are; float arrays only when every value is a finite
    whole number (labels saved as floats), never rounded.

    Parameters
    ----------
    name : str
    arr : ndarray

    Returns
    -------
    ndarray, dtype int64
    """
    if arr.dtype.kind not in "iu":
        if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            arr = arr.astype(np.int64)
        else:
            raise InputError(f"{name}: expected integer ids, got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)
