"""Seeding helpers: one generator made at the entry point and passed down."""

from __future__ import annotations

import hashlib
import numbers

import numpy as np

__all__ = ["check_random_state", "derive_seed", "int_seed"]


def check_random_state(seed: None | int | np.random.Generator) -> np.random.Generator:
    """Turn ``seed`` into a :class:`numpy.random.Generator`.

    Parameters
    ----------
    seed : None, int or Generator
        ``None`` gives a fresh, unseeded generator; an int seeds a new PCG64 generator; a
        generator is returned as is.
    """
    if seed is None:
        return np.random.default_rng()
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, numbers.Integral):
        return np.random.default_rng(int(seed))
    raise ValueError(f"random_state: expected None, an int or a numpy Generator, got {seed!r}")


def int_seed(random_state) -> int:
    """One int seed from ``random_state``: an int is kept as is; None or a generator draws
    one in ``[0, 2**31 - 1)`` (for backends that take an int, e.g. scikit-learn)."""
    if isinstance(random_state, numbers.Integral) and not isinstance(random_state, bool):
        return int(random_state)
    return int(check_random_state(random_state).integers(2**31 - 1))


def derive_seed(seed: int, *keys: object) -> int:
    """A 32-bit seed derived from ``seed`` and any keys (e.g. a scene name).

    Stable across processes and Python versions (unlike ``hash``), so a scene gets the same
    random stream whichever worker processes it.
    """
    h = hashlib.sha256(repr((int(seed),) + tuple(str(k) for k in keys)).encode("utf-8"))
    return int.from_bytes(h.digest()[:4], "little")
