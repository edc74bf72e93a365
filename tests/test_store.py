import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from logosp.data import Frame, Scene
from logosp.data.store import SceneStore
from logosp.exceptions import CorruptFileError, InputError


def make_scene(name="room", n=50, seed=0, frames=2):
    rng = np.random.default_rng(seed)
    fr = []
    for i in range(frames):
        fr.append(Frame(rng.integers(0, 255, (6, 8, 3), dtype=np.uint8),
                        np.array([[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]), np.eye(4),
                        depth=rng.random((3, 4)).astype(np.float32) if i == 0 else None,
                        name=f"f{i}"))
    return Scene(name, rng.random((n, 3)), rng.integers(0, 255, (n, 3), dtype=np.uint8),
                 labels=rng.integers(-1, 3, n), normals=rng.random((n, 3)), frames=fr,
                 class_names=("a", "b", "c"))


def test_roundtrip(tmp_path):
    store = SceneStore(tmp_path / "st")
    s = make_scene()
    store.write(s)
    assert store.names() == ["room"] and store.has("room") and "room" in store
    back = store.load("room")
    np.testing.assert_array_equal(back.xyz, s.xyz)
    np.testing.assert_array_equal(back.rgb, s.rgb)
    np.testing.assert_array_equal(back.labels, s.labels)
    np.testing.assert_array_equal(back.normals, s.normals)
    assert back.class_names == ("a", "b", "c") and back.num_classes == 3
    assert len(back.frames) == 2
    np.testing.assert_array_equal(back.frames[0].image, s.frames[0].image)
    np.testing.assert_array_equal(back.frames[0].depth, s.frames[0].depth)
    assert back.frames[1].depth is None and back.frames[1].name == "f1"
    np.testing.assert_array_equal(back.frames[1].intrinsics, s.frames[1].intrinsics)
    assert store.load("room", frames=False).frames == []
    man = store.write_manifest()
    assert man["n_scenes"] == 1 and man["n_points"] == 50
    assert (tmp_path / "st" / "manifest.json").is_file()


def test_shards_are_byte_identical(tmp_path):
    a, b = SceneStore(tmp_path / "a"), SceneStore(tmp_path / "b")
    a.write(make_scene())
    b.write(make_scene())
    for shard in ("points.parquet", "frames.parquet", "scene.json"):
        assert (tmp_path / "a/scenes/room" / shard).read_bytes() == \
            (tmp_path / "b/scenes/room" / shard).read_bytes()


def test_arrays_meta_and_resume(tmp_path):
    store = SceneStore(tmp_path)
    store.write(make_scene())
    feats = np.random.default_rng(1).random((50, 7)).astype(np.float16)
    store.write_array("room", "features", feats, meta={"encoder": "x", "dim": 7})
    assert store.has_array("room", "features")
    assert store.has_array("room", "features", {"dim": 7, "encoder": "x"})
    assert not store.has_array("room", "features", {"encoder": "y", "dim": 7})
    assert not store.has_array("room", "superpoints")
    np.testing.assert_array_equal(store.load_array("room", "features"), feats)
    assert store.array_shape("room", "features") == ((50, 7), np.dtype(np.float16))
    ids = np.arange(50, dtype=np.int64)
    store.write_array("room", "superpoints", ids)
    np.testing.assert_array_equal(store.load_array("room", "superpoints"), ids)
    lazy, names = store.dask_array("features")
    assert names == ["room"] and lazy.shape == (50, 7)
    np.testing.assert_array_equal(lazy.compute(), feats)
    # Rewriting the scene drops arrays that described the old points.
    store.write(make_scene(seed=3))
    assert not store.has_array("room", "features")


def test_array_errors(tmp_path):
    store = SceneStore(tmp_path)
    with pytest.raises(InputError, match="not in the store"):
        store.write_array("nope", "features", np.zeros((3, 2)))
    store.write(make_scene())
    with pytest.raises(InputError, match="must be an identifier"):
        store.write_array("room", "points", np.zeros(3))
    with pytest.raises(InputError, match="non-empty"):
        store.write_array("room", "x", np.zeros((0, 2)))


def test_truncated_shard_is_named(tmp_path):
    store = SceneStore(tmp_path)
    store.write(make_scene())
    shard = tmp_path / "scenes/room/points.parquet"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptFileError, match=r"points\.parquet.*truncated"):
        store.load("room")
    # Same size but garbage bytes: the Parquet reader's error is wrapped with the file name.
    shard.write_bytes(b"\0" * len(data))
    with pytest.raises(CorruptFileError, match=r"points\.parquet"):
        store.load("room")


