"""Superpoint algorithms on small synthetic clouds: exactness against reference
implementations, degenerate inputs, validation messages."""

from __future__ import annotations

import json
from collections import deque

import numpy as np
import pytest
from scipy.spatial import cKDTree

import logosp.superpoints as S
from logosp.exceptions import CorruptFileError, InputError


def _grid(nx, ny, step=1.0):
    g = np.stack(np.meshgrid(np.arange(nx) * step, np.arange(ny) * step), -1).reshape(-1, 2)
    return g


def _room(seed=0, n=6000):
    """Floor, two walls and a box, in metres, with per-part colours and labels."""
    rng = np.random.default_rng(seed)
    parts, labels, colours = [], [], []
    k = n // 4
    parts.append(np.c_[rng.uniform(0, 3, (k, 2)), np.zeros(k)])                        # floor
    parts.append(np.c_[rng.uniform(0, 3, k), np.zeros(k), rng.uniform(0, 2, k)])       # wall y=0
    parts.append(np.c_[np.zeros(k), rng.uniform(0, 3, k), rng.uniform(0, 2, k)])       # wall x=0
    top = np.c_[rng.uniform(1.2, 2.0, (k, 2)), np.full(k, 0.7)]                         # table
    parts.append(top)
    for lab, col in enumerate([(150, 100, 60), (200, 200, 210), (200, 200, 210), (90, 60, 40)]):
        labels.append(np.full(k, lab))
        colours.append(np.tile(col, (k, 1)))
    xyz = np.concatenate(parts)
    rgb = np.concatenate(colours).astype(np.uint8)
    lab = np.concatenate(labels)
    lab[k:2 * k] = 1
    lab[2 * k:3 * k] = 1
    return xyz + rng.normal(0, 0.003, xyz.shape), rgb, lab


