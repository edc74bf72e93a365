"""The one way the job stages report scenes that failed: a failing scene is skipped and
recorded (:class:`FailureLog`, written to ``OUT/failures.json``) and the job goes on, so one
unreadable scan never costs the rest of a dataset."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Optional

from logosp.utils.atomic import atomic_write_text
from logosp.utils.fs import as_path

__all__ = ["FailureLog", "file_in_error"]

# A path as our errors start with it ("<path>: what is wrong"), after the exception type.
_PATH = re.compile(r"(?:^|\s)((?:/|\.{1,2}/|[A-Za-z]:\\)[^\s:'\"]+)")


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

    def add(self, scene: str, stage: str, error: str, file: Optional[str] = None) -> None:
        """Record a failure; ``file`` is the record's file when the error names none."""
        error = " ".join(str(error).split())  # one line, whatever the exception held
        rec = {"scene": str(scene), "stage": stage, "file": file_in_error(error) or file,
               "error": error}
        self.records.append(rec)
        if self._log is not None:
            self._log(f"{stage}: skipped scene {scene}: {error}")

    def scenes(self) -> set:
        return {r["scene"] for r in self.records}

    def write(self, path) -> Path:
        """Write the records as a JSON list (atomically); an empty list when none failed."""
        path = as_path(path)
        atomic_write_text(path, json.dumps(self.records, indent=2) + "\n")
        return path
