"""A job on a two-node Ray cluster whose nodes do not share a disk: started here, on this
machine, with the worker node in its own mount namespace (``unshare -m``) and a private tmpfs
over the folder that plays the shared disk, so the worker sees an empty folder there and
nothing of the head's files (as a KubeRay pod without the volume would).

The cluster runs on ports of its own with its own ``--temp-dir`` (the CI head and other
tests' clusters are left alone) and is stopped by ending the processes started here. Its
nodes get the loopback S3 server's ``AWS_*`` variables (``s3_server``), as a cluster's pods get
their credentials, so the same job can run on a bucket.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from conftest import missing_infra

pytestmark = pytest.mark.ray

REPO = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).with_name("ray")
ENV = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
#: The worker node's name (``ray start --node-name``), which the job's error must name.
ISOLATED = "logosp-isolated"
#: A tiny demo: two training rooms, one held out, no training.
DEMO = ["--scenes", "2", "--val-scenes", "1", "--points", "2000", "--frames", "2",
        "--image-size", "60x80", "--no-train", "--views", "0", "--train-workers", "0"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _can_hide(folder: Path):
    """The ``unshare`` command line that lets a process mount a private tmpfs over
    ``folder`` here (as root, else in a user namespace), or None."""
    for prefix in (["unshare", "-m"], ["unshare", "-rm"]):
        try:
            ok = subprocess.run([*prefix, "sh", "-c", f"mount -t tmpfs tmpfs {folder}"],
                                capture_output=True, timeout=30).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            return prefix
    return None


def _alive_nodes(address: str) -> list:
    code = ("import json, ray; ray.init(address=%r, logging_level='ERROR'); "
            "print(json.dumps([n['NodeName'] for n in ray.nodes() if n['Alive']]))" % address)
    res = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True,
                         text=True, timeout=120)
    return json.loads(res.stdout.strip().splitlines()[-1]) if res.returncode == 0 else []


def _stop(procs: list) -> None:
    """End the processes started here: ``ray start --block`` ends its node's processes on
    SIGTERM; whatever is left of each one's session (started with its own) is killed."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(p.pid, signal.SIGKILL)  # the session this test started, by its id
        except ProcessLookupError:
            pass


@pytest.fixture(scope="module")
def two_nodes(tmp_path_factory, request):
    """``{"address", "hidden", "visible", "logs", "s3"}``: a head (1 CPU) and the isolated
    worker (1 CPU); ``hidden`` is a folder the worker does not see, ``visible`` one both
    see, ``logs`` each node's Ray log folder, ``s3`` the ``s3_server`` fixture's value (None
    without moto: the tests on a folder need no S3)."""
    s3 = (request.getfixturevalue("s3_server")
          if importlib.util.find_spec("moto") and importlib.util.find_spec("boto3") else None)
    env = {**ENV, **(s3["env"] if s3 else {})}
    if shutil.which("unshare") is None:
        missing_infra("no `unshare` on this machine", "install util-linux")
    base = tmp_path_factory.mktemp("two_node")
    hidden, visible = base / "hidden", base / "visible"
    hidden.mkdir()
    visible.mkdir()
    prefix = _can_hide(hidden)
    if prefix is None:
        missing_infra("cannot mount a tmpfs in a private mount namespace (`unshare -m`)",
                      "run the tests as root or where user namespaces are allowed")
    # Short: Ray's Unix sockets live under it (a path of at most 107 bytes).
    temp = Path(tempfile.mkdtemp(prefix="l2n", dir="/tmp"))
    port = _free_port()
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--disable-usage-stats",
              "--block"]
    logs = [open(base / "head.log", "w"), open(base / "worker.log", "w")]
    procs = [subprocess.Popen(
        [str(RAY), "start", "--head", "--port", str(port), "--temp-dir", str(temp / "head"),
         "--include-dashboard", "false", "--ray-client-server-port", str(_free_port()),
         "--dashboard-agent-listen-port", str(_free_port()), *common],
        env=env, stdout=logs[0], stderr=subprocess.STDOUT, start_new_session=True)]
    try:
        worker = " ".join([str(RAY), "start", "--address", f"127.0.0.1:{port}", "--temp-dir",
                           str(temp / "worker"), "--node-name", ISOLATED,
                           "--dashboard-agent-listen-port", str(_free_port()), *common])
        procs.append(subprocess.Popen(
            [*prefix, "sh", "-c", f"mount -t tmpfs tmpfs {hidden} && exec {worker}"],
            env=env, stdout=logs[1], stderr=subprocess.STDOUT, start_new_session=True))
        address = f"127.0.0.1:{port}"
        deadline = time.monotonic() + 120
        while len(_alive_nodes(address)) < 2:
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                pytest.fail("the two-node cluster did not start: "
                            + (base / "head.log").read_text()[-1500:]
                            + (base / "worker.log").read_text()[-1500:])
            time.sleep(2)
        yield {"address": address, "hidden": hidden, "visible": visible, "s3": s3,
               "logs": {"head": temp / "head" / "session_latest" / "logs",
                        ISOLATED: temp / "worker" / "session_latest" / "logs"}}
    finally:
        _stop(procs)
        for f in logs:
            f.close()
        shutil.rmtree(temp, ignore_errors=True)


