"""Shared fixtures: the real sample data folder and a Ray session; the rule for missing
infrastructure (``missing_infra``, ``require_module``)."""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import NoReturn

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

os.environ.setdefault("LOGOSP_NO_PROGRESS", "1")

#: Under ``CI=true`` (``.ci/run`` and any CI service set it) missing infrastructure fails.
CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")

#: What to install for the test-only dependencies (the ``[test]`` extra).
INSTALL_TEST_EXTRA = 'pip install -e ".[test]"'


def missing_infra(reason: str, fix: str) -> NoReturn:
    """Stop a test whose infrastructure is absent: a failure under ``CI=true``, else a skip.

    Use it for everything a test needs from outside the repository (a Ray dashboard, Chromium,
    ``../shared/data``, an optional test dependency), never for a case that does not apply.

    Parameters
    ----------
    reason : str
        What is missing, e.g. ``"no Ray dashboard at 127.0.0.1:8265"``.
    fix : str
        What to install or start, e.g. ``"start one with `ray start --head`"``.
    """
    msg = f"{reason}: {fix}"
    if CI:
        pytest.fail(f"{msg} (CI=true: missing infrastructure is a failure, not a skip)",
                    pytrace=False)
    pytest.skip(msg, allow_module_level=True)


def require_module(name: str, fix: str = INSTALL_TEST_EXTRA) -> ModuleType:
    """``import name``, or :func:`missing_infra` naming what to install (``importorskip``
    that fails under ``CI=true``). Works at module level and inside a test."""
    try:
        return importlib.import_module(name)
    except ImportError as e:
        why = f"python module {name!r} not importable ({e})"
    missing_infra(why, fix)


