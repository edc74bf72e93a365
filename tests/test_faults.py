"""Faults survived, nothing lost: killed Ray workers are retried, two writers of one store
take turns, a failed write keeps the previous state, a killed driver resumes.

The processes killed here are always descendants of a driver this test started (found
through ``/proc``), never anything else on the machine.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import kill_group, own_process_group, tiny_demo_cmd, wait_progress

from logosp.data.readers import get_reader
from logosp.data.store import SceneStore
from logosp.distributed.prepare import prepare_dataset
from logosp.exceptions import WriteError
from logosp.testing.layouts import scannet_sample_to_raw
from logosp.utils.progress import read_progress

REPO = Path(__file__).resolve().parents[1]
SCENES = [f"scene{i:04d}_00" for i in range(3)]


def _env(tmp_path) -> dict:
    """A driver that starts its own local Ray (never a shared cluster) with this checkout, on
    one torch thread (as conftest's tiny demo runs that the kill tests resume to)."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(PYTHONPATH=str(REPO), LOGOSP_NO_PROGRESS="1", LOGOSP_TORCH_THREADS="1",
               RAY_TMPDIR=os.environ.get("RAY_TMPDIR", "/tmp/ray-logosp-tests"))
    return env


def _descendants(pid: int) -> list:
    """(pid, cmdline) of every live descendant of ``pid``, from /proc."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = [], {pid}
    while frontier:
        kids = {p for p, pp in parent.items() if pp in frontier}
        for k in kids:
            try:
                cmd = (Path("/proc") / str(k) / "cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                continue
            out.append((k, cmd.decode(errors="replace").strip()))
        frontier = kids
    return out


def _kill_first(driver: subprocess.Popen, prefix: str, timeout: float = 300) -> int:
    """SIGKILL the first descendant of ``driver`` whose process title starts with ``prefix``
    (Ray titles a worker ``ray::<task>`` while it runs one); return its pid."""
    deadline = time.time() + timeout
    while time.time() < deadline and driver.poll() is None:
        for pid, cmd in _descendants(driver.pid):
            if cmd.startswith(prefix):
                os.kill(pid, signal.SIGKILL)
                return pid
        time.sleep(0.1)
    raise AssertionError(f"no {prefix!r} process appeared under the driver "
                         f"(driver exit {driver.poll()})")


def _store_bytes(store: Path) -> dict:
    """Every file of the store's scenes (lock files are empty and equal)."""
    return {str(p.relative_to(store)): p.read_bytes()
            for p in sorted((store / "scenes").rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def raw_root(shared_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("faults_raw")
    s = shared_data / "scannet"
    scannet_sample_to_raw(s / "scene0000_00", s / "scannetv2-labels.combined.tsv", root, SCENES)
    return root


@pytest.fixture(scope="module")
def reference(raw_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("faults_ref") / "store"
    prepare_dataset(get_reader("scannet", raw_root, "raw"), out, use_ray=False)
    return out


def _prepare_cmd(raw_root, out, *extra):
    return [sys.executable, "-m", "logosp", "prepare", "scannet", "--root", str(raw_root),
            "--out", str(out), *extra]


# ---------------------------------------------------------------- two writers, one store
def test_two_prepare_processes_on_one_store(raw_root, reference, tmp_path):
    """Both rewrite every scene at once (--overwrite): the per-scene lock makes them take
    turns, so the store ends complete and equal byte for byte to a single run."""
    out = tmp_path / "store"
    cmd = _prepare_cmd(raw_root, out, "--no-ray", "--overwrite")
    procs = [subprocess.Popen(cmd, env=_env(tmp_path), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=600) for p in procs]
    for p, (so, se) in zip(procs, results):
        assert p.returncode == 0, se[-2000:]
    assert SceneStore(out).names() == SCENES
    assert _store_bytes(out) == _store_bytes(reference)
    assert not [p for p in (out / "scenes").iterdir() if p.name.endswith(".tmp")]


def test_interleaved_writers_in_threads_never_expose_a_mix(tmp_path):
    """Many writers of one scene with different contents: every read sees one whole version.

    The writers keep replacing the scene until the reader has seen it change under it, so
    every read counted here ran while a write was in progress somewhere.
    """
    import threading

    from logosp.data import Scene
    from logosp.exceptions import CorruptFileError

    store = SceneStore(tmp_path / "s")
    # A different point count per version: a marker of one version read with the points of
    # another fails the row-count check instead of passing as a whole scene. (The points
    # shard only: a write landing between the points and the frames reads is the next test.)
    sizes = [2000 + 10 * v for v in range(4)]
    versions = [Scene("s0", np.full((n, 3), v, np.float32), np.full((n, 3), v, np.uint8),
                      labels=np.full(n, v, np.int64)) for v, n in enumerate(sizes)]
    errors, writes = [], [0] * 4
    stop = threading.Event()
    deadline = time.monotonic() + 120

    def writer(v):
        try:
            while not stop.is_set() and time.monotonic() < deadline:
                store.write(versions[v])
                writes[v] += 1
        except Exception as exc:  # noqa: BLE001 - collected and asserted empty below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(v,)) for v in range(4)]
    for t in threads:
        t.start()
    seen, reads, raced = set(), 0, []
    try:
        while time.monotonic() < deadline and not (reads >= 30 and len(seen) >= 2):
            if errors:
                break
            if not store.has("s0"):
                continue
            try:
                s = store.load("s0", frames=False)
            except (CorruptFileError, FileNotFoundError) as exc:
                # A writer swapped the folder between two of this read's file opens (the
                # marker of one version and a shard of another, a shard gone, or Arrow
                # reopening the path between footer and pages: ~2 % of reads here). Only
                # these two types may end a read; any other exception fails the test.
                raced.append(exc)
                continue
            v = int(s.xyz[0, 0])
            assert s.n_points == sizes[v], (v, s.n_points)
            assert (s.xyz == v).all() and (s.rgb == v).all() and (s.labels == v).all()
            seen.add(v)
            reads += 1
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert not errors, errors
    # Reads happened while the scene was being replaced: at least two versions were seen.
    assert reads >= 30 and len(seen) >= 2, (reads, seen, writes)
    # The store's own error names the file it could not read; a bare FileNotFoundError comes
    # from a marker or shard unlinked between its check and its read.
    for exc in raced:
        assert isinstance(exc, FileNotFoundError) or str(store.path) in str(exc), repr(exc)
    assert store.names() == ["s0"] and int(store.load("s0").xyz[0, 0]) in range(4)


def test_write_between_the_shard_reads_never_exposes_a_mix(tmp_path, monkeypatch):
    """A write that lands while ``load`` is between its read of the points shard and its
    read of the frames shard: ``load`` must return one whole version or raise
    CorruptFileError.

    The threaded test above meets this moment by chance (its interleaving once returned 2020
    points of one version with the 4 frames of the next); here it is made to happen on every
    run by writing the other version from inside the points shard's parsing (its bytes read,
    the frames shard not yet opened).
    """
    from logosp.data import Frame, Scene
    from logosp.data import store as store_mod
    from logosp.exceptions import CorruptFileError

    k = np.array([[8.0, 0, 8], [0, 8.0, 8], [0, 0, 1]])

    def version(v):
        frames = [Frame(np.full((16, 16, 3), v, np.uint8), k, np.eye(4), name=f"f{i}")
                  for i in range(v + 1)]
        return Scene("s0", np.full((100 + v, 3), v, np.float32), np.full((100 + v, 3), v,
                                                                          np.uint8),
                     frames=frames)

    store = SceneStore(tmp_path / "s")
    store.write(version(0))
    real = store_mod._parse_table
    swapped = []

    def parse_table(path, data):
        if not swapped and str(path).endswith("points.parquet"):
            swapped.append(True)
            store.write(version(1))   # the concurrent writer's swap, at the worst moment
        return real(path, data)

    monkeypatch.setattr(store_mod, "_parse_table", parse_table)
    try:
        s = store.load("s0", frames=True)
    except CorruptFileError:
        return  # refused whole: a caller retries
    finally:
        monkeypatch.undo()
    if not swapped:
        # the hook missed: fail loudly rather than pass without testing the race
        pytest.fail("the points shard was not parsed through store._parse_table; "
                    "make the write land between load's shard reads another way")
    v = int(s.xyz[0, 0])
    assert len(s.frames) == v + 1 and all((f.image == v).all() for f in s.frames), (
        f"points of version {v} with {len(s.frames)} frames of version "
        f"{int(s.frames[0].image[0, 0, 0])}")


# ----------------------------------------------------------------------- disk full
def test_disk_full_keeps_the_previous_scene(raw_root, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    from logosp.data import store as store_mod

    reader = get_reader("scannet", raw_root, "raw", load_frames=False)
    store = SceneStore(tmp_path / "s")
    old = reader.read(SCENES[0])
    store.write(old)
    before = _store_bytes(store.path)
    real = pq.write_table
    calls = {"n": 0}

    def full(table, where, **kw):
        calls["n"] += 1
        if calls["n"] == 2:  # the frames shard of the new version: the disk fills up
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(table, where, **kw)

    monkeypatch.setattr(store_mod.pq, "write_table", full)
    new = reader.read(SCENES[1])
    new.name = SCENES[0]
    with pytest.raises(WriteError) as err:
        store.write(new)
    msg = str(err.value)
    assert "No space left on device" in msg and "keeps its previous version" in msg
    assert SCENES[0] in msg and "\n" not in msg
    monkeypatch.setattr(store_mod.pq, "write_table", real)
    assert _store_bytes(store.path) == before  # nothing half-written, nothing lost
    np.testing.assert_array_equal(store.load(SCENES[0]).xyz, old.xyz)

    # A per-scene array: the previous array stays readable, the message says so.
    store.write_array(SCENES[0], "superpoints", np.zeros(old.n_points, np.int64))
    monkeypatch.setattr(store_mod.pq, "write_table",
                        lambda *a, **k: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device")))
    with pytest.raises(WriteError, match="previous version is unchanged"):
        store.write_array(SCENES[0], "superpoints", np.ones(old.n_points, np.int64))
    monkeypatch.setattr(store_mod.pq, "write_table", real)
    assert not store.load_array(SCENES[0], "superpoints").any()


def test_disk_full_through_the_cli(raw_root, tmp_path):
    """``logosp prepare`` into a tiny full file system (a 1 MiB tmpfs is not available to
    an unprivileged test; RLIMIT_FSIZE gives the same ENOSPC-like failure: EFBIG)."""
    out = tmp_path / "store"
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (200000, 200000));"
            "import signal; signal.signal(signal.SIGXFSZ, signal.SIG_IGN);"
            "from logosp.cli import main; sys.exit(main(sys.argv[1:]))")
    res = subprocess.run([sys.executable, "-c", code, *_prepare_cmd(raw_root, out, "--no-ray",
                                                                     "--no-frames")[3:]],
                         env=_env(tmp_path), capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stderr[-2000:]
    assert "cannot write scene" in res.stdout + res.stderr and "Traceback" not in res.stderr
    assert SceneStore(out).names() == []  # nothing half-written is listed as a scene


# ----------------------------------------------------------------- killed Ray workers
@pytest.mark.slow
def test_killed_ray_task_worker_during_prepare_is_retried(raw_root, reference, tmp_path):
    out = tmp_path / "store"
    summary = tmp_path / "summary.json"
    proc = subprocess.Popen(_prepare_cmd(raw_root, out, "--workers", "2", "--json", str(summary)),
                            env=_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        _kill_first(proc, "ray::_call")
        so, se = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, se[-3000:]
    s = json.loads(summary.read_text())
    assert s["n_failed"] == 0 and s["n_written"] == len(SCENES)
    assert _store_bytes(out) == _store_bytes(reference)


@pytest.mark.slow
def test_killed_ray_task_worker_during_superpoints_is_retried(reference, tmp_path):
    """The same for ``logosp superpoints --workers 2``: the killed scene is recomputed and
    every superpoint shard equals the in-process run's byte for byte."""
    ref = tmp_path / "ref"
    shutil.copytree(reference, ref)
    base = [sys.executable, "-m", "logosp", "superpoints", "--dataset", "scannet"]
    res = subprocess.run(base + ["--store", str(ref), "--no-ray"], env=_env(tmp_path),
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    out = tmp_path / "killed"
    shutil.copytree(reference, out)
    proc = subprocess.Popen(base + ["--store", str(out), "--workers", "2"], env=_env(tmp_path),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _kill_first(proc, "ray::_call")
        so, se = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, se[-3000:]
    assert _store_bytes(out) == _store_bytes(ref)


# ------------------------------------------------------------------------ training
# The uninterrupted tiny demo, trained in one process (no Ray), is conftest's tiny_demo_ref
# (test_demo.py's kill test resumes to it too).
METRIC_KEYS = ("OA", "mAcc", "mIoU", "per_class_iou")


def _same_metrics(got: dict, want: dict) -> None:
    for key in METRIC_KEYS:
        assert got[key] == want[key], key
        assert got["pseudo_labels"][key] == want["pseudo_labels"][key], key


def _history_lines(run: Path) -> int:
    hist = run / "history.csv"
    return hist.read_text().count("\n") if hist.is_file() else 0


@pytest.mark.slow
def test_driver_killed_during_pseudo_labels_resumes_to_the_same_metrics(tiny_demo_ref, tmp_path):
    """SIGKILL the whole run while it groups superpoints into the first pseudo-labels (after
    the last distillation epoch, before ``pseudo_r0.npz``); a rerun matches exactly."""
    ref, want = tiny_demo_ref
    out = tmp_path / "killed"
    shutil.copytree(ref / "store", out / "store")  # reuse rooms/features/superpoints
    run = out / want["run"]  # the same configuration trains in the same run folder
    with own_process_group(tiny_demo_cmd(out), env={**_env(out), "PYTHONUNBUFFERED": "1"},
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                           text=True) as proc:
        # The driver logs this line right after writing the pseudo-label stage marker and
        # before it starts the round's grouping: kill as soon as it arrives.
        for line in proc.stdout:
            if line.startswith("round 0: making pseudo-labels"):
                kill_group(proc)
                break
    at_kill = read_progress(run)
    assert at_kill is not None and at_kill["stage"] == "pseudo_labels", at_kill
    # Round 0, after the 3 distillation epochs and before any segmentation epoch.
    assert (at_kill["round"], at_kill["epochs_done"]) == (0, 3) == (0, _history_lines(run) - 1)
    assert not (run / "pseudo_r0.npz").exists(), "pseudo-labels were written before the kill"
    assert not (out / "metrics.json").exists()
    res = subprocess.run(tiny_demo_cmd(out), env=_env(out), capture_output=True,
                         text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming at ('segment', 0) (checkpoint: distill round -1 epoch 3)" in res.stdout
    _same_metrics(json.loads((out / "metrics.json").read_text()), want)


def _ray_train_run(tiny_demo_ref, out: Path, *extra) -> tuple:
    """The tiny demo on a Ray Train group of one worker, SIGKILLed once mid-distillation
    (after the first epoch's checkpoint, per the run's stage marker); returns the marker at
    the kill, the driver's exit code and its log."""
    ref, want = tiny_demo_ref
    shutil.copytree(ref / "store", out / "store")
    run = out / want["run"]
    proc = subprocess.Popen(tiny_demo_cmd(out, "--workers", "1", "--train-workers", "1", *extra),
                            env=_env(out),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # Rank 0 writes the marker itself after each epoch's checkpoint (no log forwarding
        # in between); the kill lands while the next epoch runs.
        try:
            wait_progress(run, lambda m: m["stage"] == "distill" and m.get("epochs_done", 0) >= 1,
                          proc)
        except AssertionError as exc:  # the job ended first: say why
            raise AssertionError(f"{exc}\n{proc.communicate(timeout=60)[0][-3000:]}") from None
        _kill_first(proc, "ray::RayTrainWorker", timeout=60)
        at_kill = read_progress(run)
        log, _ = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert at_kill["stage"] == "distill" and 1 <= at_kill["epoch"] < at_kill["epochs"] == 3, \
        at_kill
    return at_kill, proc.returncode, log


@pytest.mark.slow
def test_killed_ray_train_worker_is_restarted_to_the_same_metrics(tiny_demo_ref,
                                                                  tiny_demo_ray_train, tmp_path):
    """SIGKILL the Ray Train worker in the middle of distillation: FailureConfig restarts the
    worker group, which resumes from the epoch checkpoint; the run finishes by itself with
    the metrics of the uninterrupted Ray Train run (conftest's, the same command submitted
    as a job; not the in-process run: DDP sums float32 in another order, and the demo's
    rounds carry the last bits into the metrics; test_jobs.py measures the difference)."""
    ref, want = tiny_demo_ray_train
    out = tmp_path / "ray"
    at_kill, code, log = _ray_train_run(tiny_demo_ref, out)
    assert code == 0, log[-3000:]
    _same_metrics(json.loads((out / "metrics.json").read_text()), want)
    # The restarted group went on from the checkpoint: no epoch recorded twice.
    assert _history_lines(out / want["run"]) == _history_lines(ref / want["run"])


@pytest.mark.slow
def test_killed_ray_train_worker_fails_the_run_without_failure_config(tiny_demo_ref, tmp_path):
    """The control of the test above: the same kill with ``--train-restarts 0`` (no
    ``FailureConfig`` restart) fails the run, naming the failed phase, so the restart above
    is what saved it."""
    out = tmp_path / "ray0"
    at_kill, code, log = _ray_train_run(tiny_demo_ref, out, "--train-restarts", "0")
    assert code != 0, log[-3000:]
    assert "training phase distill (round -1) failed on the Ray Train workers" in log, log[-3000:]
    assert not (out / "metrics.json").exists()


# -------------------------------------------------------------------------- determinism
@pytest.mark.slow
def test_same_command_beside_a_busy_process_gives_the_same_metrics(tiny_demo_ref, tmp_path):
    """The whole tiny demo again (rooms, features, superpoints, training, grouping) while
    another process keeps a CPU and BLAS busy: every metric equal, to the last bit
    (timings excluded)."""
    ref, want = tiny_demo_ref
    burn = ("import numpy as np, time\n"
            "a = np.random.default_rng(0).random((400, 400))\n"
            "t = time.time()\n"
            "while time.time() - t < 900:\n"
            "    a = np.tanh(a @ a)\n")
    busy = [subprocess.Popen([sys.executable, "-c", burn])]
    try:
        out = tmp_path / "busy"
        res = subprocess.run(tiny_demo_cmd(out), env=_env(out), capture_output=True, text=True,
                             timeout=900)
    finally:
        for b in busy:
            b.kill()
            b.wait()
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads((out / "metrics.json").read_text())
    _same_metrics(got, want)
    for key in ("per_class_acc", "train_split", "pseudo_labels", "rounds", "baselines"):
        assert got[key] == want[key], key
    strip = lambda info: {k: v for k, v in info.items() if k != "timings"}  # noqa: E731
    assert strip(got["grouper_info"]) == strip(want["grouper_info"])
