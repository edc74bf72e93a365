"""Refuse an allocation that cannot fit, before making it: a clear error, not an OOM kill.

A process that asks for more memory than the machine has is killed by the kernel's OOM
killer (SIGKILL: no traceback, no message, a Ray worker simply "died"). The large
allocations of logosp (the dense S x S graph of the grouper, the S x d feature tables, the
per-point training targets) are known in size before they are made, so they are checked
here against the memory available and refused with a :class:`~logosp.exceptions.MemoryLimitError`
that says which setting to change.

The available memory is the smallest of: ``MemAvailable`` of ``/proc/meminfo``, the
cgroup's limit less its usage (containers, Ray workers under a memory limit), and the
``LOGOSP_MEMORY_LIMIT`` environment variable (bytes, or with a ``K``/``M``/``G``/``T``
suffix) for users who want to cap logosp below what the machine has.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from logosp.exceptions import MemoryLimitError

__all__ = ["available_memory", "check_memory", "format_bytes"]

_SUFFIX = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def _parse_bytes(text: str) -> Optional[int]:
    text = text.strip().upper().removesuffix("B").removesuffix("I")
    if not text or text == "MAX":
        return None
    mult = _SUFFIX.get(text[-1], 1)
    number = text[:-1] if text[-1] in _SUFFIX else text
    return int(float(number) * mult)


def _read(path: str) -> Optional[str]:
    try:
        return Path(path).read_text()
    except OSError:
        return None


def available_memory() -> Optional[int]:
    """Bytes this process can still allocate, or None when nothing says.

    Returns
    -------
    int or None
        The smallest of ``MemAvailable``, the cgroup's limit minus its usage and
        ``$LOGOSP_MEMORY_LIMIT``.
    """
    found = []
    meminfo = _read("/proc/meminfo")
    if meminfo:
        for line in meminfo.splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        limit, usage = _read(limit_file), _read(usage_file)
        if limit is not None and usage is not None:
            lim = _parse_bytes(limit)
            # cgroup v1 reports "no limit" as a huge number.
            if lim is not None and lim < 1 << 60:
                found.append(max(lim - int(usage.strip()), 0))
            break
    env = os.environ.get("LOGOSP_MEMORY_LIMIT")
    if env:
        try:
            cap = _parse_bytes(env)
        except ValueError:
            raise MemoryLimitError(f"LOGOSP_MEMORY_LIMIT={env!r}: expected bytes, optionally "
                                   "with a K/M/G/T suffix (e.g. 8G)") from None
        if cap is not None:
            found.append(cap)
    return min(found) if found else None


def format_bytes(n: float) -> str:
    """``n`` bytes as a short human string (``'7.5 GiB'``)."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def check_memory(nbytes: float, *, what: str, fix: str, fraction: float = 0.9) -> None:
    """Raise before allocating ``nbytes`` when they exceed ``fraction`` of what is available.

    Parameters
    ----------
    nbytes : float
        The size about to be allocated (the peak of the step, not one array, when the step
        holds several at once).
    what : str
        What needs it, with its shape, e.g. ``"the dense 60000 x 60000 float64 graph"``.
    fix : str
        The setting to change, e.g. ``"lower max_graph_size or use affinity='knn'"``.
    fraction : float, default=0.9
        Share of the available memory one step may take.

    Raises
    ------
    MemoryLimitError
        The allocation does not fit (the message names the need, what is available and
        ``fix``).
    """
    avail = available_memory()
    if avail is not None and nbytes > fraction * avail:
        raise MemoryLimitError(
            f"{what} needs {format_bytes(nbytes)}, but only {format_bytes(avail)} of memory is "
            f"available; {fix}")
