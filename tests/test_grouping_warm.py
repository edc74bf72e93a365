"""Block Lanczos eigensolver, warm starts and carrying eigenvectors across rounds."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from sklearn.metrics import adjusted_rand_score

from logosp.exceptions import ConvergenceWarning, InputError
from logosp.grouping import (
    GFTGrouper,
    knn_search,
    knn_graph,
    laplacian_eigenpairs,
    make_unit_mixture,
    transfer_eigenvectors,
)


@pytest.fixture(scope="module")
def graph():
    X, y = make_unit_mixture(1500, 32, 6, noise=0.08, random_state=4)
    ind, dist = knn_search(X, 10)
    return X, y, knn_graph(ind, dist, gamma=1 / 32)


def _angle_deg(U, W):
    s = np.linalg.svd(U.T @ W, compute_uv=False)
    return float(np.degrees(np.arccos(np.clip(s.min(), -1.0, 1.0))))


def test_block_lanczos_agrees_with_arpack(graph):
    _, _, A = graph
    ref = laplacian_eigenpairs(A, 12, solver="arpack", tol=1e-10)
    got = laplacian_eigenpairs(A, 12, solver="block_lanczos", tol=1e-5)
    assert got.solver == "block_lanczos"
    np.testing.assert_allclose(got.eigenvalues, ref.eigenvalues, atol=1e-6)
    assert np.all(got.residuals <= 1e-5)
    assert _angle_deg(ref.eigenvectors, got.eigenvectors) < 0.1
    # orthonormal to float32 round-off, canonical signs
    np.testing.assert_allclose(got.eigenvectors.T @ got.eigenvectors, np.eye(12), atol=1e-5)
    piv = np.abs(got.eigenvectors).argmax(0)
    assert np.all(got.eigenvectors[piv, np.arange(12)] > 0)


def test_block_lanczos_path_graph_analytic():
    # Path graph: normalised Laplacian eigenvalues 1 - cos(pi k / (n - 1)), k = 0..n-1.
    n = 400
    A = sp.diags([np.ones(n - 1), np.ones(n - 1)], [-1, 1], format="csr")
    res = laplacian_eigenpairs(A, 5, solver="block_lanczos", tol=1e-7, matvec_dtype=np.float64)
    expect = 1 - np.cos(np.pi * np.arange(1, 6) / (n - 1))
    np.testing.assert_allclose(res.eigenvalues, expect, atol=1e-9)


def test_warm_start_needs_fewer_iterations_same_answer(graph):
    _, _, A = graph
    cold = laplacian_eigenpairs(A, 12, solver="block_lanczos", tol=1e-5)
    # the next "round": slightly different weights
    rng = np.random.default_rng(0)
    B = A.copy()
    B.data *= rng.uniform(0.97, 1.03, B.data.size)
    B = B.maximum(B.T).tocsr()
    again = laplacian_eigenpairs(B, 12, solver="block_lanczos", tol=1e-5)
    warm = laplacian_eigenpairs(B, 12, solver="block_lanczos", tol=1e-5, init=cold.eigenvectors)
    assert warm.n_iter < again.n_iter
    np.testing.assert_allclose(warm.eigenvalues, again.eigenvalues, atol=1e-6)
    assert _angle_deg(warm.eigenvectors, again.eigenvectors) < 0.5
    with pytest.raises(InputError, match=r"init: expected shape \(1500, k\)"):
        laplacian_eigenpairs(B, 12, solver="block_lanczos", init=np.ones((10, 2)))


def test_grouper_block_lanczos_and_init_eigenvectors(graph):
    X, y, _ = graph
    kw = dict(n_classes=6, n_groups=10, affinity="knn", n_patterns=30, gamma="auto", tol=1e-5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        ref = GFTGrouper(solver="arpack", **kw).fit(X)
        g = GFTGrouper(solver="block_lanczos", **kw).fit(X)
        assert g.solver_ == "block_lanczos"
        assert adjusted_rand_score(ref.labels_, g.labels_) > 0.99
        assert abs(g.captured_energy_ - ref.captured_energy_) < 0.01 * ref.captured_energy_
        Xn = X + 0.01 * np.random.default_rng(1).standard_normal(X.shape).astype(X.dtype)
        cold = GFTGrouper(solver="block_lanczos", **kw).fit(Xn)
        warm = GFTGrouper(solver="block_lanczos", **kw).fit(Xn, init_eigenvectors=g.eigenvectors_)
    assert warm.n_iter_ < cold.n_iter_
    assert adjusted_rand_score(cold.labels_, warm.labels_) > 0.99
    with pytest.raises(InputError, match="init_eigenvectors: expected shape"):
        GFTGrouper(solver="block_lanczos", **kw).fit(X, init_eigenvectors=np.ones((3, 2)))


def test_transfer_eigenvectors_restrict_extend_merge():
    U = np.arange(8.0).reshape(4, 2)
    prev = np.array([0, 0, 1, 1, 2, 3, -1])
    cur = np.array([1, 1, 1, 1, 0, -1, 2])    # rows 0+1 merged into 1; 2 -> 0; new row 2
    out = transfer_eigenvectors(U, prev, cur, 3)
    np.testing.assert_allclose(out, [U[2], (U[0] + U[1]) / 2, [0, 0]])
    with pytest.raises(InputError, match="current_rows: row numbers must lie in"):
        transfer_eigenvectors(U, prev, cur, 2)
    with pytest.raises(InputError, match="one entry per point"):
        transfer_eigenvectors(U, prev, cur[:3], 3)
