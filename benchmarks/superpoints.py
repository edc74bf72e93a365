"""Benchmark the superpoint methods and their Ray sharding.

Prints one JSON line per case:

- ``{"case": "seconds_per_million/<method>", "n": points, "seconds": ..., "sec_per_million": ...}``
  for every method, on the real ScanNet / SemanticKITTI samples when ``../shared/data`` is there,
  else on synthetic rooms;
- ``{"case": "ray_2_workers_vs_1", "n": scenes, "baseline_s": 1 worker, "candidate_s": 2 workers,
  "ratio": baseline / candidate}`` over a batch of demo rooms (``logosp.data.synthetic``), both
  measured in this run after one warm-up.

With ``--purity`` it prints instead the count-vs-purity frontier of every method on the real
samples in ``../shared/data``, one ``{"case": "purity", ...}`` line per setting: ScanNet
scene0000_00 (purity against NYU40, the paper's purity mIoU on the 20 benchmark classes, purity
against the annotated instances),
SemanticKITTI 08/000700 (purity on the 19 classes; for ``ransac_euclidean`` also the purity of
the non-ground superpoints, the ground superpoint's share of ground classes and the share of
ground-class points it holds) and the nuScenes sweep (no labels: counts), with CPU seconds;
and a ``{"case": "speed", ...}`` line per labelled sample: the default's CPU time over the
authors' values', interleaved, best of three. ``--sensitivity`` prints the purity at the
neighbouring values of every default parameter, one at a time. The tables in
benchmarks/README.md ("Superpoints") come from these two.

Usage::

    python benchmarks/superpoints.py [n_scenes=8] [n_points=60000] [repeats=1]
    python benchmarks/superpoints.py --purity
    python benchmarks/superpoints.py --sensitivity
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import warnings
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


AUTHORS_IN = S.AUTHORS_PARAMS["vccs_region_growing"]
AUTHORS_OUT = S.AUTHORS_PARAMS["ransac_euclidean"]

#: ScanNet settings of the ``--purity`` frontier: (name, compute keyword arguments).
#: voxel_size is in metres, the indoor lengths in voxels.
INDOOR_CASES = [
    ("vccs_region_growing: default (finer cut, merged to 1000)", {}),
    ("vccs_region_growing: authors", AUTHORS_IN),
    *[(f"vccs_region_growing: default, n_superpoints={n}", {"n_superpoints": n})
      for n in (300, 500, 650, 800, 1200, 1500)],
    ("vccs_region_growing: default cut, no merge", {"n_superpoints": None}),
    ("vccs_region_growing: authors' cut, merged to 300", {**AUTHORS_IN, "n_superpoints": 300}),
    ("felzenszwalb: default (min_size 20)", {"method": "felzenszwalb"}),
    *[(f"felzenszwalb: min_size {m}", {"method": "felzenszwalb", "min_size": m})
      for m in (10, 30, 60)],
    ("felzenszwalb: 2 cm voxels, min_size 30", {"method": "felzenszwalb", "voxel_size": 0.02,
                                                "normal_radius": 4.0, "min_size": 30}),
    ("ransac_euclidean: default (the floor + clusters)", {"method": "ransac_euclidean"}),
]

_R = {"method": "ransac_euclidean"}
_STEPS = [("the paper's 0.2 m ground threshold", {"distance_threshold": 0.2}),
          ("local ground band 0.15 m", {"ground_band": 0.15}),
          ("ground slope <= 40 deg", {"ground_slope": 40.0}),
          ("normal cuts, 20 deg", {"normal_angle": 20.0}),
          ("fragments absorbed within 0.5 m (= default)", {"absorb_radius": 0.5})]


def _cumulative(steps):
    """The authors' values, then each step of the default added in turn."""
    kw, out = {**_R, **AUTHORS_OUT}, [("ransac_euclidean: authors", {**_R, **AUTHORS_OUT})]
    for name, change in steps:
        kw = {**kw, **change}
        out.append((f"ransac_euclidean: ... + {name}", kw))
    return out


