"""The Ray-sharded kNN equals the in-process one; the grouper runs on it unchanged."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from logosp.exceptions import ConvergenceWarning
from logosp.grouping import GFTGrouper, build_knn_index, knn_search, make_unit_mixture

pytestmark = pytest.mark.ray


@pytest.mark.parametrize("params", [dict(index="exact", reduce_dim=None),
                                    dict(index="ivf", reduce_dim=8, nlist=16, nprobe=4)])
def test_sharded_knn_equals_in_process(ray_local, params):
    from logosp.distributed.knn import sharded_knn_search

    X, _ = make_unit_mixture(1200, 32, 5, noise=0.1, random_state=3)
    ref_i, ref_d = knn_search(X, 8, block_size=256, **params)
    ind, dist = sharded_knn_search(X, 8, block_size=256, num_workers=2, **params)
    np.testing.assert_array_equal(ind, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-5, atol=1e-6)
    # a prebuilt index is put in the object store as is
    idx = build_knn_index(X, 8, block_size=256, **params)
    ind2, _ = sharded_knn_search(idx, num_workers=2)
    np.testing.assert_array_equal(ind2, ref_i)


def test_grouper_with_sharded_knn(ray_local):
    from logosp.distributed.knn import sharded_knn_search

    X, _ = make_unit_mixture(800, 32, 4, noise=0.08, random_state=4)
    kw = dict(n_classes=4, n_groups=6, affinity="knn", n_neighbors=8, n_patterns=16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        a = GFTGrouper(**kw).fit(X)
        b = GFTGrouper(**kw, knn_search=sharded_knn_search).fit(X)
    np.testing.assert_array_equal(a.labels_, b.labels_)
