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
from logosp.grouping.block_eigen import (
    LocalExecutor,
    block_spectrum_top_count,
    filter_recurrence,
    keep_restarting,
)
from logosp.grouping.laplacian import graph_components, normalized_adjacency, trivial_eigenvectors
from logosp.grouping.row_block import Basis, RowBlock


@pytest.fixture(scope="module")
def graph():
    X, y = make_unit_mixture(3000, 32, 8, noise=0.1, random_state=7)
    ind, dist = knn_search(X, 10)
    return X, y, knn_graph(ind, dist, gamma=1 / 32)


@pytest.fixture(scope="module")
def reference(graph):
    return laplacian_eigenpairs(graph[2], 40, solver="arpack", tol=1e-10)


def _one_block(A, dtype=np.float64, threads=1):
    """The single process's block: the whole normalised graph of ``A`` in one row block."""
    M, sqrt_d = normalized_adjacency(A, dtype=dtype)
    n_comp, comp = graph_components(A)
    Y = trivial_eigenvectors(sqrt_d, comp)
    block = RowBlock.of_graph(sp.csr_matrix(M), Y[np.arange(A.shape[0]), comp], comp, n_comp,
                              threads=threads)
    return block, M, Y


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
    block, M, Y = _one_block(A)
    mu = np.sort(np.linalg.eigvalsh(M.toarray() - 2 * Y @ Y.T))[::-1]  # null space -> -1
    levels, counts, products = block_spectrum_top_count(
        LocalExecutor([block]), A.shape[0] - Y.shape[1], seed=0, steps=64, n_vectors=4)
    assert products <= 4 * 64
    assert np.all(np.diff(levels) <= 0) and np.all(np.diff(counts) >= 0)
    # where the estimate says ~80 eigenvalues, the truth is within a factor 2 of it
    j = int(np.searchsorted(counts, 80))
    true = int((mu >= levels[j]).sum())
    assert 40 <= true <= 160, (true, counts[j])


@pytest.mark.parametrize("degree", [1, 2, 7, 30])
def test_filter_recurrence_is_the_scaled_chebyshev_polynomial(degree):
    # the in-place recurrence's last vector is scale * T_degree((M - c) / e) x
    rng = np.random.default_rng(degree)
    Q = np.linalg.qr(rng.standard_normal((40, 40)))[0]
    lam = np.linspace(-1.0, 1.0, 40)
    M = (Q * lam) @ Q.T
    a = 0.6
    e, c = (a + 1.0) / 2.0, (a - 1.0) / 2.0
    steps, scale = filter_recurrence(degree, e, c)
    assert len(steps) == degree and steps[0][1] == 0.0
    x = rng.standard_normal(40)
    prev, u = None, x
    for alpha, beta in steps:
        new = M @ u + alpha * u + (beta * prev if beta else 0.0)
        prev, u = u, new
    T = np.polynomial.chebyshev.chebval((lam - c) / e, [0.0] * degree + [1.0])
    np.testing.assert_allclose(u, scale * ((Q * T) @ (Q.T @ x)), rtol=1e-10,
                               atol=1e-12 * scale)


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_filter_step_is_the_recurrence_term(graph, threads, dtype):
    # lz_t1 <- M lz_t1 + alpha lz_t1 + beta lz_t0 in place, on row ranges in threads or in
    # one piece (the single process's block; its products in the graph's dtype)
    block, M, _ = _one_block(graph[2], dtype=dtype, threads=threads)
    rng = np.random.default_rng(1)
    u, prev = (rng.standard_normal(M.shape[0]).astype(dtype) for _ in range(2))
    Md = M.astype(np.float64)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == np.float64 else dict(rtol=1e-5, atol=1e-5)
    block.basis[Basis.LZ_T1], block.basis[Basis.LZ_T0] = u.copy(), prev.copy()
    assert block.filter_recv((0.3, -0.7), None, []) is None
    assert len(block._split[0]) == threads
    out = block.basis[Basis.LZ_T1]
    assert out.dtype == dtype
    np.testing.assert_allclose(out, Md @ u + 0.3 * u - 0.7 * prev, **tol)
    np.testing.assert_array_equal(block.basis[Basis.LZ_T0], u)
    # beta 0 (a filter's first step): the previous vector is not read
    block.basis[Basis.LZ_T1], block.basis[Basis.LZ_T0] = u.copy(), np.full_like(u, np.nan)
    block.filter_recv((-0.2, 0.0), None, [])
    np.testing.assert_allclose(block.basis[Basis.LZ_T1], Md @ u - 0.2 * u, **tol)


