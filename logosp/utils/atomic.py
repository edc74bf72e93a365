"""Atomic file writes: write a temporary sibling, fsync, then ``os.replace``.

A process killed mid-write leaves at most a ``*.tmp`` file behind, never a truncated
file under the final name, so a rerun can trust every file it finds. On an object store
(``s3://``, ``gs://``; :mod:`logosp.utils.fs`) the file is made in a local temporary folder
and uploaded whole by one request, which is atomic there.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path
from typing import Iterator

from logosp.exceptions import LogospError, WriteError

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it to ``path``.

    Parameters
    ----------
    path : str or PathLike
        Final destination. Its parent directory is created if needed.

    Yields
    ------
    tmp : Path
        Where the caller writes. On an exception the temporary file is removed and
        ``path`` is left untouched.

    Raises
    ------
    WriteError
        An ``OSError`` while writing or renaming (e.g. ``ENOSPC``, disk full); ``path`` keeps
        its previous content.
    """
    from logosp.utils import fs  # fs writes local files through this module

    if fs.is_uri(path):
        with _uploaded(fs.as_path(path)) as tmp:
            yield tmp
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Unique suffix: two writers of the same file (e.g. a retried Ray task) never share
    # a temporary file; the last rename wins and both produced the same bytes.
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        yield tmp
        if tmp.exists():
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if isinstance(exc, LogospError):
            raise
        # Disk full, read-only or vanished folder: the final name was never touched.
        kept = "the previous version is unchanged" if path.exists() else "nothing was written"
        raise WriteError(f"{path}: write failed ({exc.strerror or exc}); {kept}") from exc
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def _uploaded(dest) -> Iterator[Path]:
    """A local temporary file, uploaded to the object ``dest`` (a ``RemotePath``) in one
    request when the block succeeds; nothing is uploaded when it raises."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="logosp-upload-") as d:
        tmp = Path(d) / dest.name
        yield tmp
        dest.write_bytes(tmp.read_bytes())


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    from logosp.utils import fs

    if fs.is_uri(path):
        fs.as_path(path).write_bytes(data)
        return
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))
