"""How often a process that read a scene store's Parquet shard aborts as it exits.

A process that has started Arrow's thread pools (``pq.read_table``) and then exits aborts
now and then with "terminate called without an active exception" (SIGABRT, exit status
-6; apache/arrow#34314), after its work is done. Stop 44's CI lost one ``logosp export``
exit status that way. ``logosp.data.store`` therefore decodes shards on the calling
thread. This script measures the abort rate of each way of reading. Each child process
imports pyarrow, reads one shard of a store written here, and exits. Two children run at
a time, beside a busy process, as on the 2-core CI machine::

    python benchmarks/arrow_exit.py --runs 400

It prints one JSON line per way of reading as it ends: the runs and the aborted exits.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

_CHILD = """
import sys
import pyarrow as pa
import pyarrow.parquet as pq

path, way = sys.argv[1], sys.argv[2]
with open(path, "rb") as fh:
    if way == "read_table_of_the_file":
        pq.read_table(fh)
    elif way == "read_table_of_the_bytes":
        pq.read_table(pa.BufferReader(fh.read()))
    elif way == "store":  # what logosp.data.store does
        from logosp.data.store import _parse_table
        _parse_table(path, fh.read())
"""

WAYS = ("read_table_of_the_file", "read_table_of_the_bytes", "store")


def _shard(folder: Path) -> Path:
    from logosp.data.scene import Scene
    from logosp.data.store import SceneStore

    rng = np.random.default_rng(0)
    store = SceneStore(folder / "store")
    n = 20_000
    store.write(Scene(name="a", xyz=rng.random((n, 3), dtype=np.float32),
                      rgb=rng.integers(0, 255, (n, 3), dtype=np.uint8),
                      labels=rng.integers(0, 20, n), class_names=tuple("abcdefghijklmnopqrst")))
    return folder / "store" / "scenes" / "a" / "points.parquet"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=400, help="child processes per way (even)")
    p.add_argument("--ways", default=",".join(WAYS), help=f"of {', '.join(WAYS)}")
    a = p.parse_args()
    pairs = max(1, a.runs // 2)
    # a SIGTERM (timeout) ends the busy process too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    with tempfile.TemporaryDirectory() as tmp:
        shard = _shard(Path(tmp))
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            for way in a.ways.split(","):
                aborted = 0
                for _ in range(pairs):
                    kids = [subprocess.Popen([sys.executable, "-c", _CHILD, str(shard), way],
                                             stderr=subprocess.DEVNULL) for _ in range(2)]
                    aborted += sum(k.wait() != 0 for k in kids)
                print(json.dumps({"way": way, "runs": 2 * pairs, "aborted": aborted,
                                  "cpus": os.cpu_count()}), flush=True)
        finally:
            busy.kill()


if __name__ == "__main__":
    main()