#: SemanticKITTI settings: the authors' procedure, each of the default's steps added in turn,
#: each step alone, the default's count / purity neighbours, and the indoor methods.
OUTDOOR_CASES = [
    ("ransac_euclidean: default", {**_R}),
    ("ransac_euclidean: default, 15 cm voxels", {**_R, "voxel_size": 0.15}),
    ("ransac_euclidean: authors, 15 cm voxels", {**_R, **AUTHORS_OUT, "voxel_size": 0.15}),
    *_cumulative(_STEPS),
    *[(f"ransac_euclidean: default without {name.split(' (')[0]}",
       {**_R, **{k: AUTHORS_OUT[k] for k in change}}) for name, change in _STEPS],
    *[(f"ransac_euclidean: default, cluster_radius={r}", {**_R, "cluster_radius": r})
      for r in (0.15, 0.3, 0.5)],
    *[(f"ransac_euclidean: default, normal_angle={a}", {**_R, "normal_angle": a})
      for a in (10, 30, 45)],
    ("vccs_region_growing: default, 10 cm voxels (no colour)",
     {"voxel_size": 0.1, "merge_radius": 2.0}),
    ("felzenszwalb: default, 10 cm voxels", {"method": "felzenszwalb", "voxel_size": 0.1}),
]

#: One parameter at a time around the defaults (the ``--sensitivity`` table).
INDOOR_SENSITIVITY = [
    ("seed_resolution", (4, 6)), ("n_refine_iterations", (0, 2)),
    ("color_threshold", (10, 20, None)), ("smoothness_threshold", (3, 8)),
    ("merge_color_weight", (0.5, 2.0)), ("merge_normal_weight", (0.25, 1.0)),
    ("merge_planarity_weight", (0.0, 0.25, 1.0)), ("n_superpoints", (800, 1200)),
]
OUTDOOR_SENSITIVITY = [
    ("distance_threshold", (0.15, 0.25)), ("ground_band", (0.1, 0.2)),
    ("ground_radius", (1.0, 3.0)), ("ground_slope", (30, 50)),
    ("normal_angle", (15, 25)), ("scatter_curvature", (0.03, 0.08)),
    ("n_normal_neighbors", (10, 24)), ("absorb_radius", (0.3, 0.8)),
    ("cluster_radius", (0.15, 0.25)), ("voxel_size", (0.1, 0.15)),
]


def _scannet():
    d = DATA / "scannet" / "scene0000_00"
    if not (d / "vert.npy").is_file():
        return None
    from logosp.data.scannet import nyu40_to_scannet20

    v = np.load(d / "vert.npy")
    raw = np.load(d / "sem_label_nyu40.npy").astype(np.int64)
    # Instances of the annotated points: a second, stricter view of the same scan.
    inst = np.where(raw == 0, -1, np.load(d / "ins_label.npy").astype(np.int64))
    return v[:, :3], v[:, 3:], np.where(raw == 0, -1, raw), nyu40_to_scannet20(raw), inst


def _kitti():
    d = DATA / "semantickitti" / "sequences" / "08"
    if not (d / "000700_points.npy").is_file():
        return None
    lab = np.load(d / "000700_labels.npy").reshape(-1).astype(np.int64)
    return np.load(d / "000700_points.npy"), np.where(lab == 0, -1, lab)


def _nuscenes():
    files = sorted((DATA / "nuscenes_demo").glob("*LIDAR_TOP*.pcd.bin"))
    if not files:
        return None
    return np.fromfile(files[0], dtype=np.float32).reshape(-1, 5)[:, :3]


#: SemanticKITTI learning ids of the ground classes: road, parking, sidewalk, other-ground,
#: terrain.
KITTI_GROUND = (9, 10, 11, 12, 17)


def _run(xyz, rgb, kw):
    kw = {"method": "vccs_region_growing", "voxel_size": 0.05, **kw}
    t0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a merge whose adjacency runs out says so; counted
        ids = S.compute(xyz, rgb, **kw)
    return kw, ids, time.process_time() - t0


def _outdoor_row(ids, lab, method):
    """Purity over all superpoints; for ransac_euclidean also the ground superpoint (the
    last id) and the purity of the others."""
    row = {"purity": round(S.purity(ids, lab), 4)}
    if method == "ransac_euclidean" and ids.max() >= 0:
        in_g = ids == ids.max()
        g_lab = lab[in_g & (lab >= 0)]
        is_ground = np.isin(lab, KITTI_GROUND)
        row.update(non_ground_purity=round(S.purity(np.where(in_g, -1, ids), lab), 4),
                   ground_share_ground_classes=round(float(np.isin(g_lab, KITTI_GROUND).mean()),
                                                     4),
                   ground_recall=round(float(in_g[is_ground].mean()), 4))
    return row