def require_shared(*parts: str) -> Path:
    """``../shared/data/<parts>``, or :func:`missing_infra` when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        missing_infra(f"real sample data not present at {path}",
                      "check out the shared sample data beside the repository (../shared/data)")
    return path


def wait_progress(folder, until, proc, timeout: float = 600.0) -> dict:
    """Wait for ``folder/progress.json`` (the stage marker a job writes at each stage entry,
    :func:`logosp.utils.progress.write_progress`) to satisfy ``until(marker)``, while the job
    ``proc`` runs; returns the marker. Fails naming the last marker seen when the job ends
    or ``timeout`` s pass first, so a kill test never kills at an unknown place."""
    import time

    from logosp.utils.progress import read_progress

    deadline, seen = time.monotonic() + timeout, None
    while time.monotonic() < deadline and proc.poll() is None:
        seen = read_progress(folder)
        if seen is not None and until(seen):
            return seen
        time.sleep(0.005)
    raise AssertionError(f"{folder}/progress.json never reached the stage to kill at "
                         f"(last marker {seen}, job exit {proc.poll()})")


@contextlib.contextmanager
def own_process_group(cmd, **popen_kw):
    """Start ``cmd`` (``subprocess.Popen``) in a process group of its own and yield it; on the
    way out, whatever happened in the test, SIGKILL the whole group and reap the leader, so a
    killed or failed run leaves no child behind (its data loaders, its Ray driver threads).
    Kill tests kill with :func:`kill_group` once their stage marker says where they are."""
    proc = subprocess.Popen(cmd, start_new_session=True, **popen_kw)
    try:
        yield proc
    finally:
        kill_group(proc)


def kill_group(proc) -> None:
    """SIGKILL the process group of ``proc`` (started by :func:`own_process_group`) and wait
    for the leader; a group already gone is fine."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def pytest_terminal_summary(terminalreporter):
    """Write the outcome counts to ``$LOGOSP_TEST_COUNTS`` (``.ci/run`` fails unless it shows
    0 skips), with each skip's test id and reason."""
    dest = os.environ.get("LOGOSP_TEST_COUNTS")
    if not dest:
        return
    stats = terminalreporter.stats
    skips = [{"test": r.nodeid, "reason": str(r.longrepr[2] if isinstance(r.longrepr, tuple)
                                                else r.longrepr)}
             for r in stats.get("skipped", [])]
    counts = {k: len(stats.get(k, [])) for k in ("passed", "failed", "error", "xfailed",
                                                  "xpassed")}
    counts["skipped"] = len(skips)
    from logosp.utils.atomic import atomic_write_text

    atomic_write_text(Path(dest), json.dumps({"counts": counts, "skips": skips}, indent=1))


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Tests run torch on one thread (see logosp.utils.threads for why), and so do the
    commands they start (the entry points' own default is every CPU given)."""
    from logosp.utils.threads import limit_torch_threads

    os.environ.setdefault("LOGOSP_TORCH_THREADS", "1")
    limit_torch_threads(default=1)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (real samples); :func:`missing_infra` when it is absent."""
    return require_shared()


@pytest.fixture(scope="session")
def ray_local():
    """A Ray session for the whole test run: the cluster named by ``$RAY_ADDRESS`` (CI starts
    ``ray start --head --num-cpus 2``), else a local 2-CPU instance started here."""
    ray = require_module("ray")
    from logosp.distributed import init_ray

    started_here = not ray.is_initialized()
    init_ray(num_cpus=2)
    yield ray
    if started_here:
        ray.shutdown()


@pytest.fixture(autouse=True, scope="module")
def _end_idle_grouping_workers():
    """After each module, end the grouping actors kept for a next fit (``keep_workers``):
    idle, they hold the CPUs of the 2-CPU head that later modules' Ray tasks and jobs need."""
    yield
    gft = sys.modules.get("logosp.distributed.gft")
    if gft is not None and "ray" in sys.modules and sys.modules["ray"].is_initialized():
        gft.release_idle_workers()


@pytest.fixture(scope="session")
def ray_dashboard() -> str:
    """The Ray head's dashboard that ``ray job submit`` talks to (CI starts
    ``ray start --head``; default ``http://127.0.0.1:8265``, else
    ``$LOGOSP_RAY_DASHBOARD``); :func:`missing_infra` when none is up."""
    import time
    import urllib.error
    import urllib.request

    # Another head's dashboard (one started on other ports) through $LOGOSP_RAY_DASHBOARD.
    url = os.environ.get("LOGOSP_RAY_DASHBOARD", "http://127.0.0.1:8265")
    # A head started just before the tests may take a few seconds to serve its dashboard;
    # CI waits for it, a local run without a head should not.
    deadline = time.monotonic() + (60 if CI else 2)
    while True:
        try:
            urllib.request.urlopen(url + "/api/version", timeout=2)
            return url
        except urllib.error.HTTPError:
            return url  # up, and asking for Ray's auth token (which `ray job submit` sends)
        except OSError as e:
            if time.monotonic() > deadline:
                missing_infra(f"no Ray dashboard at {url} ({e})",
                              "start a Ray head: `ray start --head --num-cpus 2` (.ci/run does)")
            time.sleep(1)


@pytest.fixture(scope="session")
def tiny_demo_store(tmp_path_factory) -> Path:
    """A demo store of three small rooms (5,000 points, 4 frames of 60 x 80; about 100
    superpoints with a feature), nothing trained: for the pseudo-label step's tests.
    Read it only (tests write their runs elsewhere)."""
    from logosp.pipeline.demo import run_demo

    out = tmp_path_factory.mktemp("tiny")
    run_demo(out, train=False, n_scenes=3, n_val=1, n_points=5000, n_frames=4,
             image_size=(60, 80), verbose=False)
    return out / "store"


@pytest.fixture(scope="session")
def tiny_trained_run(tmp_path_factory) -> dict:
    """The demo trained for a few steps on four small rooms (three to train, one held out;
    Res16FPN18 at widths 8/16/16/16, 12 classes): ``out`` (the job's folder), ``store`` and
    ``checkpoint`` (a segmentation checkpoint with centroids). About 25 s. Read it only:
    copy the store before writing into it."""
    from logosp.pipeline.demo import run_demo

    out = tmp_path_factory.mktemp("tiny_trained")
    m = run_demo(out, n_scenes=3, n_val=1, n_points=5000, n_frames=4, image_size=(60, 80),
                 model_planes=(8, 16, 16, 16), verbose=False,
                 overrides=["distill.epochs=1", "growing.rounds=1", "growing.epochs_per_round=1",
                            "segment.epochs=1", "growing.m_first=12", "growing.m_last=8",
                            "grouper.n_groups=12", "distill.batch_size=2",
                            "segment.batch_size=2"])
    return {"out": out, "store": out / "store", "checkpoint": Path(m["run_dir"]) / "checkpoint.pt"}


#: The tiny demo that the kill-and-resume tests interrupt (tests/test_demo.py,
#: tests/test_faults.py): three rooms and a held-out one, 3 distillation epochs, 2 rounds.
TINY_DEMO = ["--scenes", "3", "--val-scenes", "1", "--points", "5000", "--frames", "4",
             "--image-size", "60x80", "--set", "distill.epochs=3",
             "--set", "growing.rounds=2", "--set", "growing.epochs_per_round=1",
             "--set", "segment.epochs=2",
             "--set", "growing.m_first=12", "--set", "growing.m_last=8",
             "--set", "grouper.n_groups=12", "--set", "distill.batch_size=2",
             "--set", "segment.batch_size=2"]


def tiny_demo_cmd(out, *extra) -> list:
    """``python jobs/demo.py --out OUT`` with :data:`TINY_DEMO` and ``extra``."""
    return [sys.executable, str(REPO / "jobs" / "demo.py"), "--out", str(out), *TINY_DEMO,
            *extra]


@pytest.fixture(scope="session")
def tiny_demo_ref(tmp_path_factory) -> tuple:
    """``(out, metrics)`` of :func:`tiny_demo_cmd` run once, uninterrupted, in one process
    (the demo's default: no Ray), as a user runs it: the run that the kill tests of
    test_demo.py and test_faults.py resume to, each from a copy of its store. About 25 s.
    Read it only."""
    out = tmp_path_factory.mktemp("tiny_demo_ref") / "run"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    # One torch thread (the float sums of the runs resumed to it: pass the same).
    env.update(PYTHONPATH=str(REPO), LOGOSP_NO_PROGRESS="1", LOGOSP_TORCH_THREADS="1")
    res = subprocess.run(tiny_demo_cmd(out), env=env, capture_output=True, text=True,
                         timeout=900, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out, json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="session")
def tiny_demo_ray_train(ray_dashboard, tmp_path_factory) -> tuple:
    """``(out, metrics)`` of :func:`tiny_demo_cmd` submitted with ``ray job submit`` to the
    test cluster, ``--workers 1 --train-workers 1`` (per-scene Ray tasks, training on a Ray
    Train group of one worker), one torch thread in its driver as in its tasks: the
    submitted job test_demo.py checks, and the uninterrupted Ray Train run that
    test_faults.py's killed Ray Train worker must resume to. Read it only."""
    out = tmp_path_factory.mktemp("tiny_demo_ray_train") / "job"
    cmd = [str(Path(sys.executable).with_name("ray")), "job", "submit", "--address",
           ray_dashboard, "--working-dir", str(REPO), "--runtime-env-json",
           json.dumps({"env_vars": {"LOGOSP_TORCH_THREADS": "1"}}), "--",
           sys.executable, "jobs/demo.py", "--out", str(out), *TINY_DEMO, "--workers", "1",
           "--train-workers", "1"]
    res = subprocess.run(cmd, env={**os.environ, "LOGOSP_NO_PROGRESS": "1",
                                   "RAY_ADDRESS": ray_dashboard},
                         capture_output=True, text=True, timeout=1200, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out, json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="session")
def nuscenes_job(shared_data, tmp_path_factory) -> dict:
    """``jobs/nuscenes.py`` as a user runs it, in one process (``--workers 0
    --train-workers 0``, no view pages), on v1.0-mini in its release layout
    (``_layouts.nuscenes_raw``: three mini_train keyframes, one mini_val) with a random
    ViT-S/14 and _layouts.COMMON's one epoch per phase: ``{"root", "weights", "common"`` (the
    arguments besides ``--root --out --weights --workers``), ``"out", "stdout",
    "metrics"}``. test_jobs.py reruns it on a copy of ``out``; test_object_store.py runs
    the same job on a bucket against its metrics. Read it only."""
    import _layouts as layouts
    from _layouts import COMMON, OUTDOOR
    from _layouts import JOB_ENV as ENV

    base = tmp_path_factory.mktemp("nuscenes_job")
    root = layouts.nuscenes_raw(shared_data, base / "nuscenes")
    weights = layouts.random_vits14(base / "dinov2_vits14.pth")
    common = ["--seed", "0", "--train-workers", "0", "--views", "0",
              *[a for o in COMMON + OUTDOOR for a in ("--set", o)]]
    out = base / "out"
    res = subprocess.run([sys.executable, str(REPO / "jobs" / "nuscenes.py"), "--root",
                          str(root), "--out", str(out), "--weights", str(weights),
                          "--workers", "0", *common],
                         # one torch thread, as the bucket job's driver and tasks: the same
                         # float sums, so the same metrics whatever ran where
                         env={**ENV, "LOGOSP_TORCH_THREADS": "1"}, capture_output=True,
                         text=True, timeout=600, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return {"root": root, "weights": weights, "common": common, "out": out,
            "stdout": res.stdout, "metrics": json.loads((out / "metrics.json").read_text())}


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory) -> dict:
    """An S3-compatible server on loopback (moto's server mode, ``moto[server]`` of the
    ``[test]`` extra) on a free port, with credentials checked (moto's IAM: a user with an
    allow-all policy and its access key, made before authentication starts) and one bucket.
    The ``AWS_*`` variables in ``os.environ`` point at it for the session, the only way
    logosp is told about an S3 endpoint.

    Returns ``{"endpoint", "bucket", "env"}`` (``env``: the ``AWS_*`` variables, for
    subprocesses and ``ray job submit``'s runtime environment)."""
    import socket
    import subprocess
    import sys
    import time
    import urllib.request

    require_module("moto")
    boto3 = require_module("boto3")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"http://127.0.0.1:{port}"
    log = tmp_path_factory.mktemp("moto") / "server.log"
    # The first 4 requests (the IAM calls below) are unauthenticated; every later one is
    # checked against moto's IAM, so wrong credentials are refused as on a real server.
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1",
                                 "-p", str(port)], stdout=fh, stderr=subprocess.STDOUT,
                                env={**os.environ, "INITIAL_NO_AUTH_ACTION_COUNT": "4"})
    deadline = time.monotonic() + 60
    while True:
        try:
            urllib.request.urlopen(endpoint + "/moto-api/", timeout=2)
            break
        except OSError as e:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                missing_infra(f"moto server did not start on {endpoint} ({e}; "
                              f"{log.read_text()[-300:]})", INSTALL_TEST_EXTRA)
            time.sleep(0.3)
    iam = boto3.client("iam", endpoint_url=endpoint, region_name="us-east-1",
                       aws_access_key_id="bootstrap", aws_secret_access_key="bootstrap")
    iam.create_user(UserName="logosp")
    policy = iam.create_policy(PolicyName="everything", PolicyDocument=json.dumps(
        {"Version": "2012-10-17",
         "Statement": [{"Effect": "Allow", "Action": "*", "Resource": "*"}]}))
    iam.attach_user_policy(UserName="logosp", PolicyArn=policy["Policy"]["Arn"])
    key = iam.create_access_key(UserName="logosp")["AccessKey"]
    env = {"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": key["AccessKeyId"],
           "AWS_SECRET_ACCESS_KEY": key["SecretAccessKey"], "AWS_REGION": "us-east-1",
           "AWS_EC2_METADATA_DISABLED": "true"}
    boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1",
                 aws_access_key_id=env["AWS_ACCESS_KEY_ID"],
                 aws_secret_access_key=env["AWS_SECRET_ACCESS_KEY"]).create_bucket(
        Bucket="logosp-test")
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    yield {"endpoint": endpoint, "bucket": "logosp-test", "env": env}
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
