"""The one way pipeline stages report scenes that failed.

The demo stops at the first failing stage (:func:`raise_on_failures`); the dataset jobs
skip a failing scene, record it (:class:`FailureLog`, written to ``OUT/failures.json``) and go
on, so one unreadable scan never costs the rest of a dataset.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Optional

from logosp.exceptions import LogospError
from logosp.utils.atomic import atomic_write_text

__all__ = ["raise_on_failures", "FailureLog", "file_in_error"]

# A path as our errors start with it ("<path>: what is wrong"), after the exception type.
_PATH = re.compile(r"(?:^|\s)((?:/|\.{1,2}/|[A-Za-z]:\\)[^\s:'\"]+)")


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


def file_in_error(error: str) -> Optional[str]:
    """The first file path an error message names, or None.

    Examples
    --------
    >>> file_in_error("CorruptFileError: /data/s/000.bin: empty scan (0 points)")
    '/data/s/000.bin'
    >>> file_in_error("ValueError: bad value") is None
    True
    """
    m = _PATH.search(error or "")
    return m.group(1) if m else None


class FailureLog:
    """Scenes skipped by a job: ``{"scene", "stage", "file", "error"}`` records.

    Parameters
    ----------
    log : callable, optional
        Called with one line per failure as it is recorded.
    """

    def __init__(self, log=None):
        self.records: list = []
        self._log = log

    def __len__(self) -> int:
        return len(self.records)

    def add(self, scene: str, stage: str, error: str) -> None:
        error = " ".join(str(error).split())  # one line, whatever the exception held
        rec = {"scene": str(scene), "stage": stage, "file": file_in_error(error), "error": error}
        self.records.append(rec)
        if self._log is not None:
            self._log(f"{stage}: skipped scene {scene}: {error}")

    def add_results(self, stage: str, results) -> list:
        """Record the failed :class:`~logosp.distributed.scenes.TaskResult` s of ``stage``;
        returns the items that succeeded, in order."""
        ok = []
        for r in results:
            if r.ok:
                ok.append(r.item)
            else:
                self.add(r.item, stage, r.error)
        return ok

    def scenes(self) -> set:
        return {r["scene"] for r in self.records}

    def write(self, path) -> Path:
        """Write the records as a JSON list (atomically); an empty list when none failed."""
        path = Path(path)
        atomic_write_text(path, json.dumps(self.records, indent=2) + "\n")
        return path