# ----------------------------------------------------------------------------- normals
def test_normals_of_a_plane_and_a_sphere():
    xyz = np.c_[_grid(12, 12), np.zeros(144)]
    n, c = S.estimate_normals(xyz, radius=1.5, viewpoint=(0, 0, 10))
    assert n.dtype == np.float32 and n.shape == (144, 3)
    assert np.allclose(n, [0, 0, 1], atol=1e-5)
    assert np.all(c < 1e-6)
    rng = np.random.default_rng(0)
    s = rng.normal(size=(2000, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    n, c = S.estimate_normals(s, n_neighbors=12, viewpoint=(0, 0, 0))
    # Normals of a unit sphere are radial; facing the centre means pointing inwards.
    assert np.mean(np.einsum("ij,ij->i", n, -s)) > 0.99
    assert np.all(c > 0) and np.all(c <= 1 / 3 + 1e-6)


def test_normals_degenerate_inputs():
    n, c = S.estimate_normals(np.zeros((5, 3)), radius=1.0)
    assert np.isnan(n).all() and np.isnan(c).all()
    n, c = S.estimate_normals(np.array([[0, 0, 0], [1, 0, 0.]]), n_neighbors=5)
    assert np.isnan(n).all()
    line = np.c_[np.arange(20.0), np.zeros(20), np.zeros(20)]
    n, c = S.estimate_normals(line, n_neighbors=5)
    assert np.isfinite(n).all() and np.allclose(n[:, 0], 0, atol=1e-6)  # perpendicular
    n, c = S.estimate_normals(np.zeros((0, 3)), radius=1.0)
    assert n.shape == (0, 3) and c.shape == (0,)
    with pytest.raises(InputError, match="exactly one of radius"):
        S.estimate_normals(line)
    with pytest.raises(InputError, match=r"xyz: expected an array of shape \(n_points, 3\)"):
        S.estimate_normals(np.zeros(9), radius=1)
    with pytest.raises(InputError, match="NaN/inf"):
        S.estimate_normals(np.array([[0, 0, np.nan]]), radius=1)


# ----------------------------------------------------------------------------- VCCS
def test_vccs_tiles_a_plane_and_respects_gaps():
    plane = np.c_[_grid(40, 40), np.zeros(1600)]
    ids = S.vccs(plane, seed_resolution=10)
    assert ids.dtype == np.int64 and (ids >= 0).all()
    assert ids.max() + 1 == 16
    assert np.array_equal(np.unique(ids), np.arange(16))
    sizes = np.bincount(ids)
    assert sizes.min() > 50  # compact, not degenerate
    # Two planes 5 voxels apart: no supervoxel may span both (growth follows adjacency).
    other = plane + [0, 0, 5]
    both = np.r_[plane, other]
    ids2 = S.vccs(both, seed_resolution=10)
    a, b = set(ids2[:1600]) - {-1}, set(ids2[1600:]) - {-1}
    assert not (a & b)


def test_vccs_seed_components_reaches_islands():
    rng = np.random.default_rng(1)
    big = np.c_[_grid(30, 30), np.zeros(900)]
    island = rng.uniform(0, 1, (6, 3)) + [100, 100, 0]  # far away, too small for a seed
    xyz = np.r_[big, island]
    plain = S.vccs(xyz, seed_resolution=10)
    seeded = S.vccs(xyz, seed_resolution=10, seed_components=True)
    assert (plain[900:] == -1).all()
    assert (seeded >= 0).all() and len(set(seeded[900:])) == 1


def test_vccs_distances_refinement_and_validation():
    xyz, rgb, _ = _room(0, 2000)
    cells = np.floor(xyz / 0.05)
    for distance in ("pcl", "paper"):
        a = S.vccs(cells, rgb, distance=distance, n_refine_iterations=1)
        b = S.vccs(cells, rgb, distance=distance, n_refine_iterations=1)
        assert np.array_equal(a, b)  # deterministic
        assert a.max() > 3
    ids, point_voxel, voxel_ids = S.vccs(cells, rgb, return_voxels=True)
    assert np.array_equal(ids, voxel_ids[point_voxel])
    with pytest.raises(InputError, match="distance: expected one of"):
        S.vccs(cells, distance="euclid")
    with pytest.raises(InputError, match="seed_resolution: must be >= voxel_resolution"):
        S.vccs(cells, voxel_resolution=2, seed_resolution=1)
    with pytest.raises(InputError, match=r"rgb: expected shape \(2000, 3\)"):
        S.vccs(cells, rgb[:10])
    assert S.vccs(np.zeros((0, 3))).shape == (0,)
    one = S.vccs(np.zeros((7, 3)))  # identical points: one voxel, one supervoxel
    assert (one == 0).all()


# ----------------------------------------------------------------------------- region growing
def _pcl_region_growing(xyz, normals, curvature, k, theta, curv_thr):
    """Reference: PCL's RegionGrowing loop, point by point (smooth mode, no residual test)."""
    n = len(xyz)
    _, nbr = cKDTree(xyz).query(xyz, k=min(k, n))
    order = np.argsort(curvature, kind="stable")
    labels = -np.ones(n, dtype=int)
    cos_t = np.cos(np.deg2rad(theta))
    seg = 0
    for s in order:
        if labels[s] != -1:
            continue
        labels[s] = seg
        q = deque([s])
        while q:
            c = q.popleft()
            for j in nbr[c]:
                if labels[j] != -1:
                    continue
                if abs(normals[c] @ normals[j]) < cos_t - 1e-12:
                    continue
                labels[j] = seg
                if curvature[j] <= curv_thr:
                    q.append(j)
        seg += 1
    return labels


@pytest.mark.parametrize("theta,curv_thr", [(5.0, 1.0), (15.0, 0.02), (30.0, 0.005)])
def test_region_growing_equals_pcl_loop(theta, curv_thr):
    rng = np.random.default_rng(int(theta))
    xyz = rng.uniform(0, 10, (700, 3))
    # Smoothly varying normals so regions are neither trivial nor everything.
    normals = np.c_[np.sin(xyz[:, 0] / 3), np.cos(xyz[:, 1] / 4), 0.5 + 0 * xyz[:, 2]]
    normals += rng.normal(0, 0.05, normals.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    curvature = rng.uniform(0, 0.03, 700)
    ref = _pcl_region_growing(xyz, normals, curvature, 15, theta, curv_thr)
    ids = S.region_growing(xyz, normals, curvature, n_neighbors=15,
                           smoothness_threshold=theta, curvature_threshold=curv_thr)
    # Same partition, and ids in the same (seed) order.
    assert np.array_equal(ids, ref)
    assert 1 < ids.max() + 1 < 700


def test_region_growing_separates_planes_and_handles_unknown_normals():
    g = _grid(10, 10)
    floor = np.c_[g, np.zeros(100)]
    wall = np.c_[g[:, 0], np.full(100, 12.0), g[:, 1] + 1]
    xyz = np.r_[floor, wall]
    n = np.r_[np.tile([0, 0, 1.0], (100, 1)), np.tile([0, 1, 0.0], (100, 1))]
    ids = S.region_growing(xyz, n)
    assert ids.max() + 1 == 2 and len(set(ids[:100])) == 1
    n_bad = n.copy()
    n_bad[5] = np.nan
    ids = S.region_growing(xyz, n_bad)
    assert len(set(ids[np.r_[0:5, 6:100]])) == 1 and ids[5] != ids[0]  # unknown: alone
    ids = S.region_growing(xyz, n, min_cluster_size=150)
    assert (ids == -1).all()
    rgb = np.r_[np.tile([200, 0, 0], (50, 1)), np.tile([0, 0, 200], (150, 1))]
    ids = S.region_growing(xyz, n, rgb=rgb, color_threshold=10)
    assert ids[0] != ids[99]
    assert S.region_growing(np.zeros((3, 3)), np.zeros((3, 3)), n_neighbors=15).shape == (3,)
    with pytest.raises(InputError, match="needs normals"):
        S.region_growing(xyz, None)
    with pytest.raises(InputError, match="color_threshold: needs rgb"):
        S.region_growing(xyz, n, color_threshold=5)


def test_merge_supervoxels_regions():
    assert S.merge_supervoxels_regions([0, 0, 0, 1, 1, 1, 1],
                                       [5, 5, 6, 5, 6, 6, 7]).tolist() == [0] * 3 + [1] * 4
    # Two supervoxels dominated by the same region become one superpoint.
    out = S.merge_supervoxels_regions([0, 0, 1, 1, 2, 2], [3, 3, 3, 3, 4, 4])
    assert out.tolist() == [0, 0, 0, 0, 1, 1]
    # Points outside any supervoxel stay dropped; a supervoxel mostly outside regions drops.
    out = S.merge_supervoxels_regions([-1, 0, 0, 0, 1], [0, -1, -1, 2, 0])
    assert out.tolist() == [-1, -1, -1, -1, 0]
    with pytest.raises(InputError, match="min_share"):
        S.merge_supervoxels_regions([0], [0], min_share=1.0)
    with pytest.raises(InputError, match="expected 2 ids"):
        S.merge_supervoxels_regions([0, 0], [0])


# ----------------------------------------------------------------------------- Felzenszwalb
def test_felzenszwalb_graph_on_a_chain():
    # Chain 0-1-2-3-4-5 with one heavy edge in the middle.
    u, v = np.arange(5), np.arange(1, 6)
    w = np.array([0.0, 0.0, 1.0, 0.0, 0.0])
    ids = S.felzenszwalb_graph(6, u, v, w, threshold=0.01, min_size=1)
    assert ids.tolist() == [0, 0, 0, 1, 1, 1]
    ids = S.felzenszwalb_graph(6, u, v, w, threshold=0.01, min_size=4)
    assert ids.tolist() == [0] * 6  # too small: merged along the lightest edges
    ids = S.felzenszwalb_graph(6, u, v, w, threshold=10.0, min_size=1)
    assert ids.tolist() == [0] * 6  # a large k merges everything
    with pytest.raises(InputError, match="node ids must lie in"):
        S.felzenszwalb_graph(3, [0], [3], [0.1])


def test_felzenszwalb_points_and_colour():
    g = _grid(10, 10)
    xyz = np.r_[np.c_[g, np.zeros(100)], np.c_[g[:, 0], np.zeros(100), g[:, 1] + 1]]
    nrm = np.r_[np.tile([0, 0, 1.0], (100, 1)), np.tile([0, 1, 0.0], (100, 1))]
    ids = S.felzenszwalb(xyz, nrm, n_neighbors=6, min_size=5)
    assert ids.max() + 1 == 2 and (ids[:100] == 0).all() and (ids[100:] == 1).all()
    flat = np.tile([0, 0, 1.0], (200, 1))
    rgb = np.r_[np.tile([250, 0, 0], (100, 1)), np.tile([0, 0, 250], (100, 1))]
    assert S.felzenszwalb(xyz, flat, n_neighbors=6, min_size=5).max() == 0
    ids = S.felzenszwalb(xyz, flat, rgb, n_neighbors=6, min_size=5, color_weight=1.0)
    assert ids.max() + 1 == 2
    with pytest.raises(InputError, match="color_weight: > 0 needs rgb"):
        S.felzenszwalb(xyz, flat, color_weight=1.0)


def test_read_segs_json(tmp_path):
    p = tmp_path / "scene0000_00_vh_clean_2.0.010000.segs.json"
    p.write_text(json.dumps({"params": {"kThresh": "0.0001"}, "sceneId": "scene0000_00",
                             "segIndices": [17, 17, 5, 900, 5]}))
    assert S.read_segs_json(p).tolist() == [1, 1, 0, 2, 0]
    with pytest.raises(CorruptFileError, match="3 segment indices for 5 vertices|5 segment"):
        S.read_segs_json(p, n_points=3)
    bad = tmp_path / "bad.segs.json"
    bad.write_text("{not json")
    with pytest.raises(CorruptFileError, match="not valid JSON"):
        S.read_segs_json(bad)
    bad.write_text(json.dumps({"segIndices": "nope"}))
    with pytest.raises(CorruptFileError, match="no 'segIndices' list"):
        S.read_segs_json(bad)


# ----------------------------------------------------------------------------- outdoor
def _street(seed=0):
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-20, 20, (6000, 2)), rng.normal(-1.7, 0.02, 6000)]
    car = rng.uniform([3, 3, -1.5], [4.5, 4.0, -0.8], (800, 3))
    pole = np.c_[rng.normal(-5, 0.05, (300, 2)), rng.uniform(-1.6, 3, 300)]
    return np.r_[ground, car, pole]


def test_ransac_plane_and_clusters():
    xyz = _street()
    inl, plane = S.ransac_plane(xyz, distance_threshold=0.1, random_state=0)
    assert inl[:6000].mean() > 0.99 and inl[6000:].mean() < 0.05
    assert abs(plane[2]) > 0.999 and abs(plane[3] - 1.7) < 0.05
    inl2, plane2 = S.ransac_plane(xyz, distance_threshold=0.1, random_state=0)
    assert np.array_equal(inl, inl2) and np.array_equal(plane, plane2)
    ids, ground, _ = S.ground_and_clusters(xyz, random_state=0)
    assert len(set(ids[ground])) == 1 and ids[ground][0] == ids.max()
    car_ids = set(ids[6000:6800][~ground[6000:6800]])
    pole_ids = set(ids[6800:][~ground[6800:]])
    assert len(car_ids) == 1 and len(pole_ids) == 1 and not (car_ids & pole_ids)
    # A wall larger than the ground wins without a tilt prior, not with one.
    wall = np.c_[rng_wall := np.random.default_rng(3).uniform(-20, 20, 9000),
                 np.full(9000, 10.0), np.random.default_rng(4).uniform(-1.7, 30, 9000)]
    del rng_wall
    scene = np.r_[xyz, wall]
    g_free, _ = S.ransac_plane(scene, random_state=0)
    g_prior, _ = S.ransac_plane(scene, random_state=0, max_tilt=20)
    assert g_free[-9000:].mean() > 0.9 and g_prior[:6000].mean() > 0.99


def test_outdoor_refinements_ground_band_slope_and_normal_cuts():
    rng = np.random.default_rng(0)
    road = np.c_[rng.uniform(-10, 0, 4000), rng.uniform(-10, 10, 4000), np.zeros(4000)]
    x = rng.uniform(0, 4, 1500)  # terrain rising 12 % beside the road
    ramp = np.c_[x, rng.uniform(-10, 10, 1500), 0.12 * x]
    side = np.c_[np.full(600, -5.0), rng.uniform(2, 4, 600), rng.uniform(0, 1.2, 600)]  # a car
    xyz = np.r_[road, ramp, side] + rng.normal(0, 0.005, (6100, 3))
    inl, plane = S.ransac_plane(xyz, distance_threshold=0.1, random_state=0)
    near = S.local_ground(xyz, inl, plane, band=0.15)
    assert (near & ~inl)[4000:5500].sum() > 300  # the ramp beyond the plane's reach
    assert near[:4000].all() and not near[5500:][xyz[5500:, 2] > 0.3].any()
    plain, g_plain, _ = S.ground_and_clusters(xyz, random_state=0)
    _, g_slope, _ = S.ground_and_clusters(xyz, ground_slope=40, random_state=0)
    low_side = np.zeros(6100, bool)
    low_side[5500:] = xyz[5500:, 2] < 0.08
    assert g_plain[low_side].mean() > 0.9 and not g_slope[low_side].any()  # the car's base
    assert g_slope[:4000].mean() > 0.99
    # A shelf board touching a wall: one Euclidean cluster, two when orientations cut links.
    wall = np.c_[rng.uniform(0, 2, 3000), np.zeros(3000), rng.uniform(0, 2, 3000)]
    board = np.c_[rng.uniform(0, 2, 1500), rng.uniform(0.02, 0.5, 1500), np.full(1500, 1.0)]
    pts = np.r_[wall, board] + rng.normal(0, 0.003, (4500, 3))
    truth = np.r_[np.zeros(3000, int), np.ones(1500, int)]
    assert S.euclidean_clusters(pts, radius=0.1).max() == 0
    n, c = S.estimate_normals(pts, n_neighbors=16, viewpoint=None)
    cut = S.euclidean_clusters(pts, radius=0.1, normals=n, curvature=c, normal_angle=20)
    two = np.argsort(-np.bincount(cut))[:2]  # the wall and the board; the fold's edge aside
    main = np.where(np.isin(cut, two), cut, -1)
    assert (main >= 0).mean() > 0.85 and S.purity(main, truth) > 0.99
    with pytest.raises(InputError, match="normal_angle: needs normals and curvature"):
        S.euclidean_clusters(pts, normal_angle=20)
    with pytest.raises(InputError, match="ground_band: must be >= 0"):
        S.compute(xyz, method="ransac_euclidean", ground_band=-1)
    with pytest.raises(InputError, match="absorb_radius: must be > 0"):
        S.compute(xyz, method="ransac_euclidean", absorb_radius=0)
    # Fragments join the nearest kept segment within the radius; far ones and -1 stay.
    line = np.c_[np.r_[np.arange(12) * 0.1, 1.5, 1.55, 9.0, 0.05], np.zeros((16, 2))]
    ids = np.r_[np.zeros(12, int), 1, 1, 2, -1]
    out = S.absorb_fragments(line, ids, radius=0.5, min_weight=10)
    assert out.tolist() == [0] * 14 + [2, -1]
    assert S.absorb_fragments(line, ids, radius=0.5, min_weight=10,
                              weights=np.r_[np.ones(12), 5, 5, 10, 1]).tolist() == ids.tolist()


def test_presets_pin_the_authors_superpoints():
    from logosp.config import SuperpointConfig, get_preset

    for method in ("vccs_region_growing", "ransac_euclidean"):
        params = SuperpointConfig(method=method).params()
        for key, value in params.items():
            if key in S.DEFAULT_PARAMS[method]:
                assert value == S.DEFAULT_PARAMS[method][key], key
    for name, method in (("scannet", "vccs_region_growing"), ("nuscenes", "ransac_euclidean")):
        authors = get_preset(f"{name}-authors_code").superpoints.params()
        paper = get_preset(f"{name}-paper").superpoints.params()
        pinned = {k: authors[k] for k in S.AUTHORS_PARAMS[method] if k in authors}
        assert pinned == {k: S.AUTHORS_PARAMS[method][k] for k in pinned}
        assert paper != authors
    assert get_preset("scannet-paper").superpoints.params()["n_superpoints"] == 1000
    s3dis = get_preset("s3dis-authors_code").superpoints
    assert (s3dis.seed_resolution, s3dis.smoothness_threshold, s3dis.n_superpoints) == (5, 3, None)


def test_outdoor_degenerate():
    inl, plane = S.ransac_plane(np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)])
    assert not inl.any() and np.isnan(plane).all()  # colinear: no plane
    inl, plane = S.ransac_plane(np.zeros((2, 3)))
    assert not inl.any()
    ids, ground, _ = S.ground_and_clusters(np.zeros((0, 3)))
    assert ids.shape == (0,) and ground.shape == (0,)
    assert S.euclidean_clusters(np.array([[0, 0, 0], [0.1, 0, 0], [5, 0, 0.]])).tolist() \
        == [0, 0, 1]


