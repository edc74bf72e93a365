"""Boundary validation for feature matrices fed to the grouper.

Everything the public functions of :mod:`logosp.grouping` accept as ``X`` goes through
:func:`check_features` once; inner functions trust their inputs. Accepted inputs are numpy
arrays (memory-mapped ones included), torch tensors, array-likes, dask arrays and *lazy block
sources*: an iterator of row blocks, or a callable returning one. Lazy sources are read block by
block into one preallocated matrix (dask: shape known ahead, so no second copy is ever made), so
the per-scene Parquet shards of a store can feed the grouper without being concatenated in a
separate step first. The rows come out exactly as an in-memory array of the same values would.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable, Iterator

import numpy as np

from logosp.exceptions import InputError

__all__ = ["check_features", "check_sample_weight", "read_rows"]

_FLOAT_KINDS = ("float16", "float32", "float64")


def _is_torch(x) -> bool:
    mod = type(x).__module__
    return mod.startswith("torch") and hasattr(x, "detach")


def _is_dask(x) -> bool:
    return type(x).__module__.startswith("dask") and hasattr(x, "blocks") and hasattr(x, "chunks")


def _to_numpy_block(block, name: str) -> np.ndarray:
    """One block (any accepted in-memory type) as a numpy array, dtype untouched."""
    if type(block).__module__.startswith("scipy.sparse"):
        raise InputError(
            f"Sparse data was passed for {name}, but dense data is required: use "
            f"{name}.toarray() (superpoint features are dense)")
    if _is_torch(block):
        import torch

        t = block.detach()
        if t.dtype == torch.bfloat16:  # numpy has no bfloat16: widen losslessly
            t = t.float()
        return t.cpu().numpy()
    if _is_dask(block):
        return np.asarray(block.compute())
    if isinstance(block, np.ndarray):
        return block
    try:
        return np.asarray(block)
    except Exception as exc:
        raise InputError(f"{name}: cannot be read as an array ({type(block).__name__}): {exc}") from exc


class _NonNumericInputError(InputError, TypeError):
    """Values that are not numbers (also a TypeError, as numpy's and scikit-learn's)."""


def _numeric_block(arr: np.ndarray, name: str) -> np.ndarray:
    """``arr`` with an object dtype read as float64 (as scikit-learn's ``check_array``)."""
    if arr.dtype != object:
        return arr
    try:
        return arr.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise _NonNumericInputError(
            f"{name}: dtype object holding values that are not numbers ({exc}); pass numbers, "
            "e.g. np.asarray(X, dtype=np.float32)") from exc


def _check_block_dtype(arr: np.ndarray, name: str) -> None:
    if arr.dtype.kind == "c":
        raise InputError(f"{name}: Complex data not supported (dtype {arr.dtype}); pass the "
                         "real part or the magnitudes as float32")
    # Integers and booleans are read as floats, as scikit-learn estimators do.
    if arr.dtype.kind in "biu":
        return
    if arr.dtype.kind != "f" or arr.dtype.name not in _FLOAT_KINDS:
        raise InputError(
            f"{name}: expected a numeric array (float16/32/64, integer or bool), got dtype "
            f"{arr.dtype}; convert it first, e.g. X.astype(np.float32)"
        )


def _check_block_shape(arr: np.ndarray, name: str, n_features: int | None,
                       owner: str = "the first block") -> None:
    if arr.ndim != 2:
        hint = ""
        if arr.ndim == 1:
            hint = ("; Reshape your data: X.reshape(-1, 1) if it holds one feature per "
                    "sample, X.reshape(1, -1) if it is a single sample")
        raise InputError(
            f"{name}: expected a 2-D array of shape (n_samples, n_features), got shape "
            f"{arr.shape}{hint}"
        )
    if arr.shape[1] == 0:
        raise InputError(f"{name}: 0 feature(s) (shape={arr.shape}) while a minimum of 1 is "
                         "required.")
    if n_features is not None and arr.shape[1] != n_features:
        raise InputError(
            f"{name} has {arr.shape[1]} features, but {owner} is expecting {n_features} "
            "features as input"
        )


def _normalise_into(out: np.ndarray, block: np.ndarray, start: int, name: str,
                    normalize: bool, row0: int | None = None) -> None:
    """Check a block's values and write it (L2-normalised when asked) into ``out[start:]``.

    ``row0`` is the block's first row number in the whole input (for messages; default
    ``start``).
    """
    stop = start + block.shape[0]
    row0 = start if row0 is None else row0
    # Work in at least float32 (float16 sums overflow) and at most out's precision.
    work = block.astype(np.promote_types(block.dtype, np.float32), copy=False)
    finite = np.isfinite(work).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0]) + row0
        raise InputError(
            f"{name}: contains NaN or infinity (first in row {bad}); remove or impute those rows "
            "before grouping"
        )
    if normalize:
        norms = np.sqrt(np.einsum("ij,ij->i", work, work, dtype=np.float64))
        zero = norms == 0
        if zero.any():
            rows = np.flatnonzero(zero) + row0
            raise InputError(
                f"{name}: {rows.size} row(s) have zero norm (first: row {int(rows[0])}) and "
                "cannot be L2-normalised; drop them (e.g. superpoints without features) first"
            )
        out[start:stop] = work / norms[:, None].astype(work.dtype if work.dtype == np.float64
                                                       else np.float32)
    else:
        out[start:stop] = work


