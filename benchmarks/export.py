"""Benchmark ``logosp export``: points per second written in each format.

For each format, ``--scenes`` scenes of ``--points`` random points (nuScenes: sweeps written in
the v1.0 release layout and prepared into a store, as the export needs the LiDAR tokens; the
others: scenes written straight into a store) get random cluster ids and are exported with
:func:`logosp.evaluation.submission.export_split`, best of ``--repeat`` runs after one
warm-up. The baseline is ``np.save`` of the same int64 labels (the cheapest per-scene file).

Usage::

    python benchmarks/export.py [--scenes 4] [--points 200000] [--repeat 2]

Prints one JSON line per format: ``{"case", "n", "baseline_s", "candidate_s", "ratio",
"points_per_s"}`` (``ratio`` = candidate / baseline).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("LOGOSP_NO_PROGRESS", "1")

from logosp.data.classes import NUSCENES_CLASSES, SCANNET_CLASSES, SEMANTICKITTI_CLASSES
from logosp.data.readers import get_reader
from logosp.data.scene import Scene
from logosp.data.store import SceneStore
from logosp.distributed.prepare import prepare_dataset
from logosp.evaluation.matching import Matching
from logosp.evaluation.submission import export_split
from logosp.testing.layouts import write_nuscenes_raw

CLASSES = {"nuscenes": NUSCENES_CLASSES, "semantickitti": SEMANTICKITTI_CLASSES,
           "scannet": SCANNET_CLASSES, "parquet": SCANNET_CLASSES}


def _nuscenes_store(base: Path, n_scenes: int, n_points: int, rng):
    samples = [{"token": f"tok{i}", "scene": f"scene-{i:04d}", "timestamp": 1000 + i,
                "lidar_name": f"tok{i}.pcd.bin",
                "points": (rng.random((n_points, 5)) * 40 - 20).astype(np.float32),
                "lidarseg": rng.integers(1, 32, n_points).astype(np.uint8),
                "lidar2ego": np.eye(4), "ego2global": np.eye(4), "cams": {}}
               for i in range(n_scenes)]
    write_nuscenes_raw(base / "nus", "v1.0-trainval", samples)
    reader = get_reader("nuscenes", base / "nus", "raw", load_frames=False)
    prepare_dataset(reader, base / "nus_store", use_ray=False)
    return SceneStore(base / "nus_store", create=False), reader


def _plain_store(path: Path, names, n_points: int, class_names, rng) -> SceneStore:
    store = SceneStore(path)
    for n in names:
        store.write(Scene(name=n, xyz=rng.random((n_points, 3), dtype=np.float32) * 10,
                          rgb=rng.integers(0, 255, (n_points, 3), dtype=np.uint8),
                          labels=None, class_names=class_names))
    return store


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--points", type=int, default=200_000)
    p.add_argument("--repeat", type=int, default=2)
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        nus_store, nus_reader = _nuscenes_store(base, args.scenes, args.points, rng)
        kitti = [f"08_{i:06d}" for i in range(args.scenes)]
        scannet = [f"scene{i:04d}_00" for i in range(args.scenes)]
        stores = {"nuscenes": (nus_store, nus_store.names(), nus_reader),
                  "semantickitti": (_plain_store(base / "kitti", kitti, args.points,
                                                 SEMANTICKITTI_CLASSES, rng), kitti, None),
                  "scannet": (_plain_store(base / "scannet", scannet, args.points,
                                           SCANNET_CLASSES, rng), scannet, None)}
        stores["parquet"] = stores["scannet"]
        for fmt, (store, names, reader) in stores.items():
            k = len(CLASSES[fmt])
            pred = base / f"pred_{fmt}"
            pred.mkdir()
            for n in names:
                np.save(pred / f"{n}.npy", rng.integers(0, k, store.info(n)["n_points"]))
            matching = Matching(classes=tuple(range(k)), class_names=CLASSES[fmt],
                                rules=("hungarian",) * k, split="val", scenes=tuple(names),
                                checkpoint="")
            base_s, cand_s = [], []
            for r in range(args.repeat + 1):  # run 0 warms the caches up
                t = time.perf_counter()
                for n in names:
                    np.save(base / f"baseline_{n}.npy", np.load(pred / f"{n}.npy"))
                b = time.perf_counter() - t
                t = time.perf_counter()
                s = export_split(pred, matching, fmt, base / f"out_{fmt}_{r}", store=store,
                                 names=names, split="val", reader=reader, show_progress=False)
                c = time.perf_counter() - t
                if r:
                    base_s.append(b)
                    cand_s.append(c)
            n_points = s["n_points"]
            print(json.dumps({"case": fmt, "n": n_points, "baseline_s": round(min(base_s), 4),
                              "candidate_s": round(min(cand_s), 4),
                              "ratio": round(min(cand_s) / min(base_s), 2),
                              "points_per_s": round(n_points / min(cand_s))}), flush=True)


if __name__ == "__main__":
    main()
