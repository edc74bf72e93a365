"""A nested state's arrays spilled to one local file and read back, without pickle.

A checkpoint kept in Ray's object store is shared memory that the process writing it maps
(its pages count in that worker's resident memory until it exits); kept in a file on the
node's disk it is page cache, which the kernel writes out and lets go of as it needs. So
:func:`spill` moves every numeric array of a state (through dicts, lists, tuples and scipy
sparse matrices) into one uncompressed ``.npz`` file and leaves in its place a
:class:`SpilledArray` naming the file member; what is left is small (numbers, names, the
markers) and goes where the state was going. :func:`unspill` reads the arrays back,
checking each against its marker, and with ``allow_pickle=False``: the file is data only,
and a damaged or missing one is a :class:`~logosp.exceptions.CheckpointLostError` naming
it, never a state made of what was left.
"""

from __future__ import annotations

import os
import uuid
import zipfile
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from logosp.exceptions import CheckpointLostError

__all__ = ["SpilledArray", "SpilledState", "spill", "unspill"]

#: The parts of a compressed sparse matrix, spilled as arrays and put together again.
_SPARSE_PARTS = ("data", "indices", "indptr")


@dataclass(frozen=True)
class SpilledArray:
    """Where :func:`spill` put an array: member ``key`` of the state's file, and what it
    must be when read back."""

    key: str
    shape: tuple
    dtype: str


@dataclass(frozen=True)
class _SpilledSparse:
    format: str  # "csr" or "csc"
    array: bool  # scipy's sparse array class, else its matrix class
    shape: tuple
    parts: tuple  # SpilledArray of data, indices, indptr


@dataclass(frozen=True)
class SpilledState:
    """A state whose arrays are in ``path`` (``nbytes`` of them); ``tree`` is the state
    with :class:`SpilledArray` markers in their places."""

    tree: object
    path: str
    nbytes: int


def _map_leaves(x, leaf):
    """``x`` with ``leaf(v)`` in place of every value inside its dicts, lists and tuples."""
    if isinstance(x, dict):
        return {k: _map_leaves(v, leaf) for k, v in x.items()}
    if type(x) in (list, tuple):  # not their subclasses (named tuples take no iterable)
        return type(x)(_map_leaves(v, leaf) for v in x)
    return leaf(x)


def spill(tree, path: str | os.PathLike) -> SpilledState:
    """Write the numeric arrays of ``tree`` to ``path`` (an ``.npz``, written under a
    temporary name and renamed: a reader never sees half a file).

    Parameters
    ----------
    tree : object
        Dicts, lists and tuples of arrays, scipy CSR/CSC matrices and other values; object
        arrays and other matrices stay in the tree as they are.
    path : str or PathLike
        The file, on a local disk. Its folder is made if needed.

    Returns
    -------
    SpilledState
    """
    arrays: dict[str, np.ndarray] = {}

    def put(a: np.ndarray) -> SpilledArray:
        key = f"a{len(arrays)}"
        arrays[key] = a
        return SpilledArray(key, tuple(int(n) for n in a.shape), a.dtype.str)

    def leaf(x):
        if isinstance(x, np.ndarray) and x.dtype != object:
            return put(x)
        if sp.issparse(x) and x.format in ("csr", "csc"):
            return _SpilledSparse(x.format, isinstance(x, sp.sparray),
                                  tuple(int(n) for n in x.shape),
                                  tuple(put(np.asarray(getattr(x, p))) for p in _SPARSE_PARTS))
        return x

    out = _map_leaves(tree, leaf)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    # no fsync: the file has to outlive the process that wrote it, not its node (a node
    # that goes takes its disk's checkpoints with it, as it would its object store's)
    tmp = f"{path}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return SpilledState(out, path, int(sum(a.nbytes for a in arrays.values())))


def unspill(state):
    """The tree of a :class:`SpilledState` with its arrays read back from its file
    (writable, as :func:`spill` was given them); any other value is returned as it is.

    Raises
    ------
    CheckpointLostError
        The file is missing, is not a readable ``.npz`` (truncated, overwritten), or an
        array in it is not the shape and dtype that was written.
    """
    if not isinstance(state, SpilledState):
        return state
    path = state.path
    if not os.path.exists(path):
        raise CheckpointLostError(
            f"checkpoint '{path}': no such file (its node's disk was lost or it was removed)")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise CheckpointLostError(f"checkpoint '{path}': not a readable .npz file "
                                  f"({exc})") from None

    def get(m: SpilledArray) -> np.ndarray:
        try:
            a = z[m.key]
        except (KeyError, TypeError, OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise CheckpointLostError(f"checkpoint '{path}': array {m.key} unreadable "
                                      f"({type(exc).__name__}: {exc})") from None
        if a.shape != m.shape or a.dtype.str != m.dtype:
            raise CheckpointLostError(
                f"checkpoint '{path}': array {m.key} is {a.dtype.str}{a.shape}, "
                f"{m.dtype}{m.shape} was written")
        return a

    def leaf(x):
        if isinstance(x, SpilledArray):
            return get(x)
        if isinstance(x, _SpilledSparse):
            data, indices, indptr = (get(m) for m in x.parts)
            cls = {("csr", False): sp.csr_matrix, ("csc", False): sp.csc_matrix,
                   ("csr", True): sp.csr_array, ("csc", True): sp.csc_array}[x.format, x.array]
            m = cls((data, indices, indptr), shape=x.shape)
            m.indices, m.indptr = indices, indptr  # as written: scipy narrows index dtypes
            return m
        return x

    try:
        return _map_leaves(state.tree, leaf)
    finally:
        z.close()
