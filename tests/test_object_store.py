"""Object storage wherever a path is taken (issue 29): the URI layer, the scene store on S3
and the jobs with ``--root``/``--out``/``--weights`` in a bucket, against an S3-compatible
server on loopback (moto's server mode, the ``s3_server`` fixture), credentials checked."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import numpy as np
import pytest

from logosp.data.store import ObjectSceneStore, SceneStore
from logosp.exceptions import CorruptFileError, InputError
from logosp.utils import fs

REPO = Path(__file__).resolve().parents[1]


def _scene(name="room", n=60, seed=0):
    from logosp.data import Frame, Scene

    rng = np.random.default_rng(seed)
    fr = [Frame(rng.integers(0, 255, (6, 8, 3), dtype=np.uint8),
                np.array([[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]), np.eye(4),
                depth=rng.random((6, 8)).astype(np.float32), name="f0")]
    return Scene(name, rng.random((n, 3)), rng.integers(0, 255, (n, 3), dtype=np.uint8),
                 labels=rng.integers(-1, 3, n), normals=rng.random((n, 3)), frames=fr,
                 class_names=("a", "b", "c"))


@pytest.fixture
def prefix(s3_server) -> str:
    """A fresh prefix in the test bucket."""
    return f"s3://{s3_server['bucket']}/t-{uuid.uuid4().hex[:8]}"


# ------------------------------------------------------------------------ URI layer
def test_uri_paths_read_write_list(prefix):
    p = fs.as_path(prefix) / "a" / "b.json"
    assert isinstance(p, fs.RemotePath) and str(p) == f"{prefix}/a/b.json"
    assert not p.exists()
    fs.write_text(p, '{"x": 1}')
    assert p.is_file() and json.loads(p.read_text()) == {"x": 1}
    assert p.parent.is_dir() and [c.name for c in p.parent.iterdir()] == ["b.json"]
    assert [q.name for q in fs.as_path(prefix).glob("*/*.json")] == ["b.json"]
    # Local paths stay pathlib.Path, unchanged; a URI cannot become a local path.
    assert fs.as_path("runs/x") == Path("runs/x") and not fs.is_uri("runs/s3:/x")
    with pytest.raises(TypeError, match="not a local path"):
        os.fspath(p)


def test_atomic_path_uploads_only_on_success(prefix):
    from logosp.utils.atomic import atomic_path

    dest = fs.as_path(prefix) / "arr.npy"
    with pytest.raises(RuntimeError, match="midway"):
        with atomic_path(dest) as tmp:
            np.save(tmp, np.arange(3))
            raise RuntimeError("midway")
    assert not dest.exists()
    with atomic_path(dest) as tmp, open(tmp, "wb") as fh:
        np.save(fh, np.arange(5))
    with dest.open("rb") as fh:
        np.testing.assert_array_equal(np.load(fh), np.arange(5))


def test_weights_are_fetched_once_into_the_node_cache(prefix, tmp_path, monkeypatch):
    monkeypatch.setenv("LOGOSP_CACHE", str(tmp_path / "cache"))
    src = fs.as_path(prefix) / "w.pth"
    fs.write_bytes(src, b"\x01" * 1000)
    a = fs.local_copy(str(src))
    assert a.read_bytes() == b"\x01" * 1000 and a.is_relative_to(tmp_path / "cache")
    mtime = a.stat().st_mtime_ns
    assert fs.local_copy(str(src)) == a and a.stat().st_mtime_ns == mtime  # not fetched again
    with pytest.raises(InputError, match="no such object"):
        fs.local_copy(f"{prefix}/missing.pth")


@pytest.mark.parametrize("case", ["bucket", "credentials", "endpoint"])
def test_check_uri_names_the_uri_and_the_cause(s3_server, monkeypatch, case):
    uri = f"s3://{s3_server['bucket']}/runs"
    want = {"bucket": r"bucket 'no-such-bucket' does not exist",
            "credentials": r"refused the credentials",
            "endpoint": r"cannot reach the endpoint http://127\.0\.0\.1:9"}[case]
    if case == "bucket":
        uri = "s3://no-such-bucket/runs"
    elif case == "credentials":
        monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "wrong")
    else:
        monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    with pytest.raises(InputError, match=want) as e:
        fs.check_uri(uri, "--out")
    assert str(e.value).startswith("--out s3://") and "\n" not in str(e.value)


# --------------------------------------------------------------------- store on S3
def test_store_round_trip_arrays_and_manifest(prefix):
    store = SceneStore(f"{prefix}/store")
    assert isinstance(store, ObjectSceneStore) and store.names() == []
    s = _scene()
    store.write(s)
    store.set_attrs(dataset="demo")
    again = SceneStore(f"{prefix}/store", create=False, verify="sha256")
    assert again.names() == ["room"] and again.attrs == {"dataset": "demo"}
    back = again.load("room")
    for attr in ("xyz", "rgb", "labels", "normals"):
        np.testing.assert_array_equal(getattr(back, attr), getattr(s, attr))
    np.testing.assert_array_equal(back.frames[0].depth, s.frames[0].depth)
    again.write_array("room", "features", np.ones((60, 4), np.float16), meta={"k": 1})
    assert again.has_array("room", "features", {"k": 1})
    assert not again.has_array("room", "features", {"k": 2})
    assert again.array_shape("room", "features") == ((60, 4), np.float16)
    np.testing.assert_array_equal(again.load_array("room", "features"), np.ones((60, 4)))
    assert again.write_manifest()["scenes"]["room"]["arrays"] == ["features"]
    # A rewrite is a new version: the arrays of the old points are gone with it.
    again.write(_scene(seed=1))
    assert not again.has_array("room", "features")
    assert len(list(fs.as_path(f"{prefix}/store/scenes/room").iterdir())) == 2  # marker + 1
    with pytest.raises(CorruptFileError, match="not in the store"):
        again.load("nope")


_KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_object_store import _scene
    import logosp.data.store as st

    real = st.atomic_write_text
    def commit(path, text):
        if str(path).endswith("/scene.json"):  # every shard is uploaded: die before the commit
            os.kill(os.getpid(), signal.SIGKILL)
        real(path, text)
    st.atomic_write_text = commit
    st.SceneStore({store!r}).write(_scene("room", seed=int(sys.argv[1])))
""")


