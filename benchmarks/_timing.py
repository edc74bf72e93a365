"""Timing the benchmark scripts share (imported from this folder: the scripts run as
``python benchmarks/<name>.py``, which puts the folder first on ``sys.path``)."""

from __future__ import annotations

import time
from collections.abc import Callable


def best(fn: Callable[[], object], reps: int) -> tuple[float, float]:
    """The best wall and CPU seconds (``time.process_time``: this process, all its threads)
    of ``reps`` calls of ``fn`` after one warm-up call (allocator, lazy tables, kernel maps).

    Returns
    -------
    wall_s, cpu_s : float
        Each the minimum over the ``reps`` calls (taken separately).
    """
    fn()
    wall, cpu = [], []
    for _ in range(reps):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)
