import numpy as np
import pytest

from logosp.exceptions import InputError
from logosp.grouping.superpoint_table import (assign_points, build_superpoint_table,
                                               kmeans_centroids, normalize_rows,
                                               pool_superpoint_features)


def test_pool_means_valid_points_only():
    ids = np.array([0, 0, 1, 1, -1, 2])
    feats = np.array([[1, 0], [3, 0], [0, 2], [5, 5], [9, 9], [1, 1]], np.float32)
    mask = np.array([1, 1, 1, 0, 1, 0], bool)
    pooled, counts, sizes = pool_superpoint_features(ids, feats, mask)
    np.testing.assert_allclose(pooled[0], [1, 0])
    np.testing.assert_allclose(pooled[1], [0, 1])
    np.testing.assert_allclose(pooled[2], [0, 0])  # no valid point
    np.testing.assert_array_equal(counts, [2, 1, 0])
    np.testing.assert_array_equal(sizes, [2, 2, 1])
    with pytest.raises(InputError, match=r"\(N, D\)"):
        pool_superpoint_features(ids, feats[:3])


def test_table_skips_featureless_superpoints():
    a = pool_superpoint_features(np.array([0, 1]), np.eye(2, dtype=np.float32), [1, 0])
    b = pool_superpoint_features(np.array([0, 0]), np.eye(2, dtype=np.float32), [1, 1])
    t = build_superpoint_table([a, b], ["a", "b"])
    assert len(t) == 2
    np.testing.assert_array_equal(t.scene, [0, 1])
    np.testing.assert_array_equal(t.local_id, [0, 0])
    np.testing.assert_array_equal(t.rows_of(1), [1])
    with pytest.raises(InputError, match="no superpoint has a feature"):
        build_superpoint_table([pool_superpoint_features(np.array([0]), np.ones((1, 2)), [0])],
                               ["x"])


def test_assign_points_fallbacks():
    ids = np.array([0, 0, -1, -1, 1])
    sp_labels = np.array([1, -1])
    feats = np.array([[0, 0], [0, 0], [1, 0], [0, 0], [0, 1]], np.float32)
    mask = np.array([1, 1, 1, 0, 1], bool)
    cent = normalize_rows(np.array([[1, 0], [0, 1]]))
    xyz = np.array([[0, 0, 0], [0.1, 0, 0], [5, 0, 0], [0.05, 0, 0], [9, 9, 9]], np.float32)
    out = assign_points(ids, sp_labels, feats, mask, cent, xyz)
    # sp label; sp label; cosine -> 0; nearest labelled neighbour (point 0/1 -> 1); cosine -> 1
    np.testing.assert_array_equal(out, [1, 1, 0, 1, 1])


def test_kmeans_centroids_seeded():
    rng = np.random.default_rng(0)
    x = normalize_rows(np.concatenate([rng.normal(c, 0.05, (30, 4)) for c in np.eye(4)]))
    l1, c1 = kmeans_centroids(x, 4, random_state=3)
    l2, c2 = kmeans_centroids(x, 4, random_state=3)
    np.testing.assert_array_equal(l1, l2)
    np.testing.assert_allclose(np.linalg.norm(c1, axis=1), 1, atol=1e-6)
    assert len(np.unique(l1[:30])) == 1 and len(np.unique(l1)) == 4
    with pytest.raises(InputError, match="at least as many superpoints"):
        kmeans_centroids(x[:3], 4)
