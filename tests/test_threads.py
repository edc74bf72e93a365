"""The torch thread policy (logosp.utils.threads): the CPUs a process is given, the passive
OpenMP wait that lets logosp use them, and LOGOSP_TORCH_THREADS."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from logosp.utils.threads import available_cpus


def _policy(env: dict, code: str = "") -> dict:
    """What a fresh process gets: OMP_WAIT_POLICY after ``import logosp`` and the threads
    that limit_torch_threads() sets."""
    base = {k: v for k, v in os.environ.items()
            if k not in ("OMP_WAIT_POLICY", "LOGOSP_TORCH_THREADS", "OMP_NUM_THREADS")}
    script = (code + "import os, json, logosp\n"
              "from logosp.utils.threads import limit_torch_threads, available_cpus\n"
              "n = limit_torch_threads()\n"
              "print(json.dumps({'policy': os.environ.get('OMP_WAIT_POLICY'), 'threads': n,"
              " 'cpus': available_cpus(), 'thp': os.environ.get('THP_MEM_ALLOC_ENABLE')}))")
    res = subprocess.run([sys.executable, "-c", script], env={**base, **env}, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_available_cpus_follows_affinity_and_omp_num_threads(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert 1 <= available_cpus() <= len(os.sched_getaffinity(0))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4, 5})
    monkeypatch.setattr("logosp.utils.threads._cgroup_cpus", lambda: 2.5)  # cpu.max 250000 100000
    assert available_cpus() == 3
    monkeypatch.setattr("logosp.utils.threads._cgroup_cpus", lambda: None)
    assert available_cpus() == 6
    monkeypatch.setenv("OMP_NUM_THREADS", "2")  # Ray's num_cpus for a task or Ray Train worker
    assert available_cpus() == 2


def test_import_sets_the_passive_wait_and_all_cpus_are_used():
    got = _policy({})
    assert got["policy"] == "PASSIVE" and got["thp"] == "1"
    assert got["threads"] == got["cpus"] == len(os.sched_getaffinity(0))


def test_torch_loaded_first_keeps_one_thread():
    # libgomp read its (spinning) policy already: the one-thread rule stays.
    got = _policy({}, code="import torch\n")
    assert got["policy"] is None and got["threads"] == 1


def test_logosp_torch_threads_overrides(monkeypatch):
    assert _policy({"LOGOSP_TORCH_THREADS": "1"})["threads"] == 1
    got = _policy({"LOGOSP_TORCH_THREADS": "0", "OMP_WAIT_POLICY": "ACTIVE"})
    assert got["policy"] == "ACTIVE" and got["threads"] == got["cpus"]
    from logosp.utils.threads import limit_torch_threads

    monkeypatch.setenv("LOGOSP_TORCH_THREADS", "two")
    with pytest.raises(ValueError, match="LOGOSP_TORCH_THREADS: expected an integer, got 'two'"):
        limit_torch_threads()
    monkeypatch.setenv("LOGOSP_TORCH_THREADS", "-1")
    with pytest.raises(ValueError, match="expected 0 .* or a positive count, got -1"):
        limit_torch_threads()


def test_tests_run_on_one_thread():
    import torch

    assert torch.get_num_threads() == 1  # conftest's fixture
