"""File digests: the one streaming SHA-256 that the store's shards, encoder weights and
checkpoints are named and checked by."""

from __future__ import annotations

import hashlib
import os

__all__ = ["file_sha256"]

#: Read size: large files (weights, shards) are hashed without holding them in memory.
_BLOCK = 1 << 22


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of the file at ``path``, read in blocks.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    str
        64 hex digits.
    """
    from logosp.utils.fs import as_path

    h = hashlib.sha256()
    with as_path(path).open("rb") as fh:  # an object-store URI is read from the bucket
        for block in iter(lambda: fh.read(_BLOCK), b""):
            h.update(block)
    return h.hexdigest()