def test_an_upload_killed_before_the_commit_leaves_no_scene(prefix):
    store_uri = f"{prefix}/store"
    script = _KILLED_WRITER.format(tests=str(REPO / "tests"), store=store_uri)

    def killed(seed):
        r = subprocess.run([sys.executable, "-c", script, str(seed)], capture_output=True,
                           text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
        assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]

    killed(0)
    store = SceneStore(store_uri)
    shards = [p.name for p, _ in fs.as_path(f"{store_uri}/scenes").walk_files()]
    assert sorted(shards) == ["frames.parquet", "points.parquet"]  # uploaded, not committed
    assert store.names() == [] and not store.has("room")
    with pytest.raises(CorruptFileError, match="not in the store"):
        store.load("room")
    # Resume: the scene is written (the killed writer's objects removed); a second killed
    # rewrite leaves the committed version readable.
    store.write(_scene("room", seed=0))
    killed(1)
    assert store.names() == ["room"]
    np.testing.assert_array_equal(store.load("room").xyz, _scene(seed=0).xyz)
    store.write(_scene("room", seed=2))
    assert len(fs.as_path(f"{store_uri}/scenes").walk_files()) == 3  # marker + 2 shards


def test_interleaved_writers_and_a_reader_during_a_rewrite(prefix, monkeypatch):
    """No locks: writers of different scenes interleaved at the commit, and a reader whose
    marker is replaced (and its version removed) between reading the marker and the
    shards, reads the new version whole."""
    import logosp.data.store as st

    uri = f"{prefix}/store"
    a, b = SceneStore(uri), SceneStore(uri)
    real = st.atomic_write_text
    done = []

    def commit(path, text):
        if str(path).endswith("/a/scene.json") and not done:
            done.append(1)
            b.write(_scene("b", seed=5))  # another task's whole write of another scene
        real(path, text)

    monkeypatch.setattr(st, "atomic_write_text", commit)
    a.write(_scene("a", seed=4))
    assert done and a.names() == ["a", "b"] == b.names()
    np.testing.assert_array_equal(b.load("a").xyz, _scene(seed=4).xyz)

    reader = SceneStore(uri)
    real_load = ObjectSceneStore._load_version
    calls = []

    def load_version(self, name, marker, frames):
        if not calls:  # the marker is read: now a writer replaces the scene
            a.write(_scene("a", seed=6))
        calls.append(marker["version"])
        return real_load(self, name, marker, frames)

    monkeypatch.setattr(ObjectSceneStore, "_load_version", load_version)
    got = reader.load("a")
    assert len(calls) == 2 and calls[0] != calls[1]
    np.testing.assert_array_equal(got.xyz, _scene(seed=6).xyz)


