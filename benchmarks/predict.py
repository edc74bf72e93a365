"""``logosp predict`` on 1 vs 2 Ray workers on the demo's rooms, measured in one run.

A briefly trained demo network (the demo's widths 16/32/64/128; trained by ``jobs/demo.py``
in a process of its own) segments the same rooms of its store twice, with one Ray task in flight and with two, into fresh folders (the store is
not written). One warm-up run first starts the Ray workers (torch imported, the network
loaded once per worker process), so both timings are of warm workers. The labels of the two
runs must be equal. Prints one JSON line per run and a summary with the ratio.

    python benchmarks/predict.py [--scenes 8] [--points 20000] [--address HOST:PORT]

The runs use a Ray instance of their own (2 CPUs, started here), so tasks of other jobs on a
shared cluster never hold the CPUs they wait for; ``--address`` measures on a cluster instead.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import ray  # noqa: E402

from logosp.cli import main as logosp_main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: A few steps of training: the network's weights do not change what inference costs.
_TRAIN = ["distill.epochs=1", "growing.rounds=1", "growing.epochs_per_round=1",
          "segment.epochs=1", "grouper.n_groups=12"]


def _train(out: Path, n_scenes: int, n_points: int) -> Path:
    """The demo trained briefly (``jobs/demo.py``, no Ray); returns its checkpoint."""
    cmd = [sys.executable, str(REPO / "jobs" / "demo.py"), "--out", str(out), "--scenes",
           str(n_scenes), "--val-scenes", "2", "--points", str(n_points), "--frames", "4",
           "--image-size", "60x80", "--workers", "0", "--train-workers", "0", "--views", "0",
           *sum((["--set", o] for o in _TRAIN), [])]
    env = {**os.environ, "LOGOSP_NO_PROGRESS": "1"}
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    return Path(json.loads((out / "metrics.json").read_text())["run_dir"]) / "checkpoint.pt"


def _predict(checkpoint: Path, store: Path, out: Path, workers: int) -> float:
    """Seconds of one ``logosp predict`` (its output kept quiet)."""
    args = ["predict", str(checkpoint), "--store", str(store), "--out", str(out), "--workers",
            str(workers), "--no-store", "--no-ply", "--device", "cpu"]
    t = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc = logosp_main(args)
    if rc != 0:
        raise SystemExit(f"logosp {' '.join(args)}: exit status {rc}")
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=8, help="demo rooms (default 8)")
    ap.add_argument("--points", type=int, default=20000, help="points per room")
    ap.add_argument("--out", default="/tmp/logosp_bench_predict")
    ap.add_argument("--address", default=None,
                    help="a Ray cluster to measure on (default: an instance of 2 CPUs of "
                         "this run's own)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    checkpoint, store = _train(out / "run", args.scenes, args.points), out / "run" / "store"
    if args.address:
        ray.init(address=args.address)
    else:
        ray.init(address="local", num_cpus=2, include_dashboard=False)
    _predict(checkpoint, store, out / "warmup", 2)
    secs, labels = {}, {}
    for workers in (1, 2):
        dest = out / f"w{workers}_{time.time_ns()}"
        secs[workers] = _predict(checkpoint, store, dest, workers)
        labels[workers] = {p.stem: np.load(p) for p in sorted(dest.glob("*.npy"))}
        n_points = int(sum(a.shape[0] for a in labels[workers].values()))
        print(json.dumps({"case": f"predict_{workers}_ray_workers", "workers": workers,
                          "n_scenes": len(labels[workers]), "n_points": n_points,
                          "seconds": round(secs[workers], 3),
                          "points_per_s": round(n_points / secs[workers])}), flush=True)
    same = labels[1].keys() == labels[2].keys() and all(
        np.array_equal(labels[1][k], labels[2][k]) for k in labels[1])
    print(json.dumps({"case": "predict_ray_workers", "n": len(labels[1]),
                      "baseline_s": round(secs[1], 3), "candidate_s": round(secs[2], 3),
                      "ratio": round(secs[1] / secs[2], 3), "labels_equal": bool(same)}))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
