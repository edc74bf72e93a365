"""Parameter constraints for the grouping estimators, checked as ``fit`` starts.

scikit-learn keeps its constraint machinery private (``sklearn.utils._param_validation``), so a
peer package cannot rely on it across releases; this is the small subset :class:`GFTGrouper`
needs, with scikit-learn's message wording ("The 'affinity' parameter of GFTGrouper must be a
str among {...}. Got 'full' instead.") so users meet the same errors as in scikit-learn.

A constraint is one of: an :class:`Interval`, an :class:`Options`, ``None`` (the value may be
``None``), a type (``isinstance``), ``callable``, or the strings ``"boolean"`` and
``"verbose"`` (bool or int).
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = ["Interval", "Options", "validate_parameters"]


class Interval:
    """Numbers of ``type`` between ``left`` and ``right`` (``None``: unbounded).

    Parameters
    ----------
    type : {numbers.Integral, numbers.Real}
        ``numbers.Real`` admits ints too; neither admits bools.
    left, right : float or None
    closed : {"left", "right", "both", "neither"}
    """

    def __init__(self, type, left, right, *, closed):
        self.type = type
        self.left = left
        self.right = right
        self.closed = closed

    def is_satisfied_by(self, value) -> bool:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, self.type):
            return False
        if self.left is not None:
            if value < self.left or (value == self.left and self.closed in ("right", "neither")):
                return False
        if self.right is not None:
            if value > self.right or (value == self.right and self.closed in ("left", "neither")):
                return False
        return True

    def __str__(self) -> str:
        kind = "an int" if self.type is numbers.Integral else "a float"
        lo = "-inf" if self.left is None else self.left
        hi = "inf" if self.right is None else self.right
        if self.type is not numbers.Integral:
            lo = lo if self.left is None else float(lo)
            hi = hi if self.right is None else float(hi)
        lb = "[" if self.closed in ("left", "both") else "("
        rb = "]" if self.closed in ("right", "both") else ")"
        return f"{kind} in the range {lb}{lo}, {hi}{rb}"


class Options:
    """One of a fixed set of strings."""

    def __init__(self, options):
        self.options = frozenset(options)

    def is_satisfied_by(self, value) -> bool:
        return isinstance(value, str) and value in self.options

    def __str__(self) -> str:
        return "a str among {" + ", ".join(repr(o) for o in sorted(self.options)) + "}"


def _satisfied(constraint, value) -> bool:
    if constraint is None:
        return value is None
    if constraint == "boolean":
        return isinstance(value, (bool, np.bool_))
    if constraint == "verbose":
        return isinstance(value, (bool, np.bool_, numbers.Integral))
    if constraint is callable:
        return callable(value)
    if isinstance(constraint, type):
        return isinstance(value, constraint)
    return constraint.is_satisfied_by(value)


def _describe(constraint) -> str:
    if constraint is None:
        return "None"
    if constraint == "boolean":
        return "an instance of 'bool'"
    if constraint == "verbose":
        return "an instance of 'bool' or 'int'"
    if constraint is callable:
        return "a callable"
    if isinstance(constraint, type):
        # scikit-learn's naming: builtins bare ('str'), others qualified
        module = "" if constraint.__module__ == "builtins" else f"{constraint.__module__}."
        return f"an instance of '{module}{constraint.__qualname__}'"
    return str(constraint)


def validate_parameters(constraints: dict, params: dict, owner: str, error=ValueError) -> None:
    """Raise ``error`` for the first parameter in ``params`` that meets none of its constraints.

    Parameters
    ----------
    constraints : dict of str to list
        Allowed values per parameter name (parameters not listed are not checked).
    params : dict of str to object
        ``estimator.get_params(deep=False)``.
    owner : str
        Class name for the message.
    error : type of Exception, default=ValueError
    """
    for name, allowed in constraints.items():
        value = params[name]
        if any(_satisfied(c, value) for c in allowed):
            continue
        described = [_describe(c) for c in allowed]
        text = described[0] if len(described) == 1 else (
            f"{', '.join(described[:-1])} or {described[-1]}")
        raise error(f"The {name!r} parameter of {owner} must be {text}. Got {value!r} instead.")
