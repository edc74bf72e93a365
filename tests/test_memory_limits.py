"""Allocations that cannot fit are refused before they are made, naming the setting to
change (instead of the kernel's OOM killer ending the process with no message).

``LOGOSP_MEMORY_LIMIT`` caps the memory logosp believes it has, so these tests simulate a
small machine without allocating anything large.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from logosp.exceptions import LogospError, MemoryLimitError
from logosp.grouping import GFTGrouper
from logosp.utils.memory import available_memory, check_memory, format_bytes


@contextlib.contextmanager
def _peak_traced():
    """Trace Python and numpy allocations in the block; yield a dict whose ``"bytes"`` is
    set to the peak traced above the start when the block ends (numpy reports its data
    buffers to tracemalloc, so an array allocated before a refusal shows in the peak)."""
    out = {}
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        yield out
    finally:
        out["bytes"] = tracemalloc.get_traced_memory()[1] - base
        tracemalloc.stop()


def test_available_memory_reads_the_machine_and_the_cap(monkeypatch):
    monkeypatch.delenv("LOGOSP_MEMORY_LIMIT", raising=False)
    free = available_memory()
    # Any machine that runs the suite has far more than 64 MiB free, so a cap below that is
    # what available_memory() must return exactly: an ignored cap returns the machine's.
    assert free is not None and free > 64 << 20
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "1.5M")
    assert available_memory() == int(1.5 * (1 << 20))
    # A cap above the machine's memory changes nothing: the machine's figure is returned.
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "1024T")
    assert 64 << 20 < available_memory() < 1 << 50
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "12M")
    assert available_memory() == 12 << 20
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "lots")
    with pytest.raises(MemoryLimitError, match="LOGOSP_MEMORY_LIMIT"):
        available_memory()


def test_check_memory_message(monkeypatch):
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "1G")
    check_memory(100 << 20, what="x", fix="y")
    # Refused by the cap alone: 200 MiB fits any machine that runs the suite.
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "100M")
    with pytest.raises(MemoryLimitError, match="only 100.0 MiB"):
        check_memory(200 << 20, what="x", fix="y")
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "1G")
    with pytest.raises(MemoryLimitError) as err:
        check_memory(5 << 30, what="the thing (10 x 10)", fix="lower thing_size")
    msg = str(err.value)
    assert msg == ("the thing (10 x 10) needs 5.0 GiB, but only 1.0 GiB of memory is available; "
                   "lower thing_size")
    assert isinstance(err.value, MemoryError) and isinstance(err.value, LogospError)
    assert format_bytes(1536) == "1.5 KiB"


def test_superpoint_table_refuses_before_stacking(monkeypatch):
    from logosp.grouping import build_superpoint_table

    rng = np.random.default_rng(0)
    per_scene = [(rng.standard_normal((500, 384)).astype(np.float32), np.ones(500, np.int64),
                  np.full(500, 10, np.int64)) for _ in range(4)]
    # 2000 x 384 float32 = 2.9 MiB to stack; pretend 2 MiB are free.
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "2M")
    with _peak_traced() as peak, pytest.raises(
            MemoryLimitError, match=r"2000 x 384 float32 superpoint feature table.*"
                                    r"DistributedGFTGrouper"):
        build_superpoint_table(per_scene, [f"s{i}" for i in range(4)])
    # Refused before stacking. The per-scene row selections (copies as large as the table
    # in all, since every superpoint here has a feature) come before the check; the table
    # itself, on top of them, must not have been allocated.
    table_bytes = 2000 * 384 * 4
    assert peak["bytes"] < 1.5 * table_bytes, peak
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "64M")
    assert len(build_superpoint_table(per_scene, [f"s{i}" for i in range(4)])) == 2000


def test_dense_grouper_refuses_before_allocating(monkeypatch):
    rng = np.random.default_rng(0)
    X = rng.standard_normal((1200, 16))
    # 3 x 1200^2 x 8 bytes = 33 MiB needed; pretend 16 MiB are free.
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "16M")
    g = GFTGrouper(n_classes=4, n_groups=8, random_state=0)
    with _peak_traced() as peak, pytest.raises(
            MemoryLimitError, match=r"1200 x 1200 float64.*grouper\.max_graph_size") as e:
        g.fit(X)
    assert "--grouper sparse" in str(e.value)
    # Refused before allocating: not even one 11 MiB 1200 x 1200 float64 matrix was made.
    assert peak["bytes"] < 4 << 20, peak
    # Under a cap the graph fits in, the same fit runs: the refusal above is the cap's.
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "64M")
    assert GFTGrouper(n_classes=4, n_groups=8, random_state=0).fit(X).labels_.shape == (1200,)
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "16M")
    # The fix the message names works: a subsampled graph fits.
    g = GFTGrouper(n_classes=4, n_groups=8, random_state=0, max_graph_size=400).fit(X)
    assert g.labels_.shape == (1200,)
    # The kNN path allocates no S x S matrix and is not refused.
    GFTGrouper(n_classes=4, n_groups=8, affinity="knn", random_state=0).fit(X)


def test_refused_in_a_subprocess_not_killed(tmp_path):
    """A process over the limit ends with the error, not an OOM kill (SIGKILL, no message)."""
    script = tmp_path / "run.py"
    script.write_text(
        "import numpy as np\n"
        "from logosp.grouping import GFTGrouper\n"
        "GFTGrouper(n_classes=4, n_groups=8).fit(np.random.default_rng(0).random((1200, 8)))\n")
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         env={**os.environ, "LOGOSP_MEMORY_LIMIT": "16M"}, timeout=120)
    assert res.returncode == 1 and "MemoryLimitError" in res.stderr
    assert "grouper.max_graph_size" in res.stderr


def test_distillation_targets_checked_from_shard_footers(tmp_path, monkeypatch):
    from logosp.data import Scene
    from logosp.data.store import SceneStore
    from logosp.training.phase import load_distill_items

    store = SceneStore(tmp_path / "s")
    for i in range(2):
        store.write(Scene(f"r{i}", np.zeros((500, 3)), np.zeros((500, 3), np.uint8)))
        store.write_array(f"r{i}", "features", np.zeros((500, 64), np.float16))
        store.write_array(f"r{i}", "feature_mask", np.ones(500, bool))
    assert len(load_distill_items(store, ["r0", "r1"])) == 2
    monkeypatch.setenv("LOGOSP_MEMORY_LIMIT", "100K")  # 2 x 500 x 64 x 2 bytes = 125 KiB
    with pytest.raises(MemoryLimitError, match="distillation targets of 2 scenes"):
        load_distill_items(store, ["r0", "r1"])