# ------------------------------------------------------------- readers from the bucket
def test_nuscenes_and_scans_readers_read_the_bucket_as_the_disk(prefix, shared_data, tmp_path):
    """The published layouts read in place from the bucket (tables, sweeps, lidarseg,
    camera JPEGs; clouds with their posed frames) give the scenes the disk gives."""
    import _layouts as layouts
    from test_scans import _copy_frames

    from logosp.data.readers import get_reader

    nus = layouts.nuscenes_raw(shared_data, tmp_path / "nuscenes")
    scans = tmp_path / "scans"
    _copy_frames(shared_data / "redwood_rgbd", scans / "room")
    vert = np.load(shared_data / "scannet" / "scene0000_00" / "vert.npy")[::40]
    np.save(scans / "room.npy", vert[:, :6].astype(np.float32))
    np.save(scans / "room.labels.npy", np.zeros(len(vert), np.int64))
    _upload(nus, f"{prefix}/nuscenes")
    _upload(scans, f"{prefix}/scans")
    for dataset, local, opts in (("nuscenes", nus, {}), ("scans", scans, {"num_classes": 2})):
        disk = get_reader(dataset, local, **opts)
        bucket = get_reader(dataset, f"{prefix}/{dataset}", **opts)
        assert bucket.format == disk.format and isinstance(bucket.root, fs.RemotePath)
        ids = disk.scene_ids("all" if dataset == "scans" else "train")
        assert ids and bucket.scene_ids("all" if dataset == "scans" else "train") == ids
        for sid in ids[:2]:
            a, b = disk.read(sid), bucket.read(sid)
            np.testing.assert_array_equal(a.xyz, b.xyz)
            np.testing.assert_array_equal(a.labels, b.labels)
            assert len(a.frames) == len(b.frames) > 0
            for fa, fb in zip(a.frames, b.frames):
                np.testing.assert_array_equal(fa.image, fb.image)
                np.testing.assert_array_equal(fa.cam_to_world, fb.cam_to_world)


def test_scannet_readers_read_meshes_labels_and_frames_from_the_bucket(
        prefix, shared_data, tmp_path, monkeypatch):
    """ScanNet's release layout (``<scene>_vh_clean_2.ply``, segments and aggregation
    through the label map tsv, colour/depth/pose frames) and the toolkit's export read from
    the bucket, object by object into memory: the scenes the disk gives, no local copy."""
    import _layouts as layouts

    from logosp.data.readers import get_reader

    raw = layouts.scannet_raw(shared_data, tmp_path / "raw")
    kit = layouts.scannet_toolkit(shared_data, tmp_path / "kit", scenes=("scene0000_00",))
    _upload(raw, f"{prefix}/raw")
    _upload(kit, f"{prefix}/kit")

    def no_copy(path):
        raise AssertionError(f"{path}: fetched to a local file")

    monkeypatch.setattr(fs, "local_copy", no_copy)
    for fmt, local, opts, split in (("raw", raw, {"frame_stride": 1}, "train"),
                                    ("toolkit", kit, {}, "all")):
        disk = get_reader("scannet", local, fmt, **opts)
        bucket = get_reader("scannet", f"{prefix}/{local.name}", fmt, **opts)
        assert isinstance(bucket.root, fs.RemotePath)
        ids = disk.scene_ids(split)
        assert ids and bucket.scene_ids(split) == ids
        for sid in ids:
            a, b = disk.read(sid), bucket.read(sid)
            np.testing.assert_array_equal(a.xyz, b.xyz)
            np.testing.assert_array_equal(a.rgb, b.rgb)
            assert a.labels is not None and (a.labels >= 0).any()
            np.testing.assert_array_equal(a.labels, b.labels)
            assert len(a.frames) == len(b.frames) == 3
            for fa, fb in zip(a.frames, b.frames):
                np.testing.assert_array_equal(fa.image, fb.image)
                np.testing.assert_array_equal(fa.intrinsics, fb.intrinsics)
                np.testing.assert_array_equal(fa.cam_to_world, fb.cam_to_world)
                if fmt == "raw":
                    np.testing.assert_array_equal(fa.depth, fb.depth)
    assert get_reader("scannet", f"{prefix}/raw", "raw").scene_ids("val") == ["scene0002_00"]


