"""Adjacency-constrained Ward merging of superpoints (``logosp.superpoints.merge_adjacent``)."""

from __future__ import annotations

import numpy as np
import pytest

import logosp.superpoints as S
from logosp.exceptions import InputError
from logosp.superpoints.vccs import voxel_adjacency


def _strip(n):
    """A 1-d chain of n elements: element i touches i+1."""
    return np.arange(n - 1), np.arange(1, n)


def test_merges_most_similar_neighbours_first():
    ids = np.arange(6)
    f = np.array([[0.0], [0.1], [0.2], [5.0], [5.1], [9.0]])
    u, v = _strip(6)
    out = S.merge_adjacent(ids, u, v, f, n_segments=3)
    assert out.tolist() == [0, 0, 0, 1, 1, 2]
    assert S.merge_adjacent(ids, u, v, f, n_segments=2).tolist() == [0, 0, 0, 1, 1, 1]


def test_only_adjacent_segments_merge():
    # Elements 0 and 2 are identical but not adjacent; 1 sits between them and is far.
    f = np.array([[0.0], [10.0], [0.0]])
    with pytest.warns(UserWarning, match="adjacency ran out with 2 segments"):
        out = S.merge_adjacent(np.arange(3), [0], [1], f, n_segments=1)
    # 0-1 is the only edge: one merge, and 2 (touching nothing) stays alone.
    assert out.tolist() == [0, 0, 1]


def test_ward_is_size_aware():
    # A large segment A (weight 100) at 0, a small fragment B (weight 1) at 1, a large
    # segment C (weight 100) at 1.2, in a chain A-B-C. Ward joins the pair that raises the
    # within-segment variance least: B-C costs 1*100/101*0.04 ~ 0.04, A-B 100/101*1 ~ 0.99.
    ids = np.array([0, 1, 2])
    f = np.array([[0.0], [1.0], [1.2]])
    w = np.array([100.0, 1.0, 100.0])
    assert S.merge_adjacent(ids, [0, 1], [1, 2], f, 2, weights=w).tolist() == [0, 1, 1]
    # The fragment halfway between A (weight 10) and C (weight 1000) joins the smaller A:
    # A-B costs 10/11*0.25 ~ 0.23, B-C 1000/1001*0.25 ~ 0.25 (plain mean distance ties).
    f2 = np.array([[0.0], [0.5], [1.0]])
    w2 = np.array([10.0, 1.0, 1000.0])
    assert S.merge_adjacent(ids, [0, 1], [1, 2], f2, 2, weights=w2).tolist() == [0, 0, 1]


def test_dropped_elements_and_ids_over_elements():
    # Segments span several elements; -1 elements stay -1 and never link segments.
    ids = np.array([3, 3, -1, 7, 7, 9])
    f = np.array([[0.0], [0.0], [0.0], [0.1], [0.1], [8.0]])
    u, v = _strip(6)
    with pytest.warns(UserWarning, match="adjacency ran out"):
        out = S.merge_adjacent(ids, u, v, f, n_segments=1)
    # 3 and 7 only touch through the dropped element 2: they cannot merge; 7 and 9 can.
    assert out.tolist() == [0, 0, -1, 1, 1, 1]


def test_light_fragments_do_not_count_towards_the_target():
    # Two heavy segments (weight 50) and an isolated light fragment (weight 1) touching
    # nothing: asked for 2, nothing merges (the fragment is dropped later by min_points)...
    ids = np.array([0, 1, 2])
    f = np.array([[0.0], [9.0], [0.0]])
    w = np.array([50.0, 50.0, 1.0])
    assert S.merge_adjacent(ids, [0], [1], f, 2, weights=w, min_weight=10).tolist() == [0, 1, 2]
    # ... while counting it forces the two different heavy segments together.
    assert S.merge_adjacent(ids, [0], [1], f, 2, weights=w).tolist() == [0, 0, 1]
    with pytest.raises(InputError, match="min_weight"):
        S.merge_adjacent(ids, [0], [1], f, 2, weights=w, min_weight=-1)


def test_deterministic_and_reaches_target_on_a_grid():
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(30), np.arange(30), [0]), -1).reshape(-1, 3)
    u, v = voxel_adjacency(g)
    f = np.where(g[:, :1] < 15, 0.0, 1.0) + rng.normal(0, 0.05, (g.shape[0], 1))
    ids = np.arange(g.shape[0])
    a = S.merge_adjacent(ids, u, v, f, n_segments=2)
    b = S.merge_adjacent(ids, u, v, f, n_segments=2)
    assert np.array_equal(a, b)
    assert set(a.tolist()) == {0, 1}
    # The two halves of the grid are recovered exactly.
    assert np.array_equal(a, (g[:, 0] >= 15).astype(np.int64))


