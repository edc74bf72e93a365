"""Benchmark ``logosp prepare``: 1 Ray worker (baseline) vs N (candidate, default 2) on copies
of the real ScanNet sample written in the raw release layout.

Each scene is the real 81k-vertex mesh with segments and aggregation, plus ``--frames``
posed 1296x968 JPEG frames with 640x480 depth PNGs (the sample's 3 frames repeated), read at
``--frame-stride 1``, i.e. the per-scene work of a real ScanNet scene at the authors' stride
of 20 over a ~1,000-frame ``.sens`` export (there ~50-100 frames).

Usage::

    python benchmarks/prepare.py [--scenes 6] [--frames 12] [--workers 2]

Prints one JSON line: ``{"case", "n", "baseline_s", "candidate_s", "ratio", ...}``; the
shards of both runs are compared byte for byte (``identical``). Both runs use the same Ray
session, after a warm-up that starts the worker processes. Uses ``$RAY_ADDRESS`` when set,
else a local Ray with ``--workers`` CPUs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("LOGOSP_NO_PROGRESS", "1")

from logosp.testing.layouts import scannet_sample_to_raw
from logosp.data.readers import get_reader
from logosp.distributed import init_ray
from logosp.distributed.prepare import prepare_dataset


def _shards(store: Path) -> dict:
    return {str(p.relative_to(store)): p.read_bytes()
            for p in sorted((store / "scenes").rglob("*")) if p.is_file()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "scannet"))
    args = ap.parse_args(argv)
    data = Path(args.data)
    if not (data / "scene0000_00" / "vert.npy").is_file():
        print(json.dumps({"case": "prepare_scannet_raw", "skipped": f"no sample at {data}"}))
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="logosp_bench_prepare_"))
    try:
        ids = [f"scene{i:04d}_00" for i in range(args.scenes)]
        t0 = time.perf_counter()
        scannet_sample_to_raw(data / "scene0000_00", data / "scannetv2-labels.combined.tsv",
                              tmp / "raw", ids, n_frames=args.frames)
        setup_s = time.perf_counter() - t0
        reader = get_reader("scannet", tmp / "raw", "raw", frame_stride=1)
        init_ray(num_cpus=args.workers)
        # Warm-up: start the worker processes and import logosp in them.
        prepare_dataset(reader, tmp / "warm", num_workers=args.workers,
                        scene_ids=ids[:args.workers])
        shutil.rmtree(tmp / "warm")
        times = {}
        for name, workers in (("baseline", 1), ("candidate", args.workers)):
            t = time.perf_counter()
            s = prepare_dataset(reader, tmp / name, num_workers=workers)
            times[name] = time.perf_counter() - t
            if s["n_failed"]:
                raise RuntimeError(f"prepare failed: {s['failed']}")
        identical = _shards(tmp / "baseline") == _shards(tmp / "candidate")
        print(json.dumps({
            "case": "prepare_scannet_raw", "n": args.scenes, "frames_per_scene": args.frames,
            "workers": args.workers, "baseline_s": round(times["baseline"], 3),
            "candidate_s": round(times["candidate"], 3),
            "ratio": round(times["baseline"] / times["candidate"], 3),
            "identical": identical, "setup_s": round(setup_s, 3), "cpus": os.cpu_count(),
            "load_average_1min": round(os.getloadavg()[0], 2)}))
        return 0 if identical else 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
