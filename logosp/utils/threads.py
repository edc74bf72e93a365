"""CPU thread and memory policy for torch.

Measured on the 2-core machines this project runs on: with any other process busy, torch's
default OpenMP threads made a training step 8-100x slower than one thread, because libgomp's
threads *spin* while they wait for each other (a demo-width segmentation step beside busy
processes: 42 s wall and 10.5 CPU-s on 2 threads, 5.4 s on one). With a passive wait policy
(``OMP_WAIT_POLICY=PASSIVE``: waiting threads sleep) the same step took 4.6 s and 1.05 CPU-s on
2 threads: no collapse (``benchmarks/train_step.py --threads``). libgomp reads the policy once,
when torch loads, so ``import logosp`` sets it (unless the environment does) when torch is not
imported yet, and :func:`limit_torch_threads` then uses every CPU the process is given
(:func:`available_cpus`); if torch was loaded first without the passive policy it keeps the
one-thread rule. ``LOGOSP_TORCH_THREADS`` overrides either.

Ray's worker processes do not inherit the driver's environment, and a Ray Train worker
imports torch (for its process group) before it runs any logosp code, so the Ray glue starts
its tasks and Train workers with :func:`worker_env`: the passive wait and ``OMP_NUM_THREADS``
= the worker's ``num_cpus`` set before the process starts (which :func:`available_cpus`
honours and torch sizes its pool from).

:func:`limit_torch_threads` also turns on torch's transparent-huge-page allocations
(``THP_MEM_ALLOC_ENABLE``): a training step allocates many fresh buffers of tens of MB (the
384-d targets and head outputs of a scene, the gathered pairs of a convolution) and on these
machines first-touch page faults cost more than the arithmetic (a 92 MB zero fill and add:
220-270 ms with 4 KiB pages, 23-28 ms with huge pages).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

__all__ = ["available_cpus", "limit_torch_threads", "passive_wait", "worker_env"]


def _cgroup_cpus() -> float | None:
    """The cgroup's CPU quota in CPUs (v2 ``cpu.max``, v1 ``cpu.cfs_quota_us``), or None."""
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read_text())
        period = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read_text())
        return None if quota <= 0 else quota / period
    except (OSError, ValueError):
        return None


def available_cpus() -> int:
    """The CPUs this process may use: its affinity mask, capped by the cgroup's quota
    (rounded up) and by ``OMP_NUM_THREADS`` where set (Ray sets it to a task's or a Ray Train
    worker's ``num_cpus``)."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = _cgroup_cpus()
    if quota is not None:
        n = min(n, max(1, math.ceil(quota)))
    omp = os.environ.get("OMP_NUM_THREADS", "")
    if omp.isdigit() and int(omp) > 0:
        n = min(n, int(omp))
    return max(1, n)


def passive_wait() -> bool:
    """Whether torch's OpenMP threads wait passively (``OMP_WAIT_POLICY=PASSIVE`` in the
    environment, which ``import logosp`` sets before torch loads)."""
    return os.environ.get("OMP_WAIT_POLICY", "").strip().upper() == "PASSIVE"


def limit_torch_threads(default: int | None = None) -> int:
    """Set torch's intra-op threads; returns the number set.

    ``$LOGOSP_TORCH_THREADS`` when set (``0``: :func:`available_cpus`), else ``default``, else
    :func:`available_cpus` under the passive wait policy (:func:`passive_wait`) and 1 without
    it (spinning threads collapse beside other busy processes).

    Also enables torch's huge-page allocations (``THP_MEM_ALLOC_ENABLE=1`` unless the
    environment sets it); torch reads it at its first allocation of 2 MB or more, so call
    this before building tensors.
    """
    os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
    import torch

    raw = os.environ.get("LOGOSP_TORCH_THREADS")
    if raw is None:
        n = default if default is not None else (0 if passive_wait() else 1)
    else:
        try:
            n = int(raw)
        except ValueError:
            raise ValueError(f"LOGOSP_TORCH_THREADS: expected an integer, got {raw!r}") from None
    if n < 0:
        raise ValueError(f"LOGOSP_TORCH_THREADS: expected 0 (all available CPUs) or a positive count, got {n}")
    torch.set_num_threads(n if n > 0 else available_cpus())
    return torch.get_num_threads()


def worker_env(num_cpus: float) -> dict:
    """Environment variables for a Ray task, actor or Ray Train worker of ``num_cpus`` CPUs
    (its ``runtime_env`` ``env_vars``), so that torch in it waits passively and runs as many
    threads as the CPUs it reserved.

    Parameters
    ----------
    num_cpus : float
        The CPUs the task reserves; its threads are ``floor(num_cpus)``, at least 1 (Ray's
        own rule for ``OMP_NUM_THREADS``).

    Returns
    -------
    dict of str to str
        ``OMP_WAIT_POLICY`` (this process's value, else ``PASSIVE``), ``OMP_NUM_THREADS``,
        ``THP_MEM_ALLOC_ENABLE`` (this process's, else ``1``), and ``LOGOSP_TORCH_THREADS``
        where this process sets it (it still wins in the worker).
    """
    env = {"OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY") or "PASSIVE",
           "OMP_NUM_THREADS": str(max(1, math.floor(num_cpus))),
           "THP_MEM_ALLOC_ENABLE": os.environ.get("THP_MEM_ALLOC_ENABLE") or "1"}
    if os.environ.get("LOGOSP_TORCH_THREADS") is not None:
        env["LOGOSP_TORCH_THREADS"] = os.environ["LOGOSP_TORCH_THREADS"]
    return env
