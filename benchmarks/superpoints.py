"""Benchmark the superpoint methods and their Ray sharding.

Prints one JSON line per case:

- ``{"case": "seconds_per_million/<method>", "n": points, "seconds": ..., "sec_per_million": ...}``
  for every method, on the real ScanNet / SemanticKITTI samples when ``../shared/data`` is there,
  else on synthetic rooms;
- ``{"case": "ray_2_workers_vs_1", "n": scenes, "baseline_s": 1 worker, "candidate_s": 2 workers,
  "ratio": baseline / candidate}`` over a batch of demo rooms (``logosp.data.synthetic``), both
  measured in this run after one warm-up.

With ``--purity`` it prints instead, for the real ScanNet sample, the count / purity (NYU40)
/ paper-style purity mIoU (20 classes) / seconds of every indoor setting below, one JSON line
each: the authors' values, the finer cut merged back to a target count
(:func:`logosp.superpoints.merge_adjacent`), and Felzenszwalb at 5 and 2 cm.

Usage::

    python benchmarks/superpoints.py [n_scenes=8] [n_points=60000] [repeats=1]
    python benchmarks/superpoints.py --purity
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("LOGOSP_NO_PROGRESS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DATA = REPO.parent / "shared" / "data"

import logosp.superpoints as S
from logosp.data.store import SceneStore
from logosp.data.synthetic import make_dataset
from logosp.distributed.superpoints import build_superpoints


def _clouds():
    scan = DATA / "scannet" / "scene0000_00" / "vert.npy"
    kitti = DATA / "semantickitti" / "sequences" / "08" / "000700_points.npy"
    if scan.is_file():
        v = np.load(scan)
        indoor = ("scannet/scene0000_00", v[:, :3], v[:, 3:])
    else:
        room = make_dataset(1, seed=0, n_points=80000, n_frames=1, image_size=(24, 32),
                            show_progress=False)[0]
        indoor = ("synthetic room", room.xyz, room.rgb)
    if kitti.is_file():
        outdoor = ("semantickitti/08/000700", np.load(kitti), None)
    else:
        rng = np.random.default_rng(0)
        g = np.c_[rng.uniform(-30, 30, (60000, 2)), rng.normal(-1.7, 0.03, 60000)]
        outdoor = ("synthetic street", np.r_[g, rng.uniform(-10, 10, (20000, 3))], None)
    return indoor, outdoor


def _time(fn, repeats):
    fn()  # warm-up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


#: Indoor settings of the ``--purity`` frontier (voxel_size in metres, the rest in voxels).
PURITY_CASES = [
    ("authors (VCCS+RG, seed 10)", {"method": "vccs_region_growing"}),
    *[(f"VCCS+RG seed 5 + colour RG, merged to {n}",
       {"method": "vccs_region_growing", "seed_resolution": 5, "n_refine_iterations": 2,
        "color_threshold": 15, "n_superpoints": n}) for n in (400, 500, 600, 650, 800)],
    ("Felzenszwalb 5 cm, min 30", {"method": "felzenszwalb", "min_size": 30}),
    ("Felzenszwalb 5 cm, min 10", {"method": "felzenszwalb", "min_size": 10}),
    ("Felzenszwalb 2 cm, min 30", {"method": "felzenszwalb", "voxel_size": 0.02,
                                   "normal_radius": 4.0, "min_size": 30}),
]


def purity_frontier():
    from logosp.data.scannet import nyu40_to_scannet20

    d = DATA / "scannet" / "scene0000_00"
    if not (d / "vert.npy").is_file():
        print(json.dumps({"case": "purity", "skipped": f"{d} not present"}))
        return
    v = np.load(d / "vert.npy")
    raw = np.load(d / "sem_label_nyu40.npy").astype(np.int64)
    nyu = np.where(raw == 0, -1, raw)
    bench20 = nyu40_to_scannet20(raw)
    for name, kw in PURITY_CASES:
        kw = {"voxel_size": 0.05, **kw}
        t0 = time.process_time()
        ids = S.compute(v[:, :3], v[:, 3:], **kw)
        cpu = time.process_time() - t0
        st = S.superpoint_stats(ids)
        print(json.dumps({"case": "purity", "setting": name, "params": kw,
                          "n_superpoints": st["n_superpoints"],
                          "coverage": round(st["coverage"], 4),
                          "purity_nyu40": round(S.purity(ids, nyu), 4),
                          "purity_miou_20": round(S.purity_miou(ids, bench20, n_classes=20), 4),
                          "cpu_s": round(cpu, 2)}), flush=True)


def main(argv):
    if "--purity" in argv:
        purity_frontier()
        return
    n_scenes = int(argv[1]) if len(argv) > 1 else 8
    n_points = int(argv[2]) if len(argv) > 2 else 60000
    repeats = int(argv[3]) if len(argv) > 3 else 1
    indoor, outdoor = _clouds()
    cases = [
        ("vccs_region_growing", indoor, {"voxel_size": 0.05}),
        ("felzenszwalb", indoor, {"voxel_size": 0.05}),
        ("ransac_euclidean", outdoor, {"voxel_size": 0.05, "distance_threshold": 0.2}),
    ]
    for method, (name, xyz, rgb), kw in cases:
        sec = _time(lambda xyz=xyz, rgb=rgb, method=method, kw=kw:
                    S.compute(xyz, rgb, method=method, **kw), repeats)
        print(json.dumps({"case": f"seconds_per_million/{method}", "cloud": name,
                          "n": int(xyz.shape[0]), "seconds": round(sec, 4),
                          "sec_per_million": round(sec / xyz.shape[0] * 1e6, 3)}), flush=True)

    from logosp.distributed.scenes import init_ray

    init_ray(num_cpus=2)
    with tempfile.TemporaryDirectory() as tmp:
        store = SceneStore(Path(tmp) / "store")
        for room in make_dataset(n_scenes, seed=0, n_points=n_points, n_frames=1,
                                 image_size=(24, 32), show_progress=False):
            store.write(room)
        names = store.names()

        def run(workers, use_ray=True):
            return build_superpoints(store, num_workers=workers, overwrite=True, names=names,
                                     use_ray=use_ray)

        run(2)  # warm-up: worker processes start and import logosp
        t0 = _time(lambda: run(1, use_ray=False), repeats)
        t1 = _time(lambda: run(1), repeats)
        t2 = _time(lambda: run(2), repeats)
    print(json.dumps({"case": "ray_2_workers_vs_1", "n": n_scenes, "n_points": n_points,
                      "in_process_s": round(t0, 3),
                      "baseline_s": round(t1, 3), "candidate_s": round(t2, 3),
                      "ratio": round(t1 / t2, 3), "cpus": os.cpu_count()}), flush=True)


if __name__ == "__main__":
    main(sys.argv)
