"""kNN search, graph, Laplacian and eigensolver properties (no estimator)."""

from __future__ import annotations

import logging
import pickle
import sys
import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import laplacian as csgraph_laplacian

from logosp.exceptions import ConvergenceWarning, InputError
from logosp.grouping import (
    build_knn_index,
    canonical_sign,
    dense_affinity,
    knn_graph,
    knn_recall,
    knn_search,
    laplacian_eigenpairs,
    make_unit_mixture,
    normalized_laplacian,
)


def ring(n: int) -> sp.csr_matrix:
    i = np.arange(n)
    W = sp.coo_matrix((np.ones(n), (i, (i + 1) % n)), shape=(n, n))
    return (W + W.T).tocsr()


def path(n: int) -> sp.csr_matrix:
    i = np.arange(n - 1)
    W = sp.coo_matrix((np.ones(n - 1), (i, i + 1)), shape=(n, n))
    return (W + W.T).tocsr()


# ------------------------------------------------------------------------------- knn search
def brute_knn(X, k):
    d2 = ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return order, np.sqrt(np.take_along_axis(d2, order, axis=1))


@pytest.mark.parametrize("index", ["exact", "flat", "hnsw"])
def test_knn_matches_brute_force(index):
    X = np.random.default_rng(0).normal(size=(300, 12)).astype(np.float32)
    ind, dist = knn_search(X, 7, index=index, reduce_dim=None)
    ref_i, ref_d = brute_knn(X.astype(np.float64), 7)
    assert knn_recall(ind, ref_i) >= (1.0 if index != "hnsw" else 0.95)
    if index != "hnsw":
        np.testing.assert_array_equal(ind, ref_i)
        np.testing.assert_allclose(dist, ref_d, rtol=1e-4, atol=1e-5)
    assert (ind != np.arange(300)[:, None]).all()  # never itself


