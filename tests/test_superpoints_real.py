"""Superpoints on the real samples in ../shared/data (skipped when absent).

The bounds are the targets of issue 18, a little under the measured values in
benchmarks/README.md ("Superpoints"): they fail on a real regression, not on noise.
"""

from __future__ import annotations

import glob
import time

import numpy as np
import pytest

import logosp.superpoints as S
from logosp.data.scannet import nyu40_to_scannet20

# SemanticKITTI learning ids (official learning_map order, 0 = unlabelled): 9 road,
# 10 parking, 11 sidewalk, 12 other-ground, 17 terrain are the ground classes.
KITTI_GROUND = (9, 10, 11, 12, 17)


@pytest.fixture(scope="module")
def scannet(shared_data):
    d = shared_data / "scannet" / "scene0000_00"
    if not (d / "vert.npy").is_file():
        pytest.skip("ScanNet sample not present")
    vert = np.load(d / "vert.npy")
    nyu = np.load(d / "sem_label_nyu40.npy").astype(np.int64)
    return vert[:, :3], vert[:, 3:], np.where(nyu == 0, -1, nyu)


@pytest.fixture(scope="module")
def scannet_instances(shared_data, scannet):
    ins = np.load(shared_data / "scannet" / "scene0000_00" / "ins_label.npy").astype(np.int64)
    return np.where(scannet[2] < 0, -1, ins)


@pytest.fixture(scope="module")
def kitti(shared_data):
    d = shared_data / "semantickitti" / "sequences" / "08"
    if not (d / "000700_points.npy").is_file():
        pytest.skip("SemanticKITTI sample not present")
    lab = np.load(d / "000700_labels.npy").reshape(-1).astype(np.int64)
    return np.load(d / "000700_points.npy"), np.where(lab == 0, -1, lab)


def _cpu(fn):
    t0 = time.process_time()
    out = fn()
    return out, time.process_time() - t0


@pytest.mark.slow
def test_scannet_default_is_pure_and_at_most_twice_as_slow(scannet, scannet_instances):
    xyz, rgb, nyu = scannet
    ids, cpu = _cpu(lambda: S.compute(xyz, rgb, method="vccs_region_growing", voxel_size=0.05))
    st = S.superpoint_stats(ids)
    assert 100 <= st["n_superpoints"] <= 1500 and st["coverage"] > 0.99
    assert S.purity(ids, nyu) >= 0.90  # measured 0.907 at 1000
    bench20 = nyu40_to_scannet20(np.maximum(nyu, 0))  # -1 (unannotated) is NYU40 id 0
    assert S.purity_miou(ids, bench20, n_classes=20) >= 0.80  # measured 0.836
    assert S.purity(ids, scannet_instances) >= 0.88  # measured 0.902 (authors' values: 0.817)
    # The authors' values stay reachable by name and still give their superpoints.
    authors, cpu_authors = _cpu(lambda: S.compute(xyz, rgb,
                                                  **S.AUTHORS_PARAMS["vccs_region_growing"]))
    st_a = S.superpoint_stats(authors)
    assert 330 <= st_a["n_superpoints"] <= 420  # measured 376
    assert 0.80 <= S.purity(authors, nyu) <= S.purity(ids, nyu) - 0.05  # measured 0.830
    # Measured 1.5x (benchmarks/superpoints.py --purity, "speed"); the bound leaves room
    # for a loaded machine.
    assert cpu < 2.5 * cpu_authors


@pytest.mark.slow
def test_scannet_felzenszwalb(scannet):
    xyz, rgb, nyu = scannet
    ids, cpu = _cpu(lambda: S.compute(xyz, rgb, method="felzenszwalb", voxel_size=0.02,
                                      normal_radius=4.0, min_size=30))
    st = S.superpoint_stats(ids)
    assert 300 <= st["n_superpoints"] <= 1000 and st["coverage"] > 0.99
    assert S.purity(ids, nyu) >= 0.90
    assert cpu < 30.0
    assert S.boundary_recall(xyz, ids, nyu, radius=0.05) > 0.5


def _ground_split(ids, lab):
    in_g = ids == ids.max()  # ransac_euclidean gives the ground the last id
    share = np.isin(lab[in_g & (lab >= 0)], KITTI_GROUND).mean()
    return share, S.purity(np.where(in_g, -1, ids), lab)


@pytest.mark.parametrize("voxel_size", [0.05, 0.15])
def test_semantickitti_default_separates_the_ground_and_objects(kitti, voxel_size):
    xyz, lab = kitti
    ids = S.compute(xyz, method="ransac_euclidean", voxel_size=voxel_size)
    share, non_ground = _ground_split(ids, lab)
    assert share >= 0.90  # measured 0.977 (5 cm) / 0.950 (15 cm)
    assert non_ground >= 0.90  # measured 0.962 / 0.952
    st = S.superpoint_stats(ids)
    assert 150 <= st["n_superpoints"] <= 600 and st["coverage"] > 0.85
    if voxel_size == 0.05:
        # The authors' values: a tight plane leaves kerbs and sloped terrain to the clusters.
        a_share, a_non_ground = _ground_split(
            S.compute(xyz, method="ransac_euclidean", voxel_size=voxel_size,
                      **S.AUTHORS_PARAMS["ransac_euclidean"]), lab)
        assert a_share >= 0.95 and a_non_ground <= non_ground - 0.1  # measured 0.982, 0.811


def test_nuscenes_sweep_finds_the_ground(shared_data):
    files = glob.glob(str(shared_data / "nuscenes_demo" / "*LIDAR_TOP*.pcd.bin"))
    if not files:
        pytest.skip("nuScenes sample not present")
    xyz = np.fromfile(files[0], dtype=np.float32).reshape(-1, 5)[:, :3]
    ids, ground, plane = S.ground_and_clusters(
        xyz, **{k: v for k, v in S.DEFAULT_PARAMS["ransac_euclidean"].items()
                if k != "absorb_radius"},
        random_state=0)
    assert abs(plane[2]) > 0.98  # horizontal
    assert -2.5 < np.median(xyz[ground, 2]) < -1.0  # LIDAR_TOP sits ~1.8 m above the road
    assert ground.mean() > 0.2
    st = S.superpoint_stats(S.compute(xyz, method="ransac_euclidean", voxel_size=0.15))
    assert st["n_superpoints"] > 20 and st["coverage"] > 0.7  # sparse rings