# ----------------------------------------------------------------------------- growing
def test_grow_superpoints():
    ids = np.repeat(np.arange(6), 10)
    f = np.repeat(np.eye(3)[[0, 0, 1, 1, 2, 2]], 10, axis=0)
    new = S.grow_superpoints(ids, f, 3, random_state=0)
    assert new.max() + 1 == 3
    for a in range(0, 60, 20):
        assert len(set(new[a:a + 20])) == 1
    ids_d = ids.copy()
    ids_d[:5] = -1
    new = S.grow_superpoints(ids_d, f, 3, random_state=0)
    assert (new[:5] == -1).all() and (new[5:] >= 0).all()
    assert np.array_equal(S.grow_superpoints(ids, f, 10), ids)  # fewer than the target
    assert np.array_equal(S.grow_superpoints(ids, f, 2, 7), S.grow_superpoints(ids, f, 2, 7))
    means = S.superpoint_means(ids, f * 5.0)
    assert means.shape == (6, 3) and np.allclose(np.linalg.norm(means, axis=1), 1)
    assert S.growing_schedule() == [80, 70, 60, 50, 40]
    assert S.growing_schedule(40, 40, 1) == [40]
    with pytest.raises(InputError, match="features: expected shape"):
        S.grow_superpoints(ids, f[:5], 2)
    with pytest.raises(InputError, match="end"):
        S.growing_schedule(10, 20)


