"""Superpoints on the real samples in ../shared/data (skipped when absent).

The defaults were chosen on these two labelled scans, so a bound set a little under the
purity they reach here would only restate that choice. The tests compare instead, on the
same points and at the same superpoint count (purity rises with the count), against
partitions measured in the test itself: the authors' values, a voxel grid that ignores the
scene's content, and outdoors a height cut as large as the ground superpoint. Each relation
fails on the bug it names; the absolute values and the speed are reported by
``benchmarks/superpoints.py --purity`` and ``benchmarks/budgets.py``, not asserted.
"""

from __future__ import annotations

import glob

import numpy as np
import pytest
from conftest import missing_infra, require_shared

import logosp.superpoints as S
from logosp.data.scannet import nyu40_to_scannet20

# SemanticKITTI learning ids (official learning_map order, 0 = unlabelled): 9 road,
# 10 parking, 11 sidewalk, 12 other-ground, 17 terrain are the ground classes.
KITTI_GROUND = (9, 10, 11, 12, 17)


@pytest.fixture(scope="module")
def scannet(shared_data):
    d = require_shared("scannet", "scene0000_00", "vert.npy").parent
    vert = np.load(d / "vert.npy")
    nyu = np.load(d / "sem_label_nyu40.npy").astype(np.int64)
    return vert[:, :3], vert[:, 3:], np.where(nyu == 0, -1, nyu)


@pytest.fixture(scope="module")
def scannet_instances(shared_data, scannet):
    ins = np.load(shared_data / "scannet" / "scene0000_00" / "ins_label.npy").astype(np.int64)
    return np.where(scannet[2] < 0, -1, ins)


@pytest.fixture(scope="module")
def kitti(shared_data):
    d = require_shared("semantickitti", "sequences", "08", "000700_points.npy").parent
    lab = np.load(d / "000700_labels.npy").reshape(-1).astype(np.int64)
    return np.load(d / "000700_points.npy"), np.where(lab == 0, -1, lab)


def _grid_partition(xyz, n_cells):
    """Cubes of one voxel grid, their side bisected until about ``n_cells`` are occupied:
    a partition that sees only where the points are, not what they are."""
    lo, hi = 1e-3, float(np.ptp(xyz, axis=0).max()) + 1.0
    for _ in range(30):
        side = (lo * hi) ** 0.5
        _, cells = np.unique(np.floor(xyz / side).astype(np.int64), axis=0, return_inverse=True)
        if cells.max() + 1 > n_cells:
            lo = side
        else:
            hi = side
    return cells.reshape(-1)


@pytest.mark.slow
def test_scannet_default_is_purer_than_the_authors_values(scannet, scannet_instances):
    xyz, rgb, nyu = scannet
    ids = S.compute(xyz, rgb, method="vccs_region_growing", voxel_size=0.05)
    st = S.superpoint_stats(ids)
    # The count range and full coverage are what the pipeline asks of every scan.
    assert 100 <= st["n_superpoints"] <= 1500 and st["coverage"] > 0.99
    bench20 = nyu40_to_scannet20(np.maximum(nyu, 0))  # -1 (unannotated) is NYU40 id 0
    # The authors' values stay reachable by name and still give their superpoints.
    authors = S.compute(xyz, rgb, **S.AUTHORS_PARAMS["vccs_region_growing"])
    st_a = S.superpoint_stats(authors)
    assert 330 <= st_a["n_superpoints"] <= 420  # measured 376
    # At the authors' count the default is purer on each labelling: the NYU40 classes, the
    # paper's purity mIoU and the annotated instances (which were not used to choose the
    # defaults). Measured 0.876 / 0.778 / 0.868 against 0.830 / 0.728 / 0.817.
    same = S.compute(xyz, rgb, method="vccs_region_growing", voxel_size=0.05,
                     n_superpoints=st_a["n_superpoints"])
    # (no more superpoints than the authors': a larger count would favour the default)
    assert S.superpoint_stats(same)["n_superpoints"] <= st_a["n_superpoints"]
    assert S.purity(same, nyu) > S.purity(authors, nyu)
    assert (S.purity_miou(same, bench20, n_classes=20)
            > S.purity_miou(authors, bench20, n_classes=20))
    assert S.purity(same, scannet_instances) > S.purity(authors, scannet_instances)
    # Both follow the scene, not only where its points are: purer than grid cubes at the
    # same count (measured 0.907 against 0.825 at 1000, 0.830 against 0.738 at 376).
    for sp, n in ((ids, st["n_superpoints"]), (authors, st_a["n_superpoints"])):
        grid = _grid_partition(xyz, n)
        assert S.purity(sp, nyu) > S.purity(grid, nyu), n
        assert S.purity(sp, scannet_instances) > S.purity(grid, scannet_instances), n


