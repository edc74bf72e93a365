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


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to tell 1 thread "
                    "from all of them")
def test_demo_runs_one_thread_and_dataset_jobs_all_cpus(tmp_path):
    # the demo's registry entry asks for one thread (its documented metrics on any machine);
    # LOGOSP_TORCH_THREADS still wins; metrics.json records what ran
    from conftest import REPO, TINY_DEMO

    base = {k: v for k, v in os.environ.items()
            if k not in ("OMP_WAIT_POLICY", "LOGOSP_TORCH_THREADS", "OMP_NUM_THREADS",
                         "RAY_ADDRESS")}
    base.update(PYTHONPATH=str(REPO), LOGOSP_NO_PROGRESS="1")
    for env, want in (({}, 1), ({"LOGOSP_TORCH_THREADS": "2"}, 2)):
        out = tmp_path / f"demo{want}"
        res = subprocess.run([sys.executable, str(REPO / "jobs" / "demo.py"), "--out", str(out),
                              *TINY_DEMO, "--no-train"], env={**base, **env},
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-3000:]
        assert f"torch: {want} thread(s) in this process" in res.stdout + res.stderr
        assert json.loads((out / "metrics.json").read_text())["torch_threads"] == want
    from logosp.data.registry import dataset_names, get_dataset

    assert [n for n in dataset_names() if get_dataset(n).torch_threads is not None] == ["demo"]


def test_tests_run_on_one_thread():
    import torch

    assert torch.get_num_threads() == 1  # conftest's fixture


def test_worker_env_carries_the_policy_and_the_cpus(monkeypatch):
    from logosp.utils.threads import worker_env

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.delenv("LOGOSP_TORCH_THREADS", raising=False)
    assert worker_env(2.5) == {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "2",
                               "THP_MEM_ALLOC_ENABLE": os.environ.get("THP_MEM_ALLOC_ENABLE") or "1"}
    assert worker_env(0.5)["OMP_NUM_THREADS"] == "1"
    monkeypatch.setenv("LOGOSP_TORCH_THREADS", "3")
    assert worker_env(1)["LOGOSP_TORCH_THREADS"] == "3"



# A user's driver: its own ray.init (no logosp worker setup hook), probes defined in
# __main__ (they travel by value). A Ray Train worker imports torch before it runs any of
# them, so only the workers' runtime_env can give its OpenMP the passive wait.
_DRIVER = """
import json, os, sys
import ray

def seen(_item=None):
    import torch
    return {"policy": os.environ.get("OMP_WAIT_POLICY"), "omp": os.environ.get("OMP_NUM_THREADS"),
            "threads": torch.get_num_threads()}

def probe_loop(config):
    from logosp.utils.threads import limit_torch_threads
    limit_torch_threads()
    with open(config["out"], "w") as f:
        json.dump(seen(), f)

ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False)
from logosp.distributed import map_scenes
from logosp.distributed.train import _trainer

out = os.path.join(sys.argv[1], "seen.json")
_trainer(probe_loop, {"out": out}, "threads-probe", sys.argv[1], num_workers=1, use_gpu=False,
         cpus_per_worker=1).fit()
task = map_scenes(seen, ["a"], num_cpus_per_task=1)[0]
assert task.ok, task.details
print(json.dumps({"train": json.load(open(out)), "task": task.value}))
"""


def test_ray_train_workers_and_tasks_wait_passively_on_their_cpus(ray_local, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "LOGOSP_TORCH_THREADS")}
    env.setdefault("RAY_ADDRESS", ray_local.get_runtime_context().gcs_address)
    res = subprocess.run([sys.executable, "-c", _DRIVER, str(tmp_path)], env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    want = {"policy": "PASSIVE", "omp": "1", "threads": 1}
    assert got == {"train": want, "task": want}