# ----------------------------------------------------------------------------- metrics
def test_metrics():
    assert S.purity([0, 0, 0, 1, 1, -1], [3, 3, 4, 5, 5, 6]) == pytest.approx(0.8)
    assert S.purity([0, 0, 1], [-1, 2, 2]) == 1.0
    assert np.isnan(S.purity([-1, -1], [0, 1]))
    assert S.purity([0, 0], [7, 0], ignore_index=7) == 1.0
    assert S.majority_labels([0, 0, 0, 1, -1], [1, 1, 2, -1, 3]).tolist() == [1, 1, 1, -1, -1]
    # Perfect superpoints: mIoU 1; one superpoint for two equal classes: 0.25.
    assert S.purity_miou([0, 0, 1, 1], [0, 0, 1, 1]) == 1.0
    assert S.purity_miou([0, 0, 0, 0], [0, 0, 1, 1], n_classes=2) == pytest.approx(0.25)
    xyz = np.c_[np.arange(20.0), np.zeros(20), np.zeros(20)]
    lab = (np.arange(20) >= 10).astype(int)
    assert S.boundary_recall(xyz, lab, lab, radius=1.5) == 1.0
    assert S.boundary_recall(xyz, np.zeros(20, int), lab, radius=1.5) == 0.0
    st = S.superpoint_stats([0, 0, 1, -1])
    assert st["n_superpoints"] == 2 and st["coverage"] == 0.75 and st["size_max"] == 2
    with pytest.raises(InputError, match=r"labels: expected shape \(3,\)"):
        S.purity([0, 0, 1], [0, 1])
    with pytest.raises(InputError, match="ids must be >= 0, or -1"):
        S.purity([-2, 0], [0, 0])


