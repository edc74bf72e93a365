"""The checkpoint files of logosp.utils.spill: arrays out of a nested state into one .npz
and back, bit for bit, without pickle; a damaged or missing file named in the error."""

import enum
import os
import pickle

import numpy as np
import pytest
import scipy.sparse as sp

from logosp.exceptions import CheckpointLostError, LogospError
from logosp.utils.spill import SpilledArray, SpilledState, spill, unspill


class _Key(enum.Enum):
    U = "U"


def _state():
    rng = np.random.default_rng(0)
    m = sp.random(40, 30, density=0.2, format="csr", random_state=1)
    m.indices, m.indptr = m.indices.astype(np.int64), m.indptr.astype(np.int64)
    return {"index": 1, "dtype": np.dtype("float64"), "name": "ivf", "none": None,
            "orig": np.arange(40, dtype=np.int64), "F": rng.standard_normal((40, 3)).astype(
                np.float32), "basis": {_Key.U: rng.standard_normal((40, 2))},
            "plan": {0: np.zeros(5, np.uint8), 17: np.ones(3, np.uint8)},
            "graph": m, "graph_c": sp.csc_array(m), "empty": np.zeros((0, 4)),
            "pairs": [(1, np.array([2.5])), (2, None)], "scalar": np.float32(3.0)}


def _same(a, b):
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
        assert b.flags.writeable
    elif sp.issparse(a):
        assert type(a) is type(b) and a.shape == b.shape
        for part in ("data", "indices", "indptr"):
            _same(getattr(a, part), getattr(b, part))
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    else:
        assert a == b and type(a) is type(b)


def test_spill_round_trip_keeps_every_array_bit_for_bit(tmp_path):
    st = _state()
    path = tmp_path / "fit" / "block1-0001.npz"
    out = spill(st, path)
    assert isinstance(out, SpilledState) and out.path == str(path) and path.exists()
    # the arrays are in the file, markers in the tree: what goes to the object store is small
    assert isinstance(out.tree["F"], SpilledArray) and isinstance(out.tree["plan"][17],
                                                                  SpilledArray)
    assert len(pickle.dumps(out)) < 4000 < out.nbytes
    assert out.nbytes == sum(a.nbytes for a in (st["orig"], st["F"], st["basis"][_Key.U],
                                                st["plan"][0], st["plan"][17], st["empty"],
                                                st["pairs"][0][1])) + sum(
        getattr(st[m], p).nbytes for m in ("graph", "graph_c")
        for p in ("data", "indices", "indptr"))
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left
    _same(st, unspill(out))
    assert unspill(st) is st  # a state kept whole is given back as it is


def test_spill_files_hold_no_pickle(tmp_path):
    out = spill(_state(), tmp_path / "s.npz")
    with np.load(out.path, allow_pickle=False) as z:  # loads: nothing in it needs pickle
        assert len(z.files) == 13  # 7 arrays, the parts of 2 sparse matrices


@pytest.mark.parametrize("damage", ["missing", "truncated", "garbage", "other_file"])
def test_unspill_names_a_lost_or_damaged_checkpoint(tmp_path, damage):
    out = spill(_state(), tmp_path / "block0-0003.npz")
    if damage == "missing":
        os.remove(out.path)
        msg = r"no such file"
    elif damage == "truncated":
        data = open(out.path, "rb").read()
        open(out.path, "wb").write(data[: len(data) // 2])
        msg = r"not a readable \.npz|unreadable"
    elif damage == "garbage":
        open(out.path, "wb").write(b"not a zip at all" * 100)
        msg = r"not a readable \.npz"
    else:  # another state's file under this name: shapes differ
        spill({"x": np.zeros(7), "y": np.zeros(2)}, out.path)
        msg = r"array a0 is <f8\(7,\), <i8\(40,\) was written|array a\d+ unreadable"
    with pytest.raises(CheckpointLostError, match=msg) as got:
        unspill(out)
    assert out.path in str(got.value) and isinstance(got.value, LogospError)
