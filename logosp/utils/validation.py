"""Argument checks shared by the stages, with messages that name the argument."""

from __future__ import annotations

import numbers

from logosp.exceptions import InputError

__all__ = ["check_int"]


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