def test_exact_search_in_tiles_matches_brute_force_in_any_tile_order():
    # 261 rows in blocks of 64: five tiles a side, the last block (5 rows) narrower than the
    # 8 candidates a tile gives each row
    from logosp.grouping.knn_graph import ExactMerge

    X = np.random.default_rng(4).normal(size=(261, 10)).astype(np.float32)
    idx = build_knn_index(X, 7, index="exact", block_size=64)
    ind, dist = knn_search(idx)
    ref_i, ref_d = brute_knn(X.astype(np.float64), 7)
    np.testing.assert_array_equal(ind, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-4, atol=1e-5)
    # the row-by-row search agrees
    rows = np.array([0, 63, 64, 200, 260])
    np.testing.assert_array_equal(idx.search_rows(rows)[0], ind[rows])
    # tiles computed in another order (as Ray tasks finish) give the same lists
    merge, got = ExactMerge(idx), np.full_like(ind, -2)
    blocks = []
    for i in reversed(range(len(merge.bounds))):
        pieces = idx.exact_tiles(i)
        assert {(t, s) for t, s, *_ in pieces} == (
            {(i, j) for j in range(i, 5)} | {(j, i) for j in range(i + 1, 5)})
        for r, i_, _ in merge.add(pieces[::-1]):
            got[r] = i_
            blocks.append(int(r[0]) // 64)
    assert sorted(blocks) == [0, 1, 2, 3, 4]  # each block once
    np.testing.assert_array_equal(got, ind)
    # in order, block i is answered with task i (the pieces of later blocks wait)
    merge = ExactMerge(idx)
    assert [int(r[0]) for r, *_ in merge.add(idx.exact_tiles(0))] == [0]
    assert [int(r[0]) for r, *_ in merge.add(idx.exact_tiles(1))] == [64]
    with pytest.raises(InputError, match="exact"):
        build_knn_index(X, 7, index="flat").exact_tiles(0)


def test_knn_reduced_search_reranks_in_full_dimension():
    X, y = make_unit_mixture(2000, 64, 5, noise=0.05, random_state=1)
    ind, dist = knn_search(X, 10, index="ivf", reduce_dim=16, nprobe=8)
    # distances are recomputed in the full dimension
    full = np.linalg.norm(X[ind] - X[:, None, :], axis=2)
    np.testing.assert_allclose(dist, full, rtol=1e-4, atol=1e-5)
    assert (np.diff(dist, axis=1) >= -1e-6).all()  # nearest first
    assert (y[ind] == y[:, None]).mean() > 0.99  # neighbours stay in their cluster


def test_knn_index_pickles_and_blocks_cover_rows():
    X = np.random.default_rng(2).normal(size=(500, 8)).astype(np.float32)
    idx = build_knn_index(X, 5, index="ivf", reduce_dim=None, block_size=128, nlist=16)
    assert idx.blocks()[0] == (0, 128) and idx.blocks()[-1] == (384, 500)
    clone = pickle.loads(pickle.dumps(idx))
    a = idx.search(100, 200)
    b = clone.search(100, 200)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_knn_query_order_covers_rows_and_answers_do_not_depend_on_it():
    # The IVF search runs cell by cell (query_order); every row's answer is its own, so the
    # cell-ordered blocks of knn_search give the lists of a row-by-row search.
    X, _ = make_unit_mixture(3000, 48, 6, noise=0.1, random_state=3)
    idx = build_knn_index(X, 6, index="ivf", reduce_dim=12, nlist=24, nprobe=4, block_size=700)
    order = idx.query_order()
    assert order.dtype == np.int64 and np.array_equal(np.sort(order), np.arange(3000))
    assert not np.array_equal(order, np.arange(3000))  # really reordered
    blocks = idx.query_blocks()
    assert [b.size for b in blocks] == [700] * 4 + [200]
    ind, dist = knn_search(idx)
    rows = np.array([5, 2999, 17, 1024, 0])
    for r, (i, d) in zip(rows, zip(*idx.search_rows(rows))):
        np.testing.assert_array_equal(i, ind[r])
        np.testing.assert_array_equal(d, dist[r])
    a = idx.search(100, 300)  # a contiguous range, as search_rows
    np.testing.assert_array_equal(a[0], ind[100:300])
    with pytest.raises(InputError, match="rows"):
        idx.search_rows([3000])
    exact = build_knn_index(X, 6, index="exact")
    np.testing.assert_array_equal(exact.query_order(), np.arange(3000))


@pytest.mark.parametrize("index", ["exact", "ivf"])
def test_knn_search_of_read_only_rows_warns_nothing(index):
    # memory-mapped shards are read-only; torch's "not writable" warning must not reach users
    X = np.random.default_rng(6).normal(size=(400, 16)).astype(np.float32)
    X.setflags(write=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ind, _ = knn_search(X, 5, index=index, reduce_dim=8 if index == "ivf" else None,
                            nlist=8)
    assert ind.shape == (400, 5)
    assert not [w for w in caught if "not writable" in str(w.message)]


def test_full_distances_match_numpy_and_mark_invalid():
    from logosp.grouping.knn_graph import full_distances

    rng = np.random.default_rng(4)
    F = rng.normal(size=(400, 33)).astype(np.float32)
    F.setflags(write=False)  # read-only input (a memory-mapped shard) is fine
    q = rng.normal(size=(50, 33)).astype(np.float32)
    rows = rng.integers(0, 400, size=(50, 9))
    valid = rng.random((50, 9)) > 0.2
    d2 = full_distances(F, np.where(valid, rows, 10**6), q, valid)  # invalid: any value
    ref = ((F[rows].astype(np.float64) - q[:, None, :]) ** 2).sum(-1)
    np.testing.assert_allclose(d2[valid], ref[valid], rtol=1e-5, atol=1e-5)
    assert np.isinf(d2[~valid]).all() and d2.dtype == np.float32
    np.testing.assert_allclose(full_distances(F, rows, q), ref, rtol=1e-5, atol=1e-5)
    with pytest.raises(InputError, match="not a row of F"):
        full_distances(F, np.full((50, 9), 400), q)
    assert full_distances(F, rows[:0], q[:0]).shape == (0, 9)


def test_knn_bad_input():
    X = np.zeros((10, 3), np.float32)
    with pytest.raises(InputError, match="n_neighbors"):
        knn_search(X, 10)
    with pytest.raises(InputError, match="index"):
        knn_search(X, 2, index="annoy")
    with pytest.raises(InputError, match="expected a numeric array"):
        knn_search(np.full((10, 3), "a"), 2)
    Xi = np.random.default_rng(0).integers(0, 50, size=(30, 4))
    np.testing.assert_array_equal(knn_search(Xi, 3)[0], knn_search(Xi.astype(np.float32), 3)[0])


def test_knn_graph_symmetric_union():
    ind = np.array([[1], [2], [1]])
    dist = np.array([[1.0], [2.0], [2.0]])
    W = knn_graph(ind, dist, gamma=0.5).toarray()
    np.testing.assert_allclose(W, W.T)
    assert W[0, 1] == pytest.approx(np.exp(-0.5)) and W[1, 0] == W[0, 1]
    assert W[1, 2] == pytest.approx(np.exp(-1.0))
    assert W[0, 2] == 0 and np.all(np.diag(W) == 0)
    # -1 entries (too few neighbours found) are skipped
    W2 = knn_graph(np.array([[1], [-1]]), np.array([[1.0], [np.inf]]), gamma=1.0)
    assert W2.nnz == 2


# ------------------------------------------------------------------------------ Laplacian
def test_laplacian_matches_scipy_csgraph():
    X, _ = make_unit_mixture(60, 8, 3, random_state=3, dtype=np.float64)
    A = dense_affinity(X, 1.0)
    assert np.all(np.diag(A) == 0)
    ref = np.exp(-np.linalg.norm(X[:, None] - X[None], axis=2))
    np.fill_diagonal(ref, 1.0)  # the authors' A has exp(0) = 1 on the diagonal ...
    # ... which csgraph.laplacian(normed=True) ignores, as we do
    np.testing.assert_allclose(normalized_laplacian(A), csgraph_laplacian(ref, normed=True),
                               atol=1e-12)
    L = normalized_laplacian(sp.csr_matrix(A)).toarray()
    np.testing.assert_allclose(L, L.T, atol=1e-14)
    np.testing.assert_allclose(np.diag(L), 1.0)


def test_normalized_adjacency_drops_diagonal_zeros_and_sums_duplicates():
    from logosp.grouping.laplacian import normalized_adjacency

    rng = np.random.default_rng(5)
    B = sp.random(40, 40, density=0.15, random_state=5, format="coo")
    B = (B + B.T).tocoo()
    # a diagonal entry, an explicit zero and a duplicate (summed, as CSR does)
    r = np.concatenate([B.row, [3, 5, 8, 8]])
    c = np.concatenate([B.col, [3, 6, 9, 9]])
    v = np.concatenate([B.data, [0.7, 0.0, 0.2, 0.3]])
    r, c, v = np.concatenate([r, c]), np.concatenate([c, r]), np.concatenate([v, v])
    A = sp.coo_matrix((v, (r, c)), shape=(40, 40)).tocsr()
    A.sort_indices()
    A.data[rng.random(A.nnz) < 0.05] = 0.0  # explicit zeros kept in the structure
    for dtype in (None, np.float32):
        M, sqrt_d = normalized_adjacency(A, dtype=dtype)
        dense = A.toarray()
        np.testing.assert_allclose(sqrt_d, np.sqrt(dense.sum(1) - np.diag(dense)))
        inv = np.where(sqrt_d > 0, 1 / np.where(sqrt_d > 0, sqrt_d, 1), 0)
        ref = dense * inv[:, None] * inv[None, :]
        np.fill_diagonal(ref, 0.0)
        assert M.dtype == (np.float32 if dtype else A.dtype) and M.has_sorted_indices
        np.testing.assert_allclose(M.toarray(), ref, rtol=1e-6)
        assert (M.diagonal() == 0).all() and (M.data != 0).all()  # none stored
        M.check_format(full_check=True)


def test_isolated_node_has_zero_row():
    A = np.zeros((3, 3))
    A[0, 1] = A[1, 0] = 1.0
    L = normalized_laplacian(A)
    np.testing.assert_allclose(L, csgraph_laplacian(A, normed=True))
    assert np.all(L[2] == 0)


# ---------------------------------------------------------------------------- eigensolvers
@pytest.mark.parametrize("solver", ["arpack", "lobpcg", "eigh"])
def test_ring_spectrum_analytic(solver):
    n, k = 120, 6
    expect = np.sort(1 - np.cos(2 * np.pi * np.arange(n) / n))[1:k + 1]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        res = laplacian_eigenpairs(ring(n), k, solver=solver, tol=1e-10, max_iter=2000,
                                   random_state=0)
    np.testing.assert_allclose(res.eigenvalues, expect, atol=1e-6)
    assert res.n_components == 1
    L = normalized_laplacian(ring(n))
    R = L @ res.eigenvectors - res.eigenvectors * res.eigenvalues
    assert np.abs(R).max() < 1e-5
    np.testing.assert_allclose(res.eigenvectors.T @ res.eigenvectors, np.eye(k), atol=1e-6)


@pytest.mark.parametrize("solver", ["arpack", "lobpcg"])
def test_path_eigenvectors_agree_with_dense_under_canonical_sign(solver):
    n, k = 200, 4
    expect = (1 - np.cos(np.pi * np.arange(n) / (n - 1)))[1:k + 1]
    dense = laplacian_eigenpairs(path(n), k, solver="eigh")
    res = laplacian_eigenpairs(path(n), k, solver=solver, tol=1e-10, max_iter=5000,
                               preconditioner="amg" if solver == "lobpcg" else None)
    np.testing.assert_allclose(dense.eigenvalues, expect, atol=1e-10)
    np.testing.assert_allclose(res.eigenvalues, expect, atol=1e-7)
    np.testing.assert_allclose(res.eigenvectors, dense.eigenvectors, atol=1e-4)  # same signs


def test_amg_without_pyamg_names_the_extra(monkeypatch):
    from logosp.grouping import GFTGrouper

    monkeypatch.setitem(sys.modules, "pyamg", None)  # `import pyamg` raises ImportError
    with pytest.raises(InputError, match=r'pip install "logosp\[amg\]"'):
        laplacian_eigenpairs(path(50), 3, solver="lobpcg", preconditioner="amg")
    # The grouper says so before it builds the kNN graph (its costly part).
    X, _ = make_unit_mixture(60, 8, 3, random_state=0)
    g = GFTGrouper(n_classes=3, n_groups=3, affinity="knn", n_neighbors=5, n_patterns=4,
                   solver="lobpcg", preconditioner="amg")
    with pytest.raises(InputError, match=r"logosp\[amg\]"):
        g.fit(X)
    # Only preconditioner="amg" needs it: the other solvers run as before.
    assert laplacian_eigenpairs(path(50), 3, solver="lobpcg").eigenvalues.shape == (3,)


def weighted_path(n, seed):
    i = np.arange(n - 1)
    w = np.random.default_rng(seed).uniform(0.5, 1.5, n - 1)
    W = sp.coo_matrix((w, (i, i + 1)), shape=(n, n))
    return (W + W.T).tocsr()


@pytest.mark.parametrize("solver", ["arpack", "lobpcg"])
def test_disconnected_graph_removes_each_constant_vector(solver, caplog):
    W = sp.block_diag([weighted_path(40, 1), weighted_path(70, 2)]).tocsr()
    # 2 components for 3 pairs: removed exactly, reported as an INFO line, not a warning
    with warnings.catch_warnings(), caplog.at_level(logging.INFO, logger="logosp.grouping"):
        warnings.simplefilter("error", ConvergenceWarning)
        res = laplacian_eigenpairs(W, 3, solver=solver, tol=1e-10, max_iter=3000)
    notes = [r for r in caplog.records if "graph is not connected: 2 components" in r.message]
    assert len(notes) == 1 and notes[0].levelno == logging.INFO
    assert res.n_components == 2
    ref = np.linalg.eigvalsh(normalized_laplacian(W).toarray())
    assert np.abs(ref[:2]).max() < 1e-12  # two zero eigenvalues, one per component
    np.testing.assert_allclose(res.eigenvalues, ref[2:5], atol=1e-7)
    assert np.abs(res.null_space.T @ res.eigenvectors).max() < 1e-8


def test_disconnected_graph_with_more_components_than_pairs_warns():
    W = sp.block_diag([weighted_path(30 + 10 * k, k) for k in range(3)]).tocsr()
    with pytest.warns(ConvergenceWarning, match="3 components.*more components than the n=2"):
        res = laplacian_eigenpairs(W, 2, solver="arpack", tol=1e-10)
    assert res.n_components == 3
    # given the components, the caller reports them: nothing here
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        laplacian_eigenpairs(W, 2, solver="arpack", tol=1e-10,
                             components=(res.n_components, res.component_labels))


def test_small_problem_goes_dense_with_an_info_line(caplog):
    # the documented route for a small graph: one INFO line, no warning
    with warnings.catch_warnings(), caplog.at_level(logging.INFO, logger="logosp.grouping"):
        warnings.simplefilter("error", ConvergenceWarning)
        res = laplacian_eigenpairs(ring(12), 4, solver="arpack")
    assert res.solver == "eigh"
    notes = [r for r in caplog.records if "dense eigh" in r.message]
    assert len(notes) == 1
    assert notes[0].levelno == logging.INFO and notes[0].name == "logosp.grouping.eigensolvers"
    assert notes[0].message == ("small problem (12 nodes for 4 eigenpairs): solved with dense "
                                "eigh instead of arpack")


def test_eigenpairs_bad_input():
    with pytest.raises(InputError, match="solver"):
        laplacian_eigenpairs(ring(50), 3, solver="shift-invert")
    with pytest.raises(InputError, match="nontrivial"):
        laplacian_eigenpairs(ring(50), 50, solver="eigh")
    with pytest.raises(InputError, match="square"):
        laplacian_eigenpairs(sp.csr_matrix((3, 4)), 1)


def test_canonical_sign_rule():
    U = np.array([[0.5, -0.5, 0.0], [-0.5, 0.5, -2.0], [0.1, 0.0, 1.0]])
    out = canonical_sign(U.copy())
    # first of tied largest magnitudes made positive; column 3 flipped
    np.testing.assert_allclose(out[:, 0], [0.5, -0.5, 0.1])
    np.testing.assert_allclose(out[:, 1], [0.5, -0.5, 0.0])
    np.testing.assert_allclose(out[:, 2], [0.0, 2.0, -1.0])
    assert np.array_equal(canonical_sign(-out.copy()), out)  # sign-invariant


def test_docstring_examples_run():
    import doctest
    import importlib

    attempted = 0
    for name in ("knn_graph", "laplacian", "eigensolvers", "gft", "steps", "synthetic",
                 "superpoint_table"):
        mod = importlib.import_module(f"logosp.grouping.{name}")
        res = doctest.testmod(mod, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert res.failed == 0, name
        attempted += res.attempted
    assert attempted >= 8


def test_kmeans_subsampled_fit_labels_every_row():
    from sklearn.metrics import adjusted_rand_score

    from logosp.grouping import kmeans

    X, y = make_unit_mixture(3000, 16, 4, noise=0.05, random_state=6)
    full, _ = kmeans(X, 4, n_init=3, random_state=0)
    sub, centers = kmeans(X, 4, n_init=3, random_state=0, max_fit_samples=300)
    assert sub.shape == (3000,) and centers.shape == (4, 16)
    assert adjusted_rand_score(y, sub) > 0.99 and adjusted_rand_score(full, sub) > 0.99
    again, _ = kmeans(X, 4, n_init=3, random_state=0, max_fit_samples=300)
    np.testing.assert_array_equal(again, sub)  # seeded subsample
    with pytest.raises(InputError, match="backend"):
        kmeans(X, 4, backend="minibatch")
