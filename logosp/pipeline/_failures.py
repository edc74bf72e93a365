"""The one way pipeline stages report scenes that failed."""

from __future__ import annotations

from logosp.exceptions import LogospError

__all__ = ["raise_on_failures"]


def raise_on_failures(stage: str, failures) -> None:
    """Raise one :class:`LogospError` naming up to five failed scenes of ``stage``.

    Parameters
    ----------
    stage : str
    failures : iterable of (scene name, one-line error)
    """
    failures = list(failures)
    if failures:
        lines = "; ".join(f"{name}: {err}" for name, err in failures[:5])
        raise LogospError(f"{stage}: {len(failures)} scene(s) failed: {lines}")