def _demo(two_nodes, out, *extra):
    s3 = two_nodes["s3"]["env"] if two_nodes["s3"] else {}
    return subprocess.run([sys.executable, str(REPO / "jobs" / "demo.py"), "--out", str(out),
                           *DEMO, *extra],
                          env={**ENV, **s3, "RAY_ADDRESS": two_nodes["address"]},
                          capture_output=True, text=True, timeout=600)


def _scene_tasks(logs: Path) -> int:
    """Per-scene tasks (``map_scenes``' ``_call``) a node ran, from its worker processes'
    stdout files, where Ray marks each task it starts (``:task_name:<name>``)."""
    return sum(f.read_text().count(":task_name:_call") for f in logs.glob("worker-*.out"))


def test_a_local_out_the_worker_does_not_see_fails_at_once_naming_the_node(two_nodes):
    out = two_nodes["hidden"] / "out"
    res = _demo(two_nodes, out, "--workers", "2")
    assert res.returncode == 2, res.stdout[-2000:] + res.stderr[-3000:]
    errors = res.stderr.strip().splitlines()
    assert len(errors) == 1, res.stderr[-3000:]
    assert errors[0].startswith(f"demo: error: --out {out}: not seen from Ray node {ISOLATED} ")
    assert "pass a path on a file system every node mounts" in errors[0]
    # Before any work: the plan was printed, no stage ran, no store was written.
    assert "output    " in res.stdout and "prepare" not in res.stdout
    assert not (out / "store").exists() and not (out / ".logosp-node-check").exists()


def test_on_a_bucket_the_job_runs_its_scene_tasks_on_both_nodes(two_nodes, s3_server):
    """The same job with ``--out s3://...``: no disk is shared, and the per-scene tasks run on
    both nodes, the isolated one included, against the one store in the bucket."""
    before = {node: _scene_tasks(logs) for node, logs in two_nodes["logs"].items()}
    out = f"s3://{s3_server['bucket']}/two-node/out"
    res = _demo(two_nodes, out, "--workers", "auto")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert f"wrote {out}/metrics.json" in res.stdout
    ran = {node: _scene_tasks(logs) - before[node] for node, logs in two_nodes["logs"].items()}
    assert all(n > 0 for n in ran.values()), ran


def test_paths_every_node_sees_pass_and_auto_sizes_the_tasks_from_the_cluster(two_nodes):
    """A folder both nodes see passes the check on both; ``num_workers="auto"`` on two 1-CPU
    nodes keeps 2 x 2 tasks in flight; a memory request above every node's memory is lowered
    to the largest node's, so the task runs instead of waiting forever as infeasible."""
    out = two_nodes["visible"] / "out"
    out.mkdir()
    (two_nodes["visible"] / "weights.pth").write_bytes(b"x" * 100)
    code = f"""if True:
        import json
        from pathlib import Path
        from logosp.distributed.nodes import check_nodes_see
        from logosp.distributed.scenes import map_scenes, tasks_in_flight
        checked = check_nodes_see(Path({str(out)!r}), {{
            "--root": Path({str(two_nodes["visible"])!r}),
            "--weights": Path({str(two_nodes["visible"] / "weights.pth")!r})}})
        res = map_scenes(abs, [-1, -2, -3], num_workers="auto", memory_per_task=1 << 50)
        print(json.dumps({{"checked": checked, "in_flight": tasks_in_flight(),
                           "values": [r.value for r in res],
                           "in_flight_gpu": tasks_in_flight(num_cpus=1, num_gpus=0.5)}}))
    """
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=300,
                         env={**ENV, "RAY_ADDRESS": two_nodes["address"]})
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    # No GPU in this cluster: GPU tasks fit nowhere, and the queue still asks for some.
    assert got == {"checked": 2, "in_flight": 4, "values": [1, 2, 3], "in_flight_gpu": 2}
    assert not (out / ".logosp-node-check").exists()