# ----------------------------------------------------------------- the stage commands
def _logosp(*args, cwd):
    return subprocess.run([sys.executable, "-m", "logosp", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(REPO)})


def test_stage_commands_and_view_take_bucket_uris_and_absolute_local_paths(prefix, tmp_path):
    """``logosp superpoints --store s3://...`` computes into the bucket's store and ``logosp
    view s3://...`` draws its scene; a relative local ``--store`` is made absolute; a
    missing bucket is one line, exit 2, before any work."""
    uri = f"{prefix}/store"
    SceneStore(uri).write(_scene("room", n=400))
    r = _logosp("superpoints", "--store", uri, "--no-ray", "--voxel-size", "0.2",
                "--min-points", 1, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"-> {uri}" in r.stdout and "(1 computed, 0 already done, 0 failed)" in r.stdout
    store = SceneStore(uri, create=False)
    assert store.has_array("room", "superpoints")
    assert not (tmp_path / "s3:").exists()

    # The source and the page both in the bucket.
    page = fs.as_path(f"{prefix}/views/room.html")
    r = _logosp("view", uri, "--scene", "room", "--no-patterns", "--no-network", "--out",
                page, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"wrote {page} (room: 400 points" in r.stdout and "superpoints" in r.stdout
    assert page.read_text().lower().startswith("<!doctype html>")

    local = tmp_path / "stores" / "mine"
    SceneStore(local).write(_scene("room", n=400))
    r = _logosp("superpoints", "--store", "stores/mine", "--no-ray", "--voxel-size", "0.2",
                "--min-points", 1, cwd=tmp_path)
    assert r.returncode == 0 and f"-> {local}" in r.stdout, r.stdout + r.stderr

    r = _logosp("superpoints", "--store", "s3://no-such-bucket/store", "--no-ray",
                cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("logosp superpoints: error: --store s3://no-such-bucket/store: "
                               "bucket 'no-such-bucket' does not exist"), r.stderr


# ---------------------------------------------------------------------- the scans job
def _upload(local: Path, uri: str) -> None:
    for p in sorted(local.rglob("*")):
        if p.is_file():
            fs.write_bytes(f"{uri}/{p.relative_to(local).as_posix()}", p.read_bytes())


def _job_here(args, job="scans"):
    """``jobs/<job>.py ARGS`` in this process: ``(exit status, stdout, stderr)``."""
    import contextlib
    import io

    from logosp.cli.run import job_main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = job_main(job, [str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


def _submit(job, args, s3_server, dashboard, cwd) -> subprocess.CompletedProcess:
    """``ray job submit ... -- python jobs/<job>.py ARGS`` from ``cwd``, the endpoint and
    credentials given the standard way (the ``AWS_*`` variables of its runtime env, none in
    the submitting process)."""
    renv = json.dumps({"env_vars": {**s3_server["env"], "LOGOSP_TORCH_THREADS": "1"},
                       "excludes": ["/.venv*"]})
    cmd = [str(Path(sys.executable).with_name("ray")), "job", "submit", "--address",
           dashboard, "--working-dir", str(REPO), "--runtime-env-json", renv, "--",
           sys.executable, f"jobs/{job}.py", *map(str, args)]
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    return subprocess.run(cmd, env={**env, "RAY_ADDRESS": dashboard}, capture_output=True,
                          text=True, timeout=900, cwd=cwd)


def _leaked(*folders) -> list:
    """Local folders named after a URI (``s3:``) in ``folders``, here or in Ray's working
    copies of the job's directory."""
    import glob

    leaked = [p / "s3:" for p in (REPO, Path.cwd(), *folders) if (p / "s3:").exists()]
    return leaked + glob.glob("/tmp/ray/session_*/runtime_resources/working_dir_files/*/s3:")


_COMPARED = ("OA", "mAcc", "mIoU", "per_class_iou", "per_class_acc", "n_train_scenes",
             "n_eval_scenes", "distillation", "pseudo_labels", "rounds")


def _local_then_on_s3(job, data, s3_server, dashboard) -> tuple:
    """``jobs/<job>.py`` on local paths (``data["local"]``, the metrics of a fixture's run of
    it, else run here in this process into ``tmp/local``), then through ``ray job submit``
    with its root, output and weights in the bucket (one task in flight). Checks that both
    exit 0, that their metrics agree on :data:`_COMPARED`, that the run distilled DINOv2
    features and that no local ``s3:`` folder appeared; returns ``(local metrics, bucket
    metrics, the bucket's output folder)``."""
    tmp = data["tmp"]
    local = data.get("local")
    if local is None:
        rc, out, err = _job_here(["--root", data["root"], "--out", tmp / "local", "--weights",
                                  data["weights"], "--workers", 0, *data["common"]], job)
        assert rc == 0, err[-3000:]
        local = json.loads((tmp / "local" / "metrics.json").read_text())
    r = _submit(job, [*data["s3"], "--workers", "1", *data["common"]], s3_server, dashboard,
                tmp)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    out_uri = fs.as_path(data["base"]) / "out"
    m = json.loads((out_uri / "metrics.json").read_text())
    assert {k: m[k] for k in _COMPARED} == {k: local[k] for k in _COMPARED}
    assert m["distillation"] is True and m["encoder"] == "dinov2"
    # Nothing went to a local folder named after the URI, here or in Ray's working copy.
    assert not _leaked(tmp)
    return local, m, out_uri


def _rerun_resumes(job, data, local, lines) -> None:
    """The bucket job's command again, in this process: every line of ``lines`` (each
    stage's "0 done, N already done") is in its output and the metrics are the local run's."""
    rc, out, err = _job_here([*data["s3"], "--workers", 0, *data["common"]], job)
    assert rc == 0, err[-3000:]
    for line in lines:
        assert line in out, (line, out[-3000:])
    again = json.loads((fs.as_path(data["base"]) / "out" / "metrics.json").read_text())
    assert {k: again[k] for k in _COMPARED} == {k: local[k] for k in _COMPARED}


@pytest.fixture(scope="module")
def vits14(s3_server, tmp_path_factory) -> dict:
    """A random ViT-S/14 checkpoint on local disk (``local``) and in the bucket (``uri``),
    made and uploaded once for the jobs of this module."""
    from test_scans import _weights

    weights = _weights(tmp_path_factory.mktemp("vits14"))
    uri = f"s3://{s3_server['bucket']}/w-{uuid.uuid4().hex[:8]}/{weights.name}"
    fs.write_bytes(uri, weights.read_bytes())
    return {"local": weights, "uri": uri}


@pytest.fixture(scope="module")
def scans(s3_server, shared_data, tmp_path_factory, vits14):
    """Two scans (a fused Redwood PLY with its posed frames; a ScanNet sample as .npy with
    labels) and a random ViT-S/14 checkpoint, on local disk and in the bucket."""
    from test_scans import TINY, _copy_frames, _fuse_redwood

    from logosp.data.clouds import write_labelled_ply

    tmp = tmp_path_factory.mktemp("scans_s3")
    root = tmp / "scans"
    root.mkdir()
    xyz, rgb = _fuse_redwood(shared_data / "redwood_rgbd")
    write_labelled_ply(root / "room.ply", xyz, rgb, np.zeros(len(xyz), np.int64))
    _copy_frames(shared_data / "redwood_rgbd", root / "room")
    vert = np.load(shared_data / "scannet" / "scene0000_00" / "vert.npy")[::12]
    np.save(root / "office.npy", vert[:, :6].astype(np.float32))
    np.save(root / "office.labels.npy", (np.arange(len(vert)) % 5).astype(np.int64))
    base = f"s3://{s3_server['bucket']}/scans-{uuid.uuid4().hex[:8]}"
    _upload(root, f"{base}/scans")
    common = ["--classes", 5, "--seed", 0, "--train-workers", 0,
              *sum((["--set", o] for o in TINY), [])]
    return {"tmp": tmp, "root": root, "weights": vits14["local"], "base": base,
            "common": common,
            "s3": ["--root", f"{base}/scans", "--out", f"{base}/out", "--weights",
                   vits14["uri"]]}


@pytest.mark.ray
@pytest.mark.slow
def test_scans_job_on_s3_through_ray_job_submit_matches_local_and_resumes(
        scans, s3_server, ray_dashboard, monkeypatch):
    tmp = scans["tmp"]
    # One torch thread in this process, the job's driver and its tasks alike: the same
    # float sums, so the same metrics whatever ran where.
    monkeypatch.setenv("LOGOSP_TORCH_THREADS", "1")
    local, m, out_uri = _local_then_on_s3("scans", scans, s3_server, ray_dashboard)
    have = {str(p.relative_to(out_uri)) for p, _ in out_uri.walk_files()}
    for f in ("failures.json", "config.yaml", "pred/room.npy", "pred/office.ply",
              "views/room.html", f"{m['run']}/checkpoint.pt", f"{m['run']}/history.csv",
              "store/scenes/room/scene.json"):
        assert f in have, (f, sorted(have))
    with (out_uri / "pred" / "office.npy").open() as fh:
        np.testing.assert_array_equal(np.load(fh), np.load(tmp / "local" / "pred" / "office.npy"))

    # The same command again (here, in this process) resumes: every scene is done.
    _rerun_resumes("scans", scans, local, ("prepare all: 2 scenes: 0 done, 2 already done",
                                           "superpoints: 2 scenes: 0 done, 2 already done",
                                           "resuming at the end",
                                           "predict: 2 scenes: 0 done, 2 already done"))


@pytest.fixture(scope="module")
def nusc(nuscenes_job, s3_server, tmp_path_factory, vits14):
    """nuScenes v1.0-mini in its release layout (json tables, LiDAR sweeps, the six camera
    JPEGs, lidarseg; four keyframes made from the real sample: three mini_train, one
    mini_val) in the bucket, and ``local``: the metrics of the same job on its local copy
    (conftest's nuscenes_job, run once for test_jobs.py too)."""
    tmp = tmp_path_factory.mktemp("nuscenes_s3")
    base = f"s3://{s3_server['bucket']}/nusc-{uuid.uuid4().hex[:8]}"
    _upload(nuscenes_job["root"], f"{base}/nuscenes")
    # The local run's arguments (the job tests' one epoch per phase, no view pages: the scans
    # job's test has them); its weights' twin (the same random ViT-S/14) in the bucket.
    return {"tmp": tmp, "base": base, "common": nuscenes_job["common"],
            "local": nuscenes_job["metrics"],
            "s3": ["--root", f"{base}/nuscenes", "--out", f"{base}/out", "--weights",
                   vits14["uri"]]}


@pytest.mark.ray
@pytest.mark.slow
def test_nuscenes_mini_job_on_s3_through_ray_job_submit_matches_local_and_resumes(
        nusc, s3_server, ray_dashboard, monkeypatch):
    """The nuScenes job with its dataset, output and weights in the bucket, as a Ray job:
    the tables, sweeps, lidarseg and camera images read from the bucket give the metrics of
    the same job on local paths; its rerun finds every scene done."""
    monkeypatch.setenv("LOGOSP_TORCH_THREADS", "1")  # as in the scans job's test
    local, m, out_uri = _local_then_on_s3("nuscenes", nusc, s3_server, ray_dashboard)
    assert local["n_train_scenes"] == 3 and local["n_eval_scenes"] == 1
    assert json.loads((out_uri / "failures.json").read_text()) == []
    have = {str(p.relative_to(out_uri)) for p, _ in out_uri.walk_files()}
    for f in (f"{m['run']}/checkpoint.pt", "store/scenes/tok0103/scene.json",
              "store/scenes/tok0061/scene.json"):
        assert f in have, (f, sorted(have))

    _rerun_resumes("nuscenes", nusc, local, ("prepare train: 3 scenes: 0 done, 3 already done",
                                             "prepare val: 1 scenes: 0 done, 1 already done",
                                             "features: 3 scenes: 0 done, 3 already done",
                                             "superpoints: 3 scenes: 0 done, 3 already done",
                                             "resuming at the end"))


@pytest.mark.parametrize("case", ["bucket", "credentials", "endpoint"])
def test_bad_bucket_credentials_or_endpoint_exit_2_before_any_work(
        scans, s3_server, monkeypatch, case):
    args = list(scans["s3"])
    args[3] = f"{scans['base']}/bad-{case}"
    if case == "bucket":
        args[3] = "s3://no-such-bucket/out"
        want = "--out s3://no-such-bucket/out: bucket 'no-such-bucket' does not exist"
    elif case == "credentials":
        monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "wrong")
        want = f"--root {scans['base']}/scans: the server refused the credentials"
    else:
        monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
        want = f"--root {scans['base']}/scans: cannot reach the endpoint http://127.0.0.1:9"
    rc, out, err = _job_here([*args, "--workers", 0, *scans["common"]])
    assert rc == 2 and want in err and len(err.strip().splitlines()) == 1, err
    assert "prepare" not in out  # refused before any stage
    monkeypatch.undo()
    assert not fs.as_path(args[3]).exists()  # nothing written