def test_shards_are_read_without_arrows_thread_pools(tmp_path):
    # A process that has started Arrow's thread pools aborts now and then as it exits
    # (apache/arrow#34314): `logosp export` exited -6 after printing its error in one CI
    # run. A child process reads a scene and an array, then lists its threads.
    store = SceneStore(tmp_path)
    store.write(make_scene())
    store.write_array("room", "features", np.ones((50, 2), np.float32))
    code = (
        "import os, sys\n"
        "from logosp.data.store import SceneStore\n"
        "def threads():\n"
        "    return sorted(open(f'/proc/self/task/{t}/comm').read().strip()\n"
        "                  for t in os.listdir('/proc/self/task'))\n"
        "import pyarrow.parquet\n"
        "before = threads()\n"
        "s = SceneStore(sys.argv[1], create=False)\n"
        "s.load('room'); s.load_array('room', 'features')\n"
        "print(before, threads())\n")
    if not os.path.isdir("/proc/self/task"):
        pytest.skip("no /proc/self/task to list a process's threads on this system")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                         text=True, check=True).stdout.strip()
    before, after = out.split("] [")
    assert before + "]" == "[" + after, out  # no thread started by the reads


def test_corrupt_array_counts_as_missing(tmp_path):
    store = SceneStore(tmp_path)
    store.write(make_scene())
    store.write_array("room", "features", np.ones((50, 2), np.float32))
    p = tmp_path / "scenes/room/features.parquet"
    p.write_bytes(p.read_bytes()[:40])
    assert not store.has_array("room", "features")
    with pytest.raises(CorruptFileError, match="features.parquet"):
        store.load_array("room", "features")


def test_missing_scene_and_store(tmp_path):
    store = SceneStore(tmp_path / "s")
    with pytest.raises(CorruptFileError, match="not in the store"):
        store.load("ghost")
    with pytest.raises(CorruptFileError, match="no scene store"):
        SceneStore(tmp_path / "nothing", create=False)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad/store.json").write_text("{not json")
    with pytest.raises(CorruptFileError, match="store.json"):
        SceneStore(tmp_path / "bad")


def _slow_writer(root, started):
    import pyarrow.parquet as pq

    real = pq.write_table

    def slow(*a, **k):
        real(*a, **k)
        started.set()
        time.sleep(60)

    pq.write_table = slow
    SceneStore(root).write(make_scene())


def test_killed_write_leaves_no_scene(tmp_path):
    """A writer killed mid-scene leaves nothing has() or names() accepts; a rerun finishes."""
    ctx = mp.get_context("fork")
    started = ctx.Event()
    proc = ctx.Process(target=_slow_writer, args=(str(tmp_path), started))
    proc.start()
    assert started.wait(30), "writer did not start"
    os.kill(proc.pid, signal.SIGKILL)
    proc.join()
    store = SceneStore(tmp_path)
    assert not store.has("room") and store.names() == []
    assert not (tmp_path / "scenes/room/points.parquet").exists()  # only a temp file, if any
    store.write(make_scene())
    assert store.names() == ["room"]
    assert not list((tmp_path / "scenes/room").glob("*.tmp"))


def test_set_attrs(tmp_path):
    store = SceneStore(tmp_path)
    store.set_attrs(dataset="demo", class_names=["a", "b"])
    assert SceneStore(tmp_path).attrs == {"dataset": "demo", "class_names": ["a", "b"]}