@pytest.mark.slow
def test_scannet_felzenszwalb(scannet):
    xyz, rgb, nyu = scannet
    ids = S.compute(xyz, rgb, method="felzenszwalb", voxel_size=0.02, normal_radius=4.0,
                    min_size=30)
    st = S.superpoint_stats(ids)
    assert 300 <= st["n_superpoints"] <= 1000 and st["coverage"] > 0.99
    # Graph cuts on colour and normals must find boundaries that grid cubes of the same
    # count cut only by chance (measured purity 0.909, boundary recall 0.84).
    grid = _grid_partition(xyz, st["n_superpoints"])
    assert S.purity(ids, nyu) > S.purity(grid, nyu)
    assert (S.boundary_recall(xyz, ids, nyu, radius=0.05)
            > S.boundary_recall(xyz, grid, nyu, radius=0.05))


def _ground_split(ids, lab):
    in_g = ids == ids.max()  # ransac_euclidean gives the ground the last id
    share = np.isin(lab[in_g & (lab >= 0)], KITTI_GROUND).mean()
    return share, S.purity(np.where(in_g, -1, ids), lab)


@pytest.mark.parametrize("voxel_size", [0.05, 0.15])
def test_semantickitti_default_separates_the_ground_and_objects(kitti, voxel_size):
    xyz, lab = kitti
    ids = S.compute(xyz, method="ransac_euclidean", voxel_size=voxel_size)
    share, non_ground = _ground_split(ids, lab)
    in_g = ids == ids.max()
    # The ground superpoint holds more road, sidewalk and terrain than the same number of
    # lowest points (a height cut; measured 0.969 / 0.941 at 5 / 15 cm against 0.888 / 0.895).
    low = np.zeros(len(xyz), bool)
    low[np.argsort(xyz[:, 2], kind="stable")[:in_g.sum()]] = True
    assert share > np.isin(lab[low & (lab >= 0)], KITTI_GROUND).mean()
    # The other superpoints are purer than grid cubes of the same count on the same points
    # (measured 0.966 / 0.955 against 0.884 / 0.866).
    rest = np.flatnonzero(~in_g & (ids >= 0))  # the points the other superpoints cover
    grid = np.full(len(xyz), -1)
    grid[rest] = _grid_partition(xyz[rest], len(np.unique(ids[rest])))
    assert non_ground > S.purity(grid, lab)
    st = S.superpoint_stats(ids)
    assert 150 <= st["n_superpoints"] <= 600 and st["coverage"] > 0.85
    if voxel_size == 0.05:
        # The authors' values: a tight plane leaves kerbs and sloped terrain to the clusters.
        a_share, a_non_ground = _ground_split(
            S.compute(xyz, method="ransac_euclidean", voxel_size=voxel_size,
                      **S.AUTHORS_PARAMS["ransac_euclidean"]), lab)
        # The trade the defaults make: a ground slightly less pure (0.969 against 0.982)
        # for far purer objects (0.966 against 0.811).
        assert a_share > share and a_non_ground < non_ground


def test_nuscenes_sweep_finds_the_ground(shared_data):
    files = glob.glob(str(require_shared("nuscenes_demo") / "*LIDAR_TOP*.pcd.bin"))
    if not files:
        missing_infra("no nuScenes LIDAR_TOP sweep in ../shared/data/nuscenes_demo",
                      "restore the shared sample data")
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