def test_offloaded_tasks_declare_the_memory_of_their_largest_scene(ray_local, tmp_path):
    """An evaluation or a view page run as a Ray task asks for what its largest scene needs
    (with the network run on it, or from stored arrays only), as the per-scene tasks do."""
    import numpy as np

    from logosp.data import Scene
    from logosp.data.store import SceneStore
    from logosp.distributed.offload import READ_MEMORY_PER_POINT, call_as_task, split_memory
    from logosp.distributed.predict import TASK_MEMORY_BASE, task_memory

    store = SceneStore(tmp_path / "store")
    rng = np.random.default_rng(0)
    for name, n in (("small", 300), ("large", 5000)):
        store.write(Scene(name, rng.random((n, 3)), rng.integers(0, 255, (n, 3), dtype=np.uint8)))
    want = split_memory(store, ["small", "large"])
    assert want == task_memory(5000) == TASK_MEMORY_BASE + 5000 * (6 << 10)
    assert split_memory(store, ["small"], network=False) == (TASK_MEMORY_BASE
                                                            + 300 * READ_MEMORY_PER_POINT)
    # Defined here, so Ray's workers get it by value (no import of this test module).
    assigned = lambda: __import__("ray").get_runtime_context().get_assigned_resources()  # noqa: E731
    assert call_as_task(assigned, memory=want)["memory"] == want


def test_distributed_grouper_resumes_from_checkpoints_on_each_nodes_own_disk(two_nodes):
    """``DistributedGFTGrouper`` with one worker on each node and its checkpoints in a
    folder each node has its own copy of (``hidden``: the isolated node's private tmpfs
    there): each block's files are on its own node's disk only; the worker of block 1,
    killed in the eigensolver, is replaced on its node (its bundle), reads its files there
    and the fit resumes after the graph stage, to the labels of an undisturbed fit."""
    code = f"""if True:
        import json, os, signal, warnings
        from pathlib import Path
        import numpy as np
        from logosp.distributed import DistributedGFTGrouper
        from logosp.grouping import make_unit_mixture
        X = make_unit_mixture(600, 16, 4, noise=0.3, random_state=2)[0]
        shards = np.array_split(X, 2)
        hidden = Path({str(two_nodes["hidden"])!r})
        kw = dict(n_classes=4, n_groups=6, n_patterns=8, n_neighbors=8, gamma="auto",
                  tol=1e-6, num_workers=2, num_cpus_per_worker=1, checkpoint_dir=str(hidden),
                  keep_workers=False)
        seen = {{}}

        def cb(stage, info):
            if stage == "eigensolver_iteration" and "files" not in seen:
                seen["files"] = sorted(p.name for p in hidden.glob("logosp-checkpoints-*/*"))
                os.kill(info["worker_pids"][1], signal.SIGKILL)

        with warnings.catch_warnings(record=True) as said:
            warnings.simplefilter("always")
            ref = DistributedGFTGrouper(**kw).fit(shards)
            g = DistributedGFTGrouper(callback=cb, **kw).fit(shards)
        print(json.dumps({{"files": seen.get("files"), "resumed": g.resumed_from_,
                           "attempts": g.fit_attempts_, "equal": bool(np.array_equal(
                               ref.labels_, g.labels_)),
                           "warnings": [str(w.message)[:300] for w in said
                                        if issubclass(w.category, RuntimeWarning)],
                           "left": sorted(p.name for p in hidden.glob("logosp-*"))}}))
    """
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=300,
                         env={**ENV, "RAY_ADDRESS": two_nodes["address"]})
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["resumed"] == ["affinity"] and got["attempts"] == 2, got
    assert got["equal"], got
    assert any("resuming after stage 'affinity'" in w for w in got["warnings"]), got
    # the head's disk holds one block's files (placement, kNN, graph), the isolated
    # node's tmpfs the other's: a checkpoint is never written where its worker is not
    blocks = {name.split("-")[0] for name in got["files"]}
    assert len(got["files"]) == 3 and len(blocks) == 1, got
    assert got["left"] == [], got  # the fit's folder removed on the head at its end
