"""A warm start never costs the filtered Lanczos more than a cold start: the carried
patterns give only the start vector, the filter's cutoff is the cold rule's (the spectrum
count's), on the single process and on the row blocks alike.

The case: the previous round's patterns are those of features that moved (Gaussian noise 0.1
per dimension, renormalised), a worse basis of this graph's wanted end than in
``test_distributed_warm_start.py``; their 40th Ritz value on this graph is ~-0.10 where the
40th eigenvalue of ``M`` is 0.54. The rule before 2026-12-24 (that Ritz value, lowered by
5 % of the window, as the cutoff: -0.147 against the count's 0.471) took 206 Lanczos steps
here against the cold fit's 105 (at 100,000 rows such a cutoff ran out of restarts and fell
back to ARPACK)."""

from __future__ import annotations

import numpy as np
import pytest

from logosp.grouping import knn_graph, knn_search, laplacian_eigenpairs, make_unit_mixture
from logosp.grouping.block_eigen import LocalExecutor
from logosp.grouping.block_gft import WarmStart, fit_blocks
from logosp.grouping.row_block import RowBlock

pytestmark = pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")

N_PAIRS = 40
KW = {"n_classes": 8, "n_groups": 10, "n_neighbors": 10, "n_patterns": N_PAIRS,
      "gamma": 1 / 32, "pattern_weighting": "amplitude", "tol": 1e-4}


def _graph(X):
    ind, dist = knn_search(X, 10)
    return knn_graph(ind, dist, gamma=1 / 32)


@pytest.fixture(scope="module")
def moved():
    """This round's features (3000 x 32) and the previous round's patterns: the 40 lowest
    eigenvectors of the graph of features that moved."""
    X, _ = make_unit_mixture(3000, 32, 8, noise=0.1, random_state=7)
    prev = X + 0.1 * np.random.default_rng(1).standard_normal(X.shape).astype(X.dtype)
    prev /= np.linalg.norm(prev, axis=1, keepdims=True)
    init = laplacian_eigenpairs(_graph(prev), N_PAIRS, solver="chebyshev",
                                tol=1e-4).eigenvectors
    return X, init


def test_warm_start_keeps_the_cold_cutoff_and_steps(moved):
    X, init = moved
    A = _graph(X)
    cold = laplacian_eigenpairs(A, N_PAIRS, solver="chebyshev", tol=1e-4)
    warm = laplacian_eigenpairs(A, N_PAIRS, solver="chebyshev", tol=1e-4, init=init)
    assert cold.solver == warm.solver == "chebyshev"
    np.testing.assert_allclose(warm.eigenvalues, cold.eigenvalues, atol=1e-7)
    # the spectrum count's cutoff (the same random stream), not the carried patterns'
    assert warm.filter["cutoff"] == cold.filter["cutoff"]
    assert warm.filter["degree"] == cold.filter["degree"]
    assert warm.filter["attempts"] == 1
    assert warm.filter["lanczos_steps"] <= cold.filter["lanczos_steps"], (warm.filter,
                                                                          cold.filter)
    assert warm.n_iter <= cold.n_iter


def _blocks(X, init, n_blocks):
    shards = np.array_split(X, n_blocks)
    offs = np.concatenate([[0], np.cumsum([len(s) for s in shards])]).astype(int)
    sources = [[(i, int(offs[i]), s, None)] for i, s in enumerate(shards)]
    warm = None if init is None else WarmStart(
        [[(int(offs[i]), len(s), init[offs[i]:offs[i + 1]])] for i, s in enumerate(shards)],
        init.shape[1])
    ex = LocalExecutor([RowBlock(i, n_blocks) for i in range(n_blocks)])
    return fit_blocks(ex, sources, n_features=X.shape[1], warm_start=warm, **KW)


def test_row_blocks_warm_start_keeps_the_cold_cutoff_and_steps(moved):
    X, init = moved
    cold = _blocks(X, None, 2)
    warm = _blocks(X, init, 2)
    info, ref = warm["eigensolver"], cold["eigensolver"]
    assert info["warm_columns"] == N_PAIRS and "warm_columns" not in ref
    assert info["cutoff"] == ref["cutoff"] and info["degree"] == ref["degree"]
    assert info["attempts"] == 1
    assert info["lanczos_steps"] <= ref["lanczos_steps"], (info, ref)
    np.testing.assert_allclose(warm["eigenvalues"], cold["eigenvalues"], atol=1e-8)
    np.testing.assert_array_equal(warm["labels"], cold["labels"])
