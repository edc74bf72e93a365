"""Chebyshev-filtered Lanczos (``solver="chebyshev"``): agreement, cutoffs, warm starts."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import missing_infra
import scipy.sparse as sp
from sklearn.metrics import adjusted_rand_score

from logosp.exceptions import ConvergenceWarning
from logosp.grouping import (
    GFTGrouper,
    knn_graph,
    knn_search,
    laplacian_eigenpairs,
    make_unit_mixture,
)
from logosp.grouping.eigensolvers import _filter_operators, spectrum_top_count
from logosp.grouping.laplacian import graph_components, normalized_adjacency, trivial_eigenvectors


@pytest.fixture(scope="module")
def graph():
    X, y = make_unit_mixture(3000, 32, 8, noise=0.1, random_state=7)
    ind, dist = knn_search(X, 10)
    return X, y, knn_graph(ind, dist, gamma=1 / 32)


@pytest.fixture(scope="module")
def reference(graph):
    return laplacian_eigenpairs(graph[2], 40, solver="arpack", tol=1e-10)


def _angle_deg(U, W):
    s = np.linalg.svd(U.T @ W, compute_uv=False)
    return float(np.degrees(np.arccos(np.clip(s.min(), -1.0, 1.0))))


def test_chebyshev_agrees_with_tight_arpack(graph, reference):
    got = laplacian_eigenpairs(graph[2], 40, solver="chebyshev", tol=1e-4)
    assert got.solver == "chebyshev"
    np.testing.assert_allclose(got.eigenvalues, reference.eigenvalues, atol=1e-7)
    assert _angle_deg(reference.eigenvectors, got.eigenvectors) < 0.05
    assert got.residuals.max() < 1e-4
    np.testing.assert_allclose(got.eigenvectors.T @ got.eigenvectors, np.eye(40), atol=1e-8)
    # the filter actually ran: a cutoff below the 40th eigenvalue of M = I - L
    f = got.filter
    assert f["attempts"] == 1 and 2 <= f["degree"] <= 30
    assert f["cutoff"] < 1.0 - reference.eigenvalues[-1]
    # and took fewer Lanczos steps than plain ARPACK took operator applications
    plain = laplacian_eigenpairs(graph[2], 40, solver="arpack", tol=1e-4)
    assert f["lanczos_steps"] < plain.n_iter


def test_cutoff_too_high_is_found_out_and_lowered(graph, reference):
    mu_40 = 1.0 - reference.eigenvalues[-1]
    # Only ~10 eigenvalues above this cutoff: the first attempt must fail its check.
    too_high = 1.0 - reference.eigenvalues[9]
    assert too_high > mu_40
    got = laplacian_eigenpairs(graph[2], 40, solver="chebyshev", tol=1e-4, cutoff=too_high)
    assert got.filter["attempts"] > 1 and got.filter["cutoff"] < mu_40
    np.testing.assert_allclose(got.eigenvalues, reference.eigenvalues, atol=1e-7)


def test_cutoff_that_never_works_falls_back_to_arpack(graph, reference):
    with pytest.warns(ConvergenceWarning, match="solved with ARPACK instead"):
        got = laplacian_eigenpairs(graph[2], 40, solver="chebyshev", tol=1e-6,
                                   cutoff=1.0 - 1e-7)
    assert got.solver == "arpack" and got.filter is None
    np.testing.assert_allclose(got.eigenvalues, reference.eigenvalues, atol=1e-6)


def test_warm_start_keeps_the_cold_cutoff(graph, reference):
    X, _, A = graph
    # the next round: the same graph with edge weights perturbed by 3 %
    rng = np.random.default_rng(1)
    B = sp.triu(A, 1).tocoo()
    B.data *= 1.0 + 0.03 * rng.uniform(-1, 1, B.data.size)
    B = (B + B.T).tocsr()
    cold = laplacian_eigenpairs(B, 40, solver="chebyshev", tol=1e-4)
    warm = laplacian_eigenpairs(B, 40, solver="chebyshev", tol=1e-4,
                                init=reference.eigenvectors)
    np.testing.assert_allclose(warm.eigenvalues, cold.eigenvalues, atol=1e-7)
    assert warm.filter["attempts"] == 1
    # the block gives the start vector only: the cutoff is the spectrum count's (the same
    # random stream), as tests/test_warm_start_cutoff.py checks where the block's Ritz
    # values would have given a far lower one
    assert warm.filter["cutoff"] == cold.filter["cutoff"]
    assert _angle_deg(cold.eigenvectors, warm.eigenvectors) < 0.05


def test_disconnected_graph_deflates_each_component():
    # two copies of a mixture graph side by side: two null vectors, deflated
    X, _ = make_unit_mixture(800, 16, 4, noise=0.1, random_state=2)
    ind, dist = knn_search(X, 8)
    A1 = knn_graph(ind, dist, gamma=1 / 16)
    n1 = graph_components(A1)[0]
    A = sp.block_diag([A1, A1 * 1.01], format="csr")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        ref = laplacian_eigenpairs(A, 20, solver="arpack", tol=1e-10)
        got = laplacian_eigenpairs(A, 20, solver="chebyshev", tol=1e-4)
    assert got.n_components == 2 * n1 and got.solver == "chebyshev"
    np.testing.assert_allclose(got.eigenvalues, ref.eigenvalues, atol=1e-7)
    assert np.abs(got.null_space.T @ got.eigenvectors).max() < 1e-6


def test_spectrum_top_count_brackets_the_true_count(graph):
    A = graph[2]
    M, sqrt_d = normalized_adjacency(A, dtype=np.float64)
    _, comp = graph_components(A)
    Y = trivial_eigenvectors(sqrt_d, comp)
    mu = np.sort(np.linalg.eigvalsh(M.toarray() - 2 * Y @ Y.T))[::-1]  # null space -> -1
    ops = _filter_operators(M, Y, np.float64)
    levels, counts = spectrum_top_count(ops.apply, A.shape[0], A.shape[0] - Y.shape[1],
                                        np.random.default_rng(0), steps=64, n_vectors=4,
                                        project=ops.project)
    assert ops.count[0] <= 4 * 64
    assert np.all(np.diff(levels) <= 0) and np.all(np.diff(counts) >= 0)
    # where the estimate says ~80 eigenvalues, the truth is within a factor 2 of it
    j = int(np.searchsorted(counts, 80))
    true = int((mu >= levels[j]).sum())
    assert 40 <= true <= 160, (true, counts[j])


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_filter_step_is_the_recurrence_term(graph, monkeypatch, threads, dtype):
    # out <- M u + alpha u + beta out in place, on row blocks in threads or in one piece
    from logosp.grouping import eigensolvers

    monkeypatch.setattr(eigensolvers, "_REORDER_MIN_NODES", 1)
    monkeypatch.setattr(eigensolvers, "_product_threads", lambda: threads)
    A = graph[2]
    M, sqrt_d = normalized_adjacency(A, dtype=np.float64)
    _, comp = graph_components(A)
    ops = _filter_operators(M, trivial_eigenvectors(sqrt_d, comp), dtype)
    assert len(ops._blocks) == threads
    rng = np.random.default_rng(1)
    u, prev = (rng.standard_normal(A.shape[0]).astype(dtype) for _ in range(2))
    Md = M.astype(np.float64)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == np.float64 else dict(rtol=1e-5, atol=1e-5)
    want = Md @ u + 0.3 * u - 0.7 * prev
    out = prev.copy()
    assert ops.step(u, out, 0.3, -0.7) is out
    np.testing.assert_allclose(out, want, **tol)
    fresh = ops.step(u, np.full_like(u, np.nan), -0.2, 0.0)  # beta 0: out is not read
    np.testing.assert_allclose(fresh, Md @ u - 0.2 * u, **tol)
    np.testing.assert_allclose(ops.apply(u), Md @ u, **tol)
    assert ops.count[0] == 3


@pytest.mark.parametrize("threads", [1, 3])
def test_graph_product_by_row_blocks_is_the_product(graph, monkeypatch, threads):
    # Rayleigh-Ritz and the residual check multiply the graph by blocks of columns on the
    # filter's threads: each thread's rows are one scipy product, so the result is M @ X
    # bit for bit, whatever the number of threads
    from logosp.grouping import eigensolvers

    monkeypatch.setattr(eigensolvers, "_REORDER_MIN_NODES", 1)
    monkeypatch.setattr(eigensolvers, "_product_threads", lambda: threads)
    M, _ = normalized_adjacency(graph[2], dtype=np.float64)
    X = np.random.default_rng(2).standard_normal((M.shape[0], 5))
    got = eigensolvers._graph_product(M, X)
    np.testing.assert_array_equal(got, M @ X)
    assert got.dtype == np.float64 and got.shape == X.shape
    X32 = X[:, :2].astype(np.float32)
    np.testing.assert_array_equal(eigensolvers._graph_product(M, X32), M @ X32)
    dense = M.toarray()  # not CSR: the plain product
    np.testing.assert_allclose(eigensolvers._graph_product(dense, X), dense @ X)


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_public_product_fallback_matches_the_private_kernels(graph, monkeypatch, threads,
                                                             dtype):
    # scipy's private in-place CSR kernels (_sparsetools.csr_matvec / csr_matvecs) are kept
    # for measured speed and memory; without them (None: a scipy that moved them) every
    # product takes the public ``out += B @ x`` / ``out[...] = B @ X``, which must give
    # the same filter steps and block products (up to the summation order's round-off)
    from logosp.grouping import eigensolvers

    if eigensolvers._CSR_MATVEC is None:  # pragma: no cover - present in every scipy
        missing_infra("this scipy has no private CSR kernels (scipy.sparse._sparsetools."
                      "csr_matvec): the fallback is the default and nothing to compare with",
                      "install a scipy that has them (every release so far) or update "
                      "logosp.grouping.eigensolvers to where they moved")
    monkeypatch.setattr(eigensolvers, "_REORDER_MIN_NODES", 1)
    monkeypatch.setattr(eigensolvers, "_product_threads", lambda: threads)
    A = graph[2]
    M, sqrt_d = normalized_adjacency(A, dtype=np.float64)
    Y = trivial_eigenvectors(sqrt_d, graph_components(A)[1])
    rng = np.random.default_rng(3)
    u, prev = (rng.standard_normal(A.shape[0]).astype(dtype) for _ in range(2))
    X = rng.standard_normal((A.shape[0], 6)).astype(dtype)
    Md = M.astype(dtype)

    def run():
        ops = _filter_operators(M, Y, dtype)
        steps = [ops.step(u, prev.copy(), 0.3, -0.7), ops.step(u, np.empty_like(u), -0.2, 0.0)]
        return steps + [eigensolvers._graph_product(Md, X)]

    kernel = run()
    monkeypatch.setattr(eigensolvers, "_CSR_MATVEC", None)
    monkeypatch.setattr(eigensolvers, "_CSR_MATVECS", None)
    public = run()
    tol = dict(rtol=1e-13, atol=1e-13) if dtype == np.float64 else dict(rtol=1e-6, atol=1e-6)
    for k, p in zip(kernel, public):
        assert p.dtype == k.dtype and p.shape == k.shape
        np.testing.assert_allclose(p, k, **tol)
    # the block product is one scipy product either way: bit for bit
    np.testing.assert_array_equal(public[2], kernel[2])


def test_chebyshev_solve_without_the_private_kernels(graph, monkeypatch):
    # the whole filtered solve on the public products: the same pairs as with the kernels
    from logosp.grouping import eigensolvers

    kernel = laplacian_eigenpairs(graph[2], 40, solver="chebyshev", tol=1e-4)
    monkeypatch.setattr(eigensolvers, "_CSR_MATVEC", None)
    monkeypatch.setattr(eigensolvers, "_CSR_MATVECS", None)
    public = laplacian_eigenpairs(graph[2], 40, solver="chebyshev", tol=1e-4)
    assert public.solver == kernel.solver == "chebyshev"
    assert public.filter == kernel.filter  # same cutoff, degree and Lanczos steps
    np.testing.assert_allclose(public.eigenvalues, kernel.eigenvalues, rtol=0, atol=1e-10)
    # vector for vector (canonical signs), not only the same subspace
    np.testing.assert_allclose(public.eigenvectors, kernel.eigenvectors, rtol=0, atol=1e-6)


def test_grouper_default_kNN_solver_is_the_filter(graph):
    X, y, _ = graph
    est = GFTGrouper(n_classes=8, n_groups=12, affinity="knn", gamma=1 / 32, n_patterns=30)
    est.fit(X)
    assert est.solver_ == "chebyshev" and est.solver_info_["degree"] >= 2
    plain = GFTGrouper(n_classes=8, n_groups=12, affinity="knn", gamma=1 / 32, n_patterns=30,
                       solver="arpack", tol=1e-10).fit(X)
    assert plain.solver_info_ is None
    assert adjusted_rand_score(plain.labels_, est.labels_) > 0.99
    assert abs(est.captured_energy_ - plain.captured_energy_) < 1e-3 * plain.captured_energy_
    assert adjusted_rand_score(y, est.labels_) > 0.95


def test_renumbered_graph_gives_the_same_pairs_in_node_order(graph, reference, monkeypatch):
    # Large graphs are solved in a reverse Cuthill-McKee numbering (fast products) and the
    # vectors are written back in node order by the Rayleigh-Ritz step: forcing that path on
    # the small graph must give the reference pairs, row for row.
    import logosp.grouping.eigensolvers as eig

    monkeypatch.setattr(eig, "_REORDER_MIN_NODES", 100)
    assert eig._locality_order(normalized_adjacency(graph[2])[0]) is not None
    got = laplacian_eigenpairs(graph[2], 40, solver="chebyshev", tol=1e-4)
    np.testing.assert_allclose(got.eigenvalues, reference.eigenvalues, atol=1e-7)
    assert _angle_deg(reference.eigenvectors, got.eigenvectors) < 0.05
    # residuals computed on the renumbered graph are those of the node-order vectors
    L = sp.identity(graph[2].shape[0]) - normalized_adjacency(graph[2])[0]
    direct = np.linalg.norm(L @ got.eigenvectors - got.eigenvectors * got.eigenvalues, axis=0)
    np.testing.assert_allclose(got.residuals, direct, rtol=1e-6, atol=1e-12)
    # a well-separated pattern matches the reference entry for entry (canonical signs)
    np.testing.assert_allclose(got.eigenvectors[:, 0], reference.eigenvectors[:, 0], atol=1e-6)


def test_filter_row_blocks_are_views_of_the_graph():
    from logosp.grouping.eigensolvers import _row_block_view

    M = sp.random(300, 300, density=0.05, format="csr", random_state=0)
    X = np.random.default_rng(0).random((300, 3))
    parts = [(0, 120), (120, 120), (120, 300)]
    views = [_row_block_view(M, a, b) for a, b in parts]
    np.testing.assert_array_equal(np.concatenate([v @ X for v in views]), M @ X)
    assert all(np.shares_memory(v.data, M.data) for v in views if v.nnz)
    assert all(np.shares_memory(v.indices, M.indices) for v in views if v.nnz)
    assert [v.shape for v in views] == [(120, 300), (0, 300), (180, 300)]