def _iter_blocks(X, name: str) -> tuple[Iterable, int | None, int | None]:
    """(iterable of blocks, n_rows or None, n_features or None) for a lazy source."""
    if _is_dask(X):
        if X.ndim != 2:
            raise InputError(f"{name}: expected a 2-D dask array, got {X.ndim}-D with shape {X.shape}")
        if len(X.chunks[1]) != 1:
            X = X.rechunk({1: -1})  # one block per row range: blocks stay whole rows
        n_rows = int(X.shape[0]) if not np.isnan(X.shape[0]) else None
        return (X.blocks[i] for i in range(X.numblocks[0])), n_rows, int(X.shape[1])
    if callable(X) and not isinstance(X, np.ndarray) and not _is_torch(X):
        source = X()
        if not isinstance(source, Iterable):
            raise InputError(
                f"{name}: a callable must return an iterable of 2-D row blocks, got "
                f"{type(source).__name__}"
            )
        return source, None, None
    return X, None, None


def _is_lazy(X) -> bool:
    if isinstance(X, np.ndarray) or _is_torch(X):
        return False
    if _is_dask(X):
        return True
    if callable(X):
        return True
    return isinstance(X, Iterator)


def _already_valid(arr: np.ndarray, dtype: np.dtype, normalize: bool) -> bool:
    """Finite, C-contiguous, of ``dtype`` and (when normalising) unit rows to 1e-6."""
    if arr.dtype != dtype or not arr.flags.c_contiguous or arr.ndim != 2 or arr.shape[0] == 0:
        return False
    step = max(1, (1 << 22) // max(1, arr.shape[1]))
    tol = 1e-6 if dtype == np.float32 else 1e-12
    for s in range(0, arr.shape[0], step):
        b = arr[s:s + step]
        if not np.isfinite(b).all():
            return False
        if normalize:
            n2 = np.einsum("ij,ij->i", b, b, dtype=np.float64)
            if np.abs(n2 - 1.0).max() > 2 * tol:
                return False
    return True


def check_features(X, *, name: str = "X", dtype=np.float32, normalize: bool = True,
                   min_samples: int = 1, n_features: int | None = None,
                   owner: str = "the estimator") -> np.ndarray:
    """Validate a feature matrix and return it as a C-contiguous ndarray.

    Parameters
    ----------
    X : array-like, torch.Tensor, dask array, iterator or callable
        Of shape (n_samples, n_features), dtype float16, float32 or float64 (integers, bools
        and object arrays of numbers are read as floats). An iterator (or a callable returning
        an iterable) yields 2-D row blocks that are stacked in order.
    name : str, default="X"
        Name used in error messages.
    dtype : {np.float32, np.float64}, default=np.float32
        Output dtype.
    normalize : bool, default=True
        L2-normalise every row (rows of zero norm are an error).
    min_samples : int, default=1
        Fewer rows than this is an error.
    n_features : int, optional
        Required number of columns (e.g. ``n_features_in_`` of a fitted estimator).
    owner : str, default="the estimator"
        Who requires ``n_features`` (named in the message).

    Returns
    -------
    X : ndarray of shape (n_samples, n_features), dtype ``dtype``
        The input itself (not a copy) when it is already a C-contiguous array of ``dtype``
        with finite, unit rows; callers must not write into it.

    Raises
    ------
    InputError
        Non-numeric dtype (object arrays of non-numbers: also a TypeError), not 2-D, NaN/inf, zero rows, too few rows, wrong column count.
    """
    dtype = np.dtype(dtype)
    if _is_lazy(X):
        blocks, n_rows, n_cols = _iter_blocks(X, name)
        if n_rows is not None and n_cols is not None:
            out = np.empty((n_rows, n_cols), dtype=dtype)
            start = 0
            for block in blocks:
                arr = _numeric_block(_to_numpy_block(block, name), name)
                _check_block_dtype(arr, name)
                _check_block_shape(arr, name, n_cols)
                _normalise_into(out, arr, start, name, normalize)
                start += arr.shape[0]
            if start != n_rows:
                raise InputError(f"{name}: blocks held {start} rows, the array declared {n_rows}")
        else:
            parts: list[np.ndarray] = []
            start = 0
            for block in blocks:
                arr = _numeric_block(_to_numpy_block(block, name), name)
                _check_block_dtype(arr, name)
                _check_block_shape(arr, name, n_cols)
                n_cols = arr.shape[1]
                part = np.empty(arr.shape, dtype=dtype)
                _normalise_into(part, arr, 0, name, normalize, row0=start)
                parts.append(part)
                start += arr.shape[0]
            if not parts:
                raise InputError(f"{name}: the block source yielded no blocks")
            out = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=0)
            del parts
    else:
        arr = _numeric_block(_to_numpy_block(X, name), name)
        _check_block_dtype(arr, name)
        _check_block_shape(arr, name, n_features, owner)
        if _already_valid(arr, dtype, normalize):
            # Already unit rows of the right dtype: no copy (saves S x d bytes at scale).
            if arr.shape[0] < min_samples:
                raise InputError(
                    f"{name}: has {arr.shape[0]} sample(s), at least {min_samples} are needed")
            return arr
        out = np.empty(arr.shape, dtype=dtype)
        # Memory-mapped inputs are read in row slabs so that the float16 -> float32 work copy
        # of a huge file never exists at once.
        step = max(1, (1 << 24) // max(1, arr.shape[1]))
        for start in range(0, arr.shape[0], step):
            _normalise_into(out, arr[start:start + step], start, name, normalize)
    _check_block_shape(out, name, n_features, owner)
    if out.shape[0] < min_samples:
        raise InputError(
            f"{name}: has {out.shape[0]} sample(s), at least {min_samples} are needed"
        )
    return np.ascontiguousarray(out)


def read_rows(X, *, name: str = "X", dtype=np.float32) -> np.ndarray:
    """:func:`check_features` without normalisation (values checked, dtype converted)."""
    return check_features(X, name=name, dtype=dtype, normalize=False)


def check_sample_weight(sample_weight, n_samples: int, *, name: str = "sample_weight"):
    """Validate per-sample weights (e.g. superpoint sizes).

    Returns
    -------
    weight : ndarray of shape (n_samples,), dtype float64, or None
        ``None`` when ``sample_weight`` is ``None``.
    """
    if sample_weight is None:
        return None
    if isinstance(sample_weight, numbers.Number):
        w = np.full(n_samples, float(sample_weight))
    else:
        w = _to_numpy_block(sample_weight, name)
        if w.dtype.kind not in "fiu":
            raise InputError(f"{name}: expected numbers, got dtype {w.dtype}")
        w = np.asarray(w, dtype=np.float64).reshape(-1) if w.ndim <= 1 else w
        if w.ndim != 1:
            raise InputError(f"{name}: expected shape ({n_samples},), got {np.shape(sample_weight)}")
    if w.shape[0] != n_samples:
        raise InputError(f"{name}: has {w.shape[0]} entries, X has {n_samples} rows")
    if not np.isfinite(w).all() or (w < 0).any():
        raise InputError(f"{name}: must be finite and non-negative")
    if not (w > 0).any():
        raise InputError(f"{name}: all weights are zero")
    return w

