"""Atomic training checkpoints with everything a resumed run needs to continue identically.

A checkpoint holds the model, optimiser and scheduler states, the phase (``distill`` or
``segment``), round and epoch, the class centroids and pseudo-label version, the torch and
numpy RNG states and a hash of the configuration. It is written to a temporary file and
renamed, so a run killed while saving keeps its previous checkpoint.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import re
from pathlib import Path
from typing import Optional

import torch

from logosp.exceptions import ConfigError, CorruptFileError
from logosp.utils.atomic import atomic_write_bytes
from logosp.utils.fs import as_path, is_uri

__all__ = ["config_hash", "save_checkpoint", "load_checkpoint", "latest_checkpoint"]

_NAME = "checkpoint.pt"


def config_hash(cfg_dict: dict) -> str:
    """A short stable hash of the parts of a config that change what training computes."""
    text = json.dumps(cfg_dict, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_checkpoint(run_dir, state: dict) -> Path:
    """Write ``state`` (tensors and plain Python values) to ``run_dir/checkpoint.pt``
    atomically; a copy per phase/round/epoch is not kept (the latest is enough to resume).
    """
    buf = io.BytesIO()
    torch.save(state, buf)
    path = as_path(run_dir) / _NAME
    atomic_write_bytes(path, buf.getvalue())
    return path


def latest_checkpoint(run_dir) -> Optional[Path]:
    """``run_dir/checkpoint.pt`` when it exists."""
    path = as_path(run_dir) / _NAME
    return path if path.is_file() else None


def load_checkpoint(path, *, expected_hash: Optional[str] = None) -> dict:
    """Read a checkpoint; with ``expected_hash``, refuse one written by another config."""
    path = as_path(path)
    if not path.is_file():
        raise CorruptFileError(f"{path}: checkpoint not found")
    # weights_only: tensors, plain containers and the numpy arrays/scalars a checkpoint holds
    # (centroids, metrics) and nothing else, so a file from elsewhere cannot run code.
    import numpy as np

    # The two callables a pickled array and a pickled scalar name, taken from the public
    # pickle protocol (__reduce__) rather than from numpy's private module that holds them
    # (numpy._core in numpy 2, numpy.core before)
    reconstruct = np.zeros(0).__reduce__()[0]
    scalar = np.float64(0.0).__reduce__()[0]
    safe = [reconstruct, scalar, np.ndarray, np.dtype,
            *{type(np.dtype(t)) for t in ("f2", "f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2",
                                          "u4", "u8", "?")}]
    try:
        with torch.serialization.safe_globals(safe):
            state = torch.load(io.BytesIO(path.read_bytes()) if is_uri(path) else path,
                               map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        glob = re.search(r"GLOBAL ([\w.]+)", str(exc))
        if glob or "weights_only" in str(exc):
            raise CorruptFileError(
                f"{path}: refusing to load checkpoint: it refers to "
                f"{glob.group(1) if glob else 'an object'}, not a tensor, number or numpy array; "
                "a logosp checkpoint never does, and loading it could run code") from None
        raise CorruptFileError(f"{path}: cannot read checkpoint (UnpicklingError: {exc})") from None
    except Exception as exc:  # torch raises many types for a truncated zip
        raise CorruptFileError(f"{path}: cannot read checkpoint ({type(exc).__name__}: {exc})"
                               ) from None
    if not isinstance(state, dict) or "phase" not in state:
        raise CorruptFileError(f"{path}: not a logosp training checkpoint")
    if expected_hash is not None and state.get("config_hash") != expected_hash:
        raise ConfigError(f"{path}: checkpoint was written by another configuration "
                          f"(hash {state.get('config_hash')}, this run {expected_hash}); "
                          "use a new --out folder or the original config")
    return state