def test_one_block_with_threads_or_not_gives_the_same_pairs(graph, monkeypatch):
    # the single process's block on 1 or 3 threads: each thread's rows are the same scipy
    # products, so the solve is the same to round-off, cutoff, degree and steps included
    import logosp.grouping.eigensolvers as eig

    monkeypatch.setattr(eig, "_REORDER_MIN_NODES", 100)
    got = {}
    for threads in (1, 3):
        monkeypatch.setattr(eig, "_product_threads", lambda t=threads: t)
        got[threads] = laplacian_eigenpairs(graph[2], 40, solver="chebyshev", tol=1e-4)
    assert got[1].filter == got[3].filter
    np.testing.assert_allclose(got[3].eigenvalues, got[1].eigenvalues, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[3].eigenvectors, got[1].eigenvectors, rtol=0, atol=1e-8)


def test_restarts_go_on_past_the_cap_only_while_the_count_grows():
    # the rule itself: up to the cap always; past it while one of the last three cycles
    # set a new high of the converged count, up to 3x the cap; never past a cap the caller
    # gave
    assert keep_restarting(11, [5, 5, 5], 12, hard=False)
    assert keep_restarting(12, [33, 41, 51, 69], 12, hard=False)
    assert keep_restarting(12, [30, 38, 34, 36, 39], 12, hard=False)  # a noisy count
    assert not keep_restarting(12, [33, 41, 51, 69], 12, hard=True)
    assert not keep_restarting(12, [2, 50, 49, 50, 48], 12, hard=False)  # stalled
    assert not keep_restarting(36, [90, 95, 99, 99.5], 12, hard=False)  # hard limit
    assert not keep_restarting(12, [50, 60], 12, hard=False)  # too few cycles to tell


def test_soft_restart_cap_is_extended_for_a_growing_count(graph, reference, monkeypatch):
    # with the default cap lowered to three restarts, a solve that needs more (a tight tol)
    # finishes on the growth rule; the same cap given as max_iter is hard: every attempt
    # runs out of it
    import logosp.grouping.eigensolvers as eig

    monkeypatch.setattr(eig, "_FILTER_MAX_RESTARTS", 3)
    got = laplacian_eigenpairs(graph[2], 40, solver="chebyshev", tol=1e-9)
    assert got.solver == "chebyshev" and got.filter["iterations"] > 3
    assert got.filter["attempts"] == 1
    np.testing.assert_allclose(got.eigenvalues, reference.eigenvalues, atol=1e-9)
    from logosp.grouping.block_eigen import filtered_lanczos_eigenpairs

    block, _, Y = _one_block(graph[2])
    mu, info = filtered_lanczos_eigenpairs(LocalExecutor([block]), 40,
                                           n_avail=graph[2].shape[0] - Y.shape[1], tol=1e-9,
                                           max_iter=3, seed=0)
    assert mu is None and info["iterations"] == 3 * 3  # three attempts of three restarts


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
    rng = np.random.default_rng(3)
    u, prev = (rng.standard_normal(A.shape[0]).astype(dtype) for _ in range(2))
    X = rng.standard_normal((A.shape[0], 6)).astype(dtype)

    def run():
        block, M, _ = _one_block(A, dtype=dtype, threads=threads)
        out = []
        for coefs in ((0.3, -0.7), (-0.2, 0.0)):
            block.basis[Basis.LZ_T1], block.basis[Basis.LZ_T0] = u.copy(), prev.copy()
            block.filter_recv(coefs, None, [])
            out.append(block.basis[Basis.LZ_T1])
        return out + [eigensolvers._graph_product(sp.csr_matrix(M), X),
                      block._product(X, X[:0], wide_torch=False)]

    kernel = run()
    monkeypatch.setattr(eigensolvers, "_CSR_MATVEC", None)
    monkeypatch.setattr(eigensolvers, "_CSR_MATVECS", None)
    public = run()
    tol = dict(rtol=1e-13, atol=1e-13) if dtype == np.float64 else dict(rtol=1e-6, atol=1e-6)
    for k, p in zip(kernel, public):
        assert p.dtype == k.dtype and p.shape == k.shape
        np.testing.assert_allclose(p, k, **tol)
    # the block products are one scipy product either way: bit for bit
    np.testing.assert_array_equal(public[2], kernel[2])
    np.testing.assert_array_equal(public[3], kernel[3])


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


def test_one_block_of_a_graph_refuses_mismatched_input(graph):
    from logosp.exceptions import InputError

    block, M, Y = _one_block(graph[2])
    N = M.shape[0]
    ynull, comp = block.ynull, block.comp
    with pytest.raises(InputError, match="square sparse matrix"):
        RowBlock.of_graph(sp.csr_matrix(M)[:, :-1], ynull, comp, 1)
    with pytest.raises(InputError, match="square sparse matrix"):
        RowBlock.of_graph(M.toarray(), ynull, comp, 1)
    with pytest.raises(InputError, match=rf"ynull: expected shape \({N},\)"):
        RowBlock.of_graph(sp.csr_matrix(M), ynull[:-1], comp, 1)
    with pytest.raises(InputError, match=rf"orig: expected shape \({N},\)"):
        RowBlock.of_graph(sp.csr_matrix(M), ynull, comp, 1, orig=np.arange(N + 1))