# ----------------------------------------------------------------------------- compute
@pytest.mark.parametrize("method", S.METHODS)
def test_compute_contract(method):
    xyz, rgb, lab = _room(0, 6000)
    ids = S.compute(xyz, rgb, method=method)
    assert ids.dtype == np.int64 and ids.shape == (6000,)
    valid = ids[ids >= 0]
    assert np.array_equal(np.unique(valid), np.arange(valid.max() + 1))  # contiguous
    assert np.bincount(valid).min() >= 10  # small superpoints dropped
    assert (ids >= 0).mean() > 0.85
    assert S.purity(ids, lab) > 0.9
    assert np.array_equal(ids, S.compute(xyz, rgb, method=method))  # deterministic
    if method == "vccs_region_growing":
        # Seeding the pieces the authors' coarse seed grid missed recovers the sparse parts.
        authors = S.compute(xyz, rgb, method=method, **S.AUTHORS_PARAMS[method])
        more = S.compute(xyz, rgb, method=method,
                         **{**S.AUTHORS_PARAMS[method], "seed_components": True})
        assert (more >= 0).mean() > max(0.92, (authors >= 0).mean())


def test_compute_degenerate_inputs():
    for method in S.METHODS:
        assert S.compute(np.zeros((0, 3)), method=method).shape == (0,)
        same = S.compute(np.ones((50, 3)), method=method)  # all points identical
        assert (same == 0).all()
        few = S.compute(np.random.default_rng(0).uniform(0, 0.2, (5, 3)), method=method)
        assert (few == -1).all()  # fewer points than k, and than min_points
        line = np.c_[np.linspace(0, 3, 300), np.zeros(300), np.zeros(300)]
        ids = S.compute(line, method=method)
        assert ids.shape == (300,) and ids.max() >= 0
    xyz, rgb, _ = _room(1, 4000)
    normals = np.tile([0, 0, 1.0], (4000, 1))
    normals[::7] = np.nan
    ids = S.compute(xyz, rgb, normals)
    assert ids.shape == (4000,) and (ids >= 0).mean() > 0.5


def test_compute_validation_messages():
    xyz = np.zeros((10, 3))
    with pytest.raises(InputError, match="method: expected one of"):
        S.compute(xyz, method="slic")
    with pytest.raises(InputError, match=r"unknown parameter\(s\) \['seed_res'\]"):
        S.compute(xyz, seed_res=3)
    with pytest.raises(InputError, match="voxel_size: must be > 0"):
        S.compute(xyz, voxel_size=0)
    with pytest.raises(InputError, match="NaN/inf coordinates"):
        S.compute(np.full((4, 3), np.nan))
    with pytest.raises(InputError, match=r"normals: expected shape \(10, 3\)"):
        S.compute(xyz, normals=np.zeros((3, 3)))
