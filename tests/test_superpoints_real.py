"""Superpoints on the real samples in ../shared/data (skipped when absent).

Measured numbers (2-core shared machine) are in the closing report; the bounds here sit a little
below them so that the tests fail on a real regression, not on noise.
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


@pytest.mark.slow
def test_scannet_vccs_region_growing(scannet):
    xyz, rgb, nyu = scannet
    t0 = time.process_time()
    ids = S.compute(xyz, rgb, method="vccs_region_growing", voxel_size=0.05)
    cpu = time.process_time() - t0
    st = S.superpoint_stats(ids)
    assert 200 <= st["n_superpoints"] <= 1000
    assert st["coverage"] > 0.99
    # The authors' settings: ~0.83 against NYU40 on this scene (walls and coplanar curtains,
    # windows and boards share normals and colours, and region growing joins them).
    assert S.purity(ids, nyu) >= 0.80
    bench20 = nyu40_to_scannet20(np.maximum(nyu, 0))  # -1 (unannotated) is NYU40 id 0
    assert S.purity_miou(ids, bench20, n_classes=20) >= 0.65
    assert cpu < 30.0
    # Cut finer (seed 5, refinement, colour-aware region growing), then merge back (Ward on
    # colour and normal + plane fit, over the voxel adjacency): measured 0.885 at 400
    # superpoints (the authors' values: 0.830 at 376) and 0.901 at 650
    # (benchmarks/superpoints.py --purity).
    fine = {"seed_resolution": 5, "n_refine_iterations": 2, "color_threshold": 15.0}
    few = S.compute(xyz, rgb, n_superpoints=400, **fine)
    assert S.superpoint_stats(few)["n_superpoints"] <= 400
    assert S.purity(few, nyu) >= S.purity(ids, nyu) + 0.05
    t0 = time.process_time()
    more = S.compute(xyz, rgb, n_superpoints=650, **fine)
    assert time.process_time() - t0 < 30.0
    assert 600 <= S.superpoint_stats(more)["n_superpoints"] <= 650
    assert S.superpoint_stats(more)["coverage"] > 0.99
    assert S.purity(more, nyu) >= 0.895


@pytest.mark.slow
def test_scannet_felzenszwalb(scannet):
    xyz, rgb, nyu = scannet
    t0 = time.process_time()
    ids = S.compute(xyz, rgb, method="felzenszwalb", voxel_size=0.02, normal_radius=4.0,
                    min_size=30)
    cpu = time.process_time() - t0
    st = S.superpoint_stats(ids)
    assert 300 <= st["n_superpoints"] <= 1000 and st["coverage"] > 0.99
    assert S.purity(ids, nyu) >= 0.90
    assert cpu < 30.0
    assert S.boundary_recall(xyz, ids, nyu, radius=0.05) > 0.5


def test_semantickitti_ground_and_clusters(shared_data):
    d = shared_data / "semantickitti" / "sequences" / "08"
    if not (d / "000700_points.npy").is_file():
        pytest.skip("SemanticKITTI sample not present")
    xyz = np.load(d / "000700_points.npy")
    lab = np.load(d / "000700_labels.npy").reshape(-1).astype(np.int64)
    lab = np.where(lab == 0, -1, lab)
    ids = S.compute(xyz, method="ransac_euclidean", voxel_size=0.05, distance_threshold=0.2,
                    cluster_radius=0.2, random_state=0)
    ground, plane = S.ransac_plane(xyz, distance_threshold=0.2, random_state=0)
    # The ground superpoint: the one holding most of the plane's inliers.
    g_id = np.bincount(ids[ground & (ids >= 0)]).argmax()
    in_g = ids == g_id
    labelled = lab >= 0
    assert np.isin(lab[in_g & labelled], KITTI_GROUND).mean() >= 0.90
    non_ground = np.where(in_g, -1, ids)
    assert S.purity(non_ground, lab) >= 0.90
    assert abs(plane[2]) > 0.95  # a level plane


def test_nuscenes_sweep_finds_the_ground(shared_data):
    files = glob.glob(str(shared_data / "nuscenes_demo" / "*LIDAR_TOP*.pcd.bin"))
    if not files:
        pytest.skip("nuScenes sample not present")
    pts = np.fromfile(files[0], dtype=np.float32).reshape(-1, 5)
    xyz = pts[:, :3]
    ids = S.compute(xyz, method="ransac_euclidean", voxel_size=0.15, random_state=0)
    ground, plane = S.ransac_plane(xyz, distance_threshold=0.1, random_state=0)
    assert abs(plane[2]) > 0.98  # horizontal
    z_ground = np.median(xyz[ground, 2])
    assert -2.5 < z_ground < -1.0  # LIDAR_TOP sits ~1.8 m above the road
    assert ground.mean() > 0.2
    st = S.superpoint_stats(ids)
    assert st["n_superpoints"] > 20 and st["coverage"] > 0.7  # measured 0.80: sparse rings