def test_planarity_term_keeps_offset_parallel_surfaces_apart():
    # A "wall" (x = 0) and a "curtain" hanging 2 units in front of it (x = 2), both in the
    # y-z plane with identical features, joined at one edge of elements; and a third patch
    # continuing the wall. Features alone cannot tell the curtain from the wall patch.
    g = np.stack(np.meshgrid(np.arange(6), np.arange(6)), -1).reshape(-1, 2).astype(float)
    wall_a = np.c_[np.zeros(36), g]
    wall_b = np.c_[np.zeros(36), g + [6, 0]]
    curtain = np.c_[np.full(36, 2.0), g + [0, 6]]
    pos = np.r_[wall_a, wall_b, curtain]
    ids = np.repeat([0, 1, 2], 36)
    f = np.zeros((108, 1))
    # Segment adjacency: wall_a touches wall_b and the curtain through one element each.
    u, v = [5, 0], [36, 72]
    flat = S.merge_adjacent(ids, u, v, f, 2, positions=pos, planarity_weight=1.0)
    assert flat[0] == flat[36] != flat[72]
    # Without the term the two joins cost the same (zero); ties go to the first pair, so
    # check the cost really decides by putting the curtain first in id order.
    ids2 = np.repeat([0, 2, 1], 36)
    plain = S.merge_adjacent(ids2, u, v, f, 2)
    planar = S.merge_adjacent(ids2, u, v, f, 2, positions=pos, planarity_weight=1.0)
    assert plain[0] == plain[72] != plain[36]
    assert planar[0] == planar[36] != planar[72]
    with pytest.raises(InputError, match="needs positions"):
        S.merge_adjacent(ids, u, v, f, 2, planarity_weight=1.0)
    with pytest.raises(InputError, match="positions"):
        S.merge_adjacent(ids, u, v, f, 2, positions=pos[:3], planarity_weight=1.0)
    with pytest.raises(InputError, match="planarity_weight"):
        S.merge_adjacent(ids, u, v, f, 2, positions=pos, planarity_weight=-1.0)


def test_target_not_below_current_is_identity_up_to_relabel():
    ids = np.array([5, 5, 8, -1])
    out = S.merge_adjacent(ids, [0, 1], [1, 2], np.zeros((4, 1)), n_segments=10)
    assert out.tolist() == [0, 0, 1, -1]


@pytest.mark.parametrize("kwargs, match", [
    ({"segment_ids": np.zeros((2, 2), int)}, "1-d integer"),
    ({"features": np.zeros((3, 1))}, r"shape \(4, d\)"),
    ({"features": np.array([[np.nan], [0], [0], [0]])}, "NaN"),
    ({"u": [0, 9], "v": [1, 2]}, r"lie in \[0, 4\)"),
    ({"u": [0], "v": [1, 2]}, "equal lengths"),
    ({"n_segments": 0}, ">= 1"),
    ({"weights": [1, 1, 0, 1]}, "positive"),
])
def test_bad_input_is_named(kwargs, match):
    args = {"segment_ids": np.arange(4), "u": [0, 1], "v": [1, 2],
            "features": np.zeros((4, 1)), "n_segments": 2}
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        S.merge_adjacent(**args)


def test_surface_features_are_orientation_free():
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    f = S.surface_features(normals=n)
    assert np.allclose(f[0], f[1])
    # Frobenius distance of the projectors: perpendicular unit normals are sqrt(2) apart
    # (times the default weight 0.5).
    assert np.isclose(np.linalg.norm(f[0] - f[2]), 0.5 * np.sqrt(2))
    with pytest.raises(InputError, match="rgb, normals or both"):
        S.surface_features()


def test_compute_merges_to_the_requested_count():
    rng = np.random.default_rng(1)
    floor = np.c_[rng.uniform(0, 4, (6000, 2)), np.zeros(6000)]
    wall = np.c_[rng.uniform(0, 4, 3000), np.zeros(3000), rng.uniform(0, 2, 3000)]
    xyz = np.r_[floor, wall]
    rgb = np.r_[np.full((6000, 3), 200), np.full((3000, 3), 40)]
    fine = S.compute(xyz, rgb, seed_resolution=5)
    merged = S.compute(xyz, rgb, seed_resolution=5, n_superpoints=2)
    assert fine.max() + 1 > 2
    assert merged.max() + 1 == 2
    # The two surfaces (different normal and colour) are what is left.
    lab = np.r_[np.zeros(6000, int), np.ones(3000, int)]
    assert S.purity(merged, lab) > 0.97
    with pytest.raises(InputError, match="n_superpoints"):
        S.compute(xyz, rgb, n_superpoints=0)


def test_compute_merge_on_a_sparse_synthetic_room():
    # 20k points over a furnished room: voxels of one surface often do not touch, and some
    # voxels get no normal (NaN from a degenerate neighbourhood). With the 26-adjacency the
    # merge runs out of links (and says so); linking voxels within 3 units reaches the target.
    from logosp.data.synthetic import make_room

    room = make_room(0, n_points=20000, n_frames=1, image_size=(24, 32))
    fine = {"seed_resolution": 5, "n_refine_iterations": 2, "color_threshold": 15,
            "seed_components": True}
    with pytest.warns(UserWarning, match="merge_radius"):
        S.compute(room.xyz, room.rgb, n_superpoints=120, **fine)
    ids = S.compute(room.xyz, room.rgb, n_superpoints=120, merge_radius=3.0, **fine)
    st = S.superpoint_stats(ids)
    assert st["n_superpoints"] == 120 and st["coverage"] > 0.98
    unmerged = S.compute(room.xyz, room.rgb, **fine)
    # Merging absorbs the fragments that would be dropped, at no loss of purity beyond noise.
    assert st["coverage"] > S.superpoint_stats(unmerged)["coverage"] + 0.1
    assert S.purity(ids, room.labels) > S.purity(unmerged, room.labels) - 0.03