def _line(sample, name, kw, ids, cpu, **extra):
    st = S.superpoint_stats(ids)
    print(json.dumps({"case": "purity", "sample": sample, "setting": name, "params": kw,
                      "n_superpoints": st["n_superpoints"],
                      "coverage": round(st["coverage"], 4), **extra,
                      "cpu_s": round(cpu, 2)}), flush=True)


def purity_frontier():
    """Every case of INDOOR_CASES / OUTDOOR_CASES on the real samples, the nuScenes counts,
    and the default's speed against the authors' values."""
    scan, kitti, nusc = _scannet(), _kitti(), _nuscenes()
    if scan is None:
        print(json.dumps({"case": "purity", "skipped": "ScanNet sample not present"}))
    else:
        xyz, rgb, nyu, bench20, inst = scan
        for name, kw in INDOOR_CASES:
            kw, ids, cpu = _run(xyz, rgb, kw)
            _line("scannet/scene0000_00", name, kw, ids, cpu,
                  purity_nyu40=round(S.purity(ids, nyu), 4),
                  purity_miou_20=round(S.purity_miou(ids, bench20, n_classes=20), 4),
                  purity_instances=round(S.purity(ids, inst), 4))
        speed(xyz, rgb, "scannet/scene0000_00", AUTHORS_IN, {})
    if kitti is None:
        print(json.dumps({"case": "purity", "skipped": "SemanticKITTI sample not present"}))
    else:
        xyz, lab = kitti
        for name, kw in OUTDOOR_CASES:
            kw, ids, cpu = _run(xyz, None, kw)
            _line("semantickitti/08/000700", name, kw, ids, cpu,
                  **_outdoor_row(ids, lab, kw["method"]))
        speed(xyz, None, "semantickitti/08/000700", {**_R, **AUTHORS_OUT}, _R)
    if nusc is None:
        print(json.dumps({"case": "purity", "skipped": "nuScenes sample not present"}))
    else:
        for name, kw in [("ransac_euclidean: default, 15 cm voxels", {**_R, "voxel_size": 0.15}),
                         ("ransac_euclidean: authors, 15 cm voxels",
                          {**_R, **AUTHORS_OUT, "voxel_size": 0.15}),
                         ("ransac_euclidean: default", _R),
                         ("ransac_euclidean: authors", {**_R, **AUTHORS_OUT})]:
            kw, ids, cpu = _run(nusc, None, kw)
            _line("nuscenes_demo (no labels)", name, kw, ids, cpu,
                  ground_points=round(float((ids == ids.max()).mean()), 4))


def speed(xyz, rgb, sample, baseline, candidate, repeats=3):
    """CPU seconds of ``candidate`` over ``baseline`` settings, interleaved, best of
    ``repeats`` each (one warm-up)."""
    _run(xyz, rgb, candidate)
    t = {"baseline": [], "candidate": []}
    for _ in range(repeats):
        for key, kw in (("baseline", baseline), ("candidate", candidate)):
            t[key].append(_run(xyz, rgb, kw)[2])
    b, c = min(t["baseline"]), min(t["candidate"])
    print(json.dumps({"case": "speed", "sample": sample, "baseline": "authors",
                      "candidate": "default", "baseline_cpu_s": round(b, 3),
                      "candidate_cpu_s": round(c, 3), "ratio": round(c / b, 3)}), flush=True)


def sensitivity():
    """Purity at the neighbouring values of each default parameter, one at a time."""
    scan, kitti = _scannet(), _kitti()
    if scan is not None:
        xyz, rgb, nyu, _, _ = scan
        for key, values in [("default", (None,)), *INDOOR_SENSITIVITY]:
            for value in values:
                kw = {} if key == "default" else {key: value}
                kw, ids, cpu = _run(xyz, rgb, kw)
                _line("scannet/scene0000_00", f"{key}={value}", kw, ids, cpu,
                      purity_nyu40=round(S.purity(ids, nyu), 4))
    if kitti is not None:
        xyz, lab = kitti
        for key, values in [("default", (None,)), *OUTDOOR_SENSITIVITY]:
            for value in values:
                kw = {**_R} if key == "default" else {**_R, key: value}
                kw, ids, cpu = _run(xyz, None, kw)
                _line("semantickitti/08/000700", f"{key}={value}", kw, ids, cpu,
                      **_outdoor_row(ids, lab, "ransac_euclidean"))


def main(argv):
    if "--purity" in argv:
        purity_frontier()
        return
    if "--sensitivity" in argv:
        sensitivity()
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
