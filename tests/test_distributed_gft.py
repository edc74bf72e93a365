"""The GFT grouper over row blocks (in-process and on Ray workers) against GFTGrouper."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import warnings

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from logosp.exceptions import ConvergenceWarning, CorruptFileError, InputError
from logosp.grouping import GFTGrouper, make_unit_mixture
from logosp.grouping.block_eigen import LocalExecutor
from logosp.grouping.block_gft import balance_cells, first_member_order, fit_blocks
from logosp.grouping.row_block import RowBlock, hash_uniform

KW = dict(n_classes=6, n_groups=10, n_neighbors=8, n_patterns=16, gamma="auto")


def _sources(shards, n_blocks):
    offs = np.concatenate([[0], np.cumsum([len(s) for s in shards])])
    out = [[] for _ in range(n_blocks)]
    for i, s in enumerate(shards):
        out[i % n_blocks].append((i, int(offs[i]), s, None))
    return out


def _fit_local(X, n_blocks, n_shards=5, **over):
    params = dict(n_classes=6, n_groups=10, n_neighbors=8, n_patterns=16,
                  pattern_weighting="amplitude", gamma=1.0 / X.shape[1], tol=1e-6)
    params.update(over)
    ex = LocalExecutor([RowBlock(i, n_blocks) for i in range(n_blocks)])
    return fit_blocks(ex, _sources(np.array_split(X, n_shards), n_blocks),
                      n_features=X.shape[1], **params)


@pytest.fixture(scope="module")
def mixture():
    # noise 0.3 in 32-d: one connected kNN graph
    return make_unit_mixture(1500, 32, 6, noise=0.3, random_state=2)


@pytest.fixture(scope="module")
def reference(mixture):
    X, _ = mixture
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return GFTGrouper(affinity="knn", **KW).fit(X)


def test_hash_uniform_depends_on_ids_only():
    a = hash_uniform(np.array([5, 9, 2]), 4, seed=7)
    b = hash_uniform(np.array([2, 5]), 4, seed=7)
    np.testing.assert_array_equal(a[[2, 0]], b)
    assert ((a >= 0) & (a < 1)).all()
    assert not np.array_equal(a, hash_uniform(np.array([5, 9, 2]), 4, seed=8))


def test_first_member_order_numbers_the_same_partition_the_same_way():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 5, 200)
    labels[labels == 3] = 1  # cluster 3 has no member
    perm = np.array([4, 0, 3, 1, 2])  # the same partition, numbered otherwise
    a, b = first_member_order(labels, 5), first_member_order(perm[labels], 5)
    # renumbered by first member, both give one labelling
    inv_a, inv_b = np.argsort(a), np.argsort(b)
    np.testing.assert_array_equal(inv_a[labels], inv_b[perm[labels]])
    assert inv_a[labels[0]] == 0  # the first row's cluster becomes cluster 0
    assert a[-1] == 3 and b[-1] == perm[3]  # the empty cluster goes last
    np.testing.assert_array_equal(first_member_order(np.zeros(0, int), 3), [0, 1, 2])


def test_balance_cells_balances_and_keeps_groups():
    rng = np.random.default_rng(0)
    centroids = np.concatenate([rng.normal(0, 0.1, (30, 4)), rng.normal(5, 0.1, (10, 4))])
    counts = np.concatenate([np.full(30, 10), np.full(10, 10)])
    owner = balance_cells(centroids, counts, 2, random_state=0)
    load = np.bincount(owner, weights=counts)
    assert load.max() <= np.ceil(counts.sum() / 2 * 1.02)
    # the far group of cells stays on one block
    assert len(set(owner[30:])) == 1


@pytest.mark.parametrize("n_blocks,solver", [(1, "chebyshev"), (3, "chebyshev"),
                                             (2, "subspace")])
def test_row_blocks_match_gft_grouper(mixture, reference, n_blocks, solver):
    X, _ = mixture
    r = _fit_local(X, n_blocks, solver=solver)
    assert r["eigensolver"]["solver"] == solver
    assert r["n_components"] == reference.n_graph_components_ == 1
    np.testing.assert_allclose(r["eigenvalues"], reference.eigenvalues_, atol=1e-8)
    assert r["captured_energy"] == pytest.approx(reference.captured_energy_, rel=1e-6)
    assert adjusted_rand_score(reference.labels_, r["labels"]) >= 0.99
    assert r["knn_recall"] == 1.0  # exact search at this size
    assert sum(r["block_rows"]) == X.shape[0]
    if n_blocks > 1:
        assert 0.0 < r["cut_edge_share"] < 0.5
        assert min(r["block_rows"]) > 0.9 * X.shape[0] / n_blocks


class _Stop(Exception):
    pass


def _blocks_with_graph(X, n_blocks, n_neighbors=8):
    """Row blocks holding the normalised adjacency of X's kNN graph (the fit stopped after
    the affinity stage)."""
    ex = LocalExecutor([RowBlock(i, n_blocks) for i in range(n_blocks)])

    def stop(stage, info):
        if stage == "affinity":
            raise _Stop

    with pytest.raises(_Stop):
        fit_blocks(ex, _sources(np.array_split(X, 4), n_blocks), n_features=X.shape[1],
                   n_classes=6, n_groups=10, n_neighbors=n_neighbors, n_patterns=16,
                   pattern_weighting="amplitude", gamma=1.0 / X.shape[1], callback=stop)
    return ex


def _dense_adjacency(X, n_neighbors=8):
    from logosp.grouping import build_knn_graph
    from logosp.grouping.laplacian import normalized_adjacency

    A = build_knn_graph(X, n_neighbors, gamma=1.0 / X.shape[1], index="exact")
    return normalized_adjacency(A)[0].toarray()


def test_block_spectrum_count_tracks_the_spectrum_and_not_the_blocking(mixture):
    from logosp.grouping.block_eigen import block_spectrum_top_count

    X, _ = mixture
    mu = np.sort(np.linalg.eigvalsh(_dense_adjacency(X)))[::-1][1:]  # null space left out
    for nb in (1, 3):
        # (the same start vectors with any blocking, but without reorthogonalisation the
        # nodes depend on round-off: the estimates agree with the spectrum, not bitwise)
        levels, counts, products = block_spectrum_top_count(_blocks_with_graph(X, nb),
                                                            X.shape[0] - 1, seed=3)
        assert products == 2 * 64
        assert np.all(np.diff(levels) <= 0) and np.all(np.diff(counts) >= 0)
        # stochastic quadrature: ~sqrt(2 / (count * 2)) relative error where count is large
        checked = np.flatnonzero((counts >= 100) & (counts <= 1000))
        assert checked.size >= 5
        for j in checked:
            exact = int((mu >= levels[j]).sum())
            assert abs(counts[j] - exact) <= 0.35 * exact + 10, (levels[j], counts[j], exact)


def test_filtered_lanczos_on_blocks_finds_the_top_pairs_with_any_blocking(mixture):
    from logosp.grouping.block_eigen import filtered_lanczos_eigenpairs

    X, _ = mixture
    mu = np.sort(np.linalg.eigvalsh(_dense_adjacency(X)))[::-1][1:21]
    got = []
    for nb in (1, 2):
        ex = _blocks_with_graph(X, nb)
        m, info = filtered_lanczos_eigenpairs(ex, 20, n_avail=X.shape[0] - 1, tol=1e-6,
                                              seed=5)
        assert info["converged"] and info["attempts"] >= 1
        assert info["lanczos_steps"] >= 20 and info["products"] > info["lanczos_steps"]
        assert m[-1] >= info["cutoff"]
        assert np.max(info["residuals"]) < 1e-5
        np.testing.assert_allclose(m, mu, atol=1e-9)
        U = np.concatenate([b.basis["U"] for b in ex.blocks])
        orig = np.concatenate([b.orig for b in ex.blocks])
        got.append(U[np.argsort(orig)])
        # stored in float32 (the basis' precision), orthonormal to that precision
        assert U.dtype == np.float32
        U = U.astype(np.float64)
        np.testing.assert_allclose(U.T @ U, np.eye(20), atol=1e-6)
    # canonical signs: the same vectors whichever blocks hold the rows
    np.testing.assert_allclose(got[0], got[1], atol=1e-5)


def _without_meanwhile(program):
    """``program`` with every :class:`Halo`'s ``meanwhile`` left out (its work then runs
    after the exchange, as before the overlap)."""
    from logosp.grouping.block_eigen import Halo

    def plain(block, n_blocks, *args):
        gen, value = program(block, n_blocks, *args), None
        while True:
            try:
                out = gen.send(value)
            except StopIteration as stop:
                return stop.value
            value = yield (out._replace(meanwhile=None) if isinstance(out, Halo) else out)

    return plain


def test_filter_rows_computed_while_the_halo_travels_bit_for_bit(mixture, monkeypatch):
    # each filter step's own rows run while the halo rows travel (Halo.meanwhile, the
    # product of the own columns): the same sums per row in the same order, so the same
    # eigenpairs to the last bit as the step done after the exchange
    from logosp.grouping import row_block
    from logosp.grouping.block_eigen import filtered_lanczos_eigenpairs

    class Plain(LocalExecutor):
        def run(self, program, *args, exchanges=1):
            return super().run(_without_meanwhile(program), *args, exchanges=exchanges)

    early, steps = [], []
    real, real_recv = row_block.RowBlock.filter_local, row_block.RowBlock.filter_recv

    def counted(self, coefs):
        early.append(self.index)
        return real(self, coefs)

    def counted_recv(self, coefs, finish, payloads):
        steps.append((self.index, self._filter_pending is not None))
        return real_recv(self, coefs, finish, payloads)

    X, _ = mixture
    got = {}
    for name in ("overlap", "plain"):
        ex = _blocks_with_graph(X, 3)
        if name == "plain":
            ex = Plain(ex.blocks)
        early.clear()
        steps.clear()
        monkeypatch.setattr(row_block.RowBlock, "filter_local", counted)
        monkeypatch.setattr(row_block.RowBlock, "filter_recv", counted_recv)
        mu, info = filtered_lanczos_eigenpairs(ex, 20, n_avail=X.shape[0] - 1, tol=1e-6,
                                               seed=5)
        monkeypatch.setattr(row_block.RowBlock, "filter_local", real)
        monkeypatch.setattr(row_block.RowBlock, "filter_recv", real_recv)
        assert info["converged"]
        # one own-rows part a filter step and block: before the exchange's wait with the
        # overlap, else by filter_recv itself
        assert len(steps) > 3 * info["lanczos_steps"]
        assert sorted(early) == sorted(i for i, _ in steps)
        assert {ahead for _, ahead in steps} == {name == "overlap"}
        got[name] = (mu, [b.basis["U"].copy() for b in ex.blocks],
                     [b._filter_pending for b in ex.blocks])
    np.testing.assert_array_equal(got["overlap"][0], got["plain"][0])
    for a, b in zip(got["overlap"][1], got["plain"][1]):
        np.testing.assert_array_equal(a, b)
    assert got["overlap"][2] == [None] * 3


def test_filter_step_refuses_the_own_rows_of_another_step(mixture):
    # an own-rows part left from an interrupted program (it overwrote lz_t0) is never
    # added to another step's halo product
    from logosp.grouping.row_block import Basis

    ex = _blocks_with_graph(mixture[0], 2)
    b = ex.blocks[0]
    rng = np.random.default_rng(0)
    b.basis[Basis.LZ_T1] = rng.standard_normal(b.n)
    b.basis[Basis.LZ_T0] = rng.standard_normal(b.n)
    b.filter_local((0.1, -0.2))
    with pytest.raises(RuntimeError, match="another step"):
        b.filter_recv((0.3, -0.2), None, [None, None])


class _CountingExecutor(LocalExecutor):
    """A LocalExecutor counting the caller's calls, and each program's exchanges against
    the number the caller announced."""

    def __init__(self, blocks):
        super().__init__(blocks)
        self.calls = {"call": 0, "call_each": 0, "route": 0, "run": 0}
        self.exchanges = []  # (made, announced) per run

    def call(self, step, *args, wait=True):
        self.calls["call"] += 1
        return super().call(step, *args, wait=wait)

    def call_each(self, step, args_list):
        self.calls["call_each"] += 1
        return super().call_each(step, args_list)

    def route(self, *args, **kw):
        self.calls["route"] += 1
        return super().route(*args, **kw)

    def run(self, program, *args, exchanges=1):
        self.calls["run"] += 1
        made = []

        def counted(block, n_blocks, *a):
            gen, value, n = program(block, n_blocks, *a), None, 0
            while True:
                try:
                    out = gen.send(value)
                except StopIteration as stop:
                    made.append(n)
                    return stop.value
                n += 1
                value = yield out

        res = super().run(counted, *args, exchanges=exchanges)
        assert len(set(made)) == 1  # every block made the same exchanges
        self.exchanges.append((made[0], exchanges))
        return res


def test_filtered_lanczos_caller_calls_do_not_grow_with_the_steps(mixture):
    # a restart cycle is one program run per block (its reductions between the blocks), so
    # the caller's calls grow with the restarts and attempts, not with the Lanczos steps
    from logosp.grouping.block_eigen import filtered_lanczos_eigenpairs

    X, _ = mixture
    ex = _blocks_with_graph(X, 3)
    ex.__class__ = _CountingExecutor
    _CountingExecutor.__init__(ex, ex.blocks)
    mu, info = filtered_lanczos_eigenpairs(ex, 20, n_avail=X.shape[0] - 1, tol=1e-6, seed=5)
    assert info["converged"]
    # one run for the spectrum count, one per restart cycle of every attempt
    assert ex.calls["run"] == 1 + info["iterations"] + info["attempts"]
    # per attempt: the start vector, Rayleigh-Ritz, residuals, signs
    others = ex.calls["call"] + ex.calls["call_each"] + ex.calls["route"]
    assert others <= 40 * info["attempts"], ex.calls
    assert info["lanczos_steps"] > 2 * (others + ex.calls["run"]), (ex.calls, info)
    # the announced exchanges (what a Ray executor's wait allows for) cover those made
    assert all(0 < made <= announced for made, announced in ex.exchanges), ex.exchanges


def _sum_program(block, n_blocks, x):
    from logosp.grouping.block_eigen import _allreduce

    total = yield from _allreduce(block, n_blocks,
                                  np.asarray(x, dtype=np.float64) * (block.index + 1))
    back = yield [(block.index, j) for j in range(n_blocks)]
    return total, back


def _uneven_program(block, n_blocks):
    for _ in range(block.index + 1):
        yield [None] * n_blocks
    return block.index


def _halo_program(block, n_blocks, sources):
    from logosp.grouping.block_eigen import Halo

    # block i sends to block i + 1 only
    out = [None] * n_blocks
    if block.index + 1 < n_blocks:
        out[block.index + 1] = block.index
    got = yield Halo(out, sources[block.index])
    return got


@pytest.mark.parametrize("n_blocks", [1, 2, 3, 5, 8])
def test_block_programs_allreduce_in_block_order(n_blocks):
    from logosp.grouping.block_eigen import _sum

    ex = LocalExecutor([RowBlock(i, n_blocks) for i in range(n_blocks)])
    x = np.array([0.1, 0.2, 0.3])
    res = ex.run(_sum_program, x)
    want = _sum([x * (i + 1) for i in range(n_blocks)])
    for i, (total, back) in enumerate(res):
        assert np.array_equal(total, want)  # the same bits on every block
        assert back == [(j, i) for j in range(n_blocks)]  # block j's payload for block i


def test_block_programs_must_agree():
    ex = LocalExecutor([RowBlock(i, 3) for i in range(3)])
    with pytest.raises(RuntimeError, match=r"_uneven_program: blocks \[0\] ended"):
        ex.run(_uneven_program)
    # a sparse exchange: None from the blocks that send nothing
    assert ex.run(_halo_program, [(), (0,), (1,)]) == [
        [None, None, None], [0, None, None], [None, 1, None]]
    # a payload the receiver does not list among its sources is refused, never dropped
    with pytest.raises(RuntimeError, match=r"blocks \[1\] sent block 2 a payload it does "
                                           r"not expect"):
        ex.run(_halo_program, [(), (0,), ()])


def test_block_products_in_locality_order_same_eigenpairs_and_labels(mixture, monkeypatch):
    # a large block's products run on its graph in reverse Cuthill-McKee order (the rows,
    # basis and exchanges keep theirs): the same eigenpairs to round-off, the same labels
    from logosp.grouping import eigensolvers
    from logosp.grouping.block_eigen import filtered_lanczos_eigenpairs

    X, _ = mixture
    got = {}
    for name, threshold in (("rows", 10**9), ("rcm", 0)):
        monkeypatch.setattr(eigensolvers, "_REORDER_MIN_NODES", threshold)
        ex = _blocks_with_graph(X, 2)
        mu, info = filtered_lanczos_eigenpairs(ex, 20, n_avail=X.shape[0] - 1, tol=1e-6,
                                               seed=5)
        assert info["converged"]
        orders = [b._graph_ordered[2] for b in ex.blocks]
        U = np.concatenate([b.basis["U"] for b in ex.blocks])
        orig = np.concatenate([b.orig for b in ex.blocks])
        got[name] = (mu, U[np.argsort(orig)], orders, _fit_local(X, 2)["labels"])
    assert all(o is None for o in got["rows"][2])
    for o, b in zip(got["rcm"][2], ex.blocks):
        assert np.array_equal(np.sort(o), np.arange(b.n)) and not np.array_equal(o, np.arange(b.n))
    np.testing.assert_allclose(got["rcm"][0], got["rows"][0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(got["rcm"][1], got["rows"][1], atol=1e-5)
    np.testing.assert_array_equal(got["rcm"][3], got["rows"][3])


def _assembled_graph(ex):
    """The blocks' normalised adjacency ``M`` as one CSR matrix and its null vector, both in
    placed-row order (what the single process would hold)."""
    import scipy.sparse as sp

    S = int(ex.blocks[0].offsets[-1])
    rows, cols, vals = [], [], []
    for b in ex.blocks:
        for part, to_global in ((b._Mloc_sp, lambda j, b=b: b.off + j),
                                (b._Mhalo_sp, lambda j, b=b: b.halo[j])):
            coo = part.tocoo()
            rows.append(b.off + coo.row)
            cols.append(to_global(coo.col))
            vals.append(coo.data)
    M = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(S, S))
    return M, np.concatenate([b.ynull for b in ex.blocks])[:, None]


def test_filtered_lanczos_single_process_and_blocks_same_eigenvalues(mixture):
    # one method: GFTGrouper(solver="chebyshev")'s filtered Lanczos (the one block of the
    # whole graph) and the row blocks' on 2 and 3 blocks of the same graph agree to 1e-10
    from logosp.grouping.block_eigen import filtered_lanczos_eigenpairs
    from logosp.grouping.eigensolvers import _filtered_on_one_block

    X, _ = mixture
    for nb in (2, 3):
        ex = _blocks_with_graph(X, nb)
        M, Y = _assembled_graph(ex)  # in placed order: row i is input row orig[i]
        orig = np.concatenate([b.orig for b in ex.blocks])
        Y_in = np.empty_like(Y)
        Y_in[orig] = Y
        comp = np.zeros(M.shape[0], dtype=np.int64)
        # (the same input row numbers: the same random start vectors as the blocks')
        single, U, info = _filtered_on_one_block(M, Y_in, comp, 20, 1e-6, None, 5, None, None,
                                                 orig)
        blocks, binfo = filtered_lanczos_eigenpairs(ex, 20, n_avail=X.shape[0] - 1,
                                                    tol=1e-6, seed=5)
        assert info["converged"] and binfo["converged"]
        # the same cutoff rule, up to the spectrum count's round-off (its Lanczos runs
        # without reorthogonalisation: the quadrature nodes move with the summation order)
        assert binfo["attempts"] == info["attempts"] == 1
        assert abs(binfo["cutoff"] - info["cutoff"]) < 0.05
        assert min(blocks[-1], single[-1]) > max(binfo["cutoff"], info["cutoff"])
        np.testing.assert_allclose(blocks, single, rtol=0, atol=1e-10)
        # and the vectors (canonical signs in input order on both)
        Ub = np.concatenate([b.basis["U"] for b in ex.blocks])
        np.testing.assert_allclose(Ub, U[orig], atol=1e-5)


def test_shared_row_steps_give_the_same_rows_with_any_blocking():
    # the steps both estimators run (logosp.grouping.steps) are row-wise or partial sums:
    # blocks of rows give the rows (and sums) of the whole, bit for bit
    from logosp.grouping.steps import class_sums, cosine_argmax, group_embedding

    rng = np.random.default_rng(3)
    U = rng.standard_normal((1000, 12))
    groups, e = np.repeat(np.arange(4), 3), rng.uniform(0.1, 2.0, 12)
    F = rng.standard_normal((1000, 8)).astype(np.float32)
    F /= np.linalg.norm(F, axis=1, keepdims=True)
    labels, w = rng.integers(0, 5, 1000), rng.uniform(0.5, 2.0, 1000)
    for weighting in ("mean", "amplitude"):
        whole = group_embedding(U, groups, e, 4, weighting)
        parts = [group_embedding(U[a:b], groups, e, 4, weighting)
                 for a, b in ((0, 300), (300, 301), (301, 1000))]
        np.testing.assert_array_equal(np.concatenate(parts), whole)
    amp = group_embedding(U, groups, e, 4, "amplitude")
    assert not np.allclose(amp, group_embedding(U, groups, e, 4, "mean"))
    sums, mass = class_sums(F, labels, w, 5)
    halves = [class_sums(F[s], labels[s], w[s], 5) for s in (slice(0, 600), slice(600, None))]
    np.testing.assert_allclose(halves[0][0] + halves[1][0], sums, rtol=1e-12)
    np.testing.assert_allclose(halves[0][1] + halves[1][1], mass, rtol=1e-12)
    C = sums / np.linalg.norm(sums, axis=1, keepdims=True)
    lab = cosine_argmax(F, C)
    np.testing.assert_array_equal(lab, (F @ C.astype(np.float32).T).argmax(1))
    np.testing.assert_array_equal(np.concatenate([cosine_argmax(F[:10], C),
                                                  cosine_argmax(F[10:], C)]), lab)


def test_filtered_lanczos_out_of_restarts_fails_and_the_fit_falls_back(mixture, reference,
                                                                       monkeypatch):
    from logosp.grouping import block_eigen, block_gft

    X, _ = mixture
    ex = _blocks_with_graph(X, 2)
    m, info = block_eigen.filtered_lanczos_eigenpairs(ex, 20, n_avail=X.shape[0] - 1,
                                                      tol=1e-15, max_iter=1, seed=5)
    assert m is None and not info["converged"] and info["attempts"] == 3
    with pytest.raises(ValueError, match="no room for a Lanczos basis"):
        block_eigen.filtered_lanczos_eigenpairs(ex, 20, n_avail=21)
    monkeypatch.setattr(block_gft, "filtered_lanczos_eigenpairs",
                        lambda *a, **k: (None, {"attempts": 3}))
    with pytest.warns(ConvergenceWarning, match="falling back to the Chebyshev subspace"):
        r = _fit_local(X, 2)
    assert r["eigensolver"]["solver"] == "subspace"
    np.testing.assert_allclose(r["eigenvalues"], reference.eigenvalues_, atol=1e-8)


def test_row_blocks_disconnected_graph(caplog):
    # separated clusters: one component each, as GFTGrouper reports (an INFO line: one
    # component per class is handled exactly) and keeps the contrasts
    X, y = make_unit_mixture(1200, 32, 4, noise=0.05, random_state=5)
    kw = dict(n_classes=4, n_groups=6, n_neighbors=8, n_patterns=10)
    with warnings.catch_warnings(), caplog.at_level(logging.INFO, logger="logosp.grouping"):
        warnings.simplefilter("error", ConvergenceWarning)
        ref = GFTGrouper(affinity="knn", gamma="auto", **kw).fit(X)
        r = _fit_local(X, 2, **kw)
    notes = [rec for rec in caplog.records
             if "graph is not connected: 4 components" in rec.message]
    assert [(n.name, n.levelno) for n in notes] == [("logosp.grouping.gft", logging.INFO),
                                                     ("logosp.grouping.block_gft", logging.INFO)]
    assert r["n_components"] == ref.n_graph_components_ == 4
    np.testing.assert_allclose(r["eigenvalues"][:3], 0.0, atol=1e-12)
    np.testing.assert_allclose(r["eigenvalues"], ref.eigenvalues_, atol=1e-8)
    assert adjusted_rand_score(ref.labels_, r["labels"]) == 1.0
    assert adjusted_rand_score(y, r["labels"]) == 1.0


def test_row_blocks_graph_in_more_components_than_classes_warns():
    # as GFTGrouper (describe_components): 4 components for 3 classes is worth acting on
    X, _ = make_unit_mixture(1200, 32, 4, noise=0.05, random_state=5)
    kw = dict(n_classes=3, n_groups=6, n_neighbors=8, n_patterns=10)
    with pytest.warns(ConvergenceWarning, match="4 components.*more components than "
                                                "n_classes=3.*raise n_neighbors"):
        r = _fit_local(X, 2, **kw)
    assert r["n_components"] == 4


@pytest.mark.parametrize("index", ["exact", "ivf"])
def test_knn_in_runs_of_rows_gives_the_same_graph(mixture, monkeypatch, index):
    from logosp.grouping import block_gft

    X, _ = mixture
    whole = _fit_local(X, 2, index=index)
    monkeypatch.setattr(block_gft, "_KNN_RUN_ROWS", 160)  # ~750 rows per block: 5 runs
    runs = _fit_local(X, 2, index=index)
    assert whole["knn_runs"] == 1 and runs["knn_runs"] == 5
    assert runs["graph_nnz"] == whole["graph_nnz"]
    assert runs["knn_rows_asked_elsewhere"] == whole["knn_rows_asked_elsewhere"]
    np.testing.assert_allclose(runs["eigenvalues"], whole["eigenvalues"], atol=1e-10)
    np.testing.assert_array_equal(runs["labels"], whole["labels"])


def test_placement_in_runs_gives_the_same_blocks(mixture, monkeypatch):
    from logosp.grouping import block_gft

    X, _ = mixture
    whole = _fit_local(X, 2, index="ivf")
    monkeypatch.setattr(block_gft, "_PLACE_RUN_ROWS", 230)  # ~750 loaded rows per block
    runs = _fit_local(X, 2, index="ivf")
    assert whole["placement_runs"] == 1 and runs["placement_runs"] == 4
    assert runs["block_rows"] == whole["block_rows"]
    assert runs["graph_nnz"] == whole["graph_nnz"]
    np.testing.assert_allclose(runs["eigenvalues"], whole["eigenvalues"], atol=1e-10)
    np.testing.assert_array_equal(runs["labels"], whole["labels"])
    # a block that loaded no shard receives its rows over the runs too
    spare = _fit_local(X, 3, n_shards=2, index="ivf")
    assert spare["placement_runs"] == 4 and sum(spare["block_rows"]) == X.shape[0]
    assert all(r > 0 for r in spare["block_rows"])
    assert adjusted_rand_score(whole["labels"], spare["labels"]) >= 0.99


def test_row_blocks_ivf(mixture, reference):
    # IVF cells shared by the blocks; queries go to the blocks owning the probed cells
    # (a hard mixture: GFTGrouper's own IVF and exact graphs give labels at ARI 0.98)
    X, _ = mixture
    r = _fit_local(X, 2, index="ivf")
    assert r["knn_method"] == "ivf" and r["knn_recall"] > 0.75
    assert adjusted_rand_score(reference.labels_, r["labels"]) >= 0.95


def test_row_blocks_parameter_errors(mixture):
    X, _ = mixture
    with pytest.raises(InputError, match="n_neighbors=20 must be smaller"):
        _fit_local(X[:20], 1, n_shards=1, n_neighbors=20, n_classes=2, n_groups=2,
                   n_patterns=5)
    with pytest.raises(InputError, match="fewer than n_classes=6"):
        _fit_local(X[:5], 1, n_shards=1)


@pytest.mark.parametrize("over, message", [
    (dict(n_classes=0), r"The 'n_classes' parameter of DistributedGFTGrouper must be an int "
                        r"in the range \[1, inf\)\. Got 0 instead\."),
    (dict(solver="lanczos"), r"'solver' parameter .* must be a str among "
                             r"\{'chebyshev', 'subspace'\}\. Got 'lanczos'"),
    (dict(gamma=0.0), r"'gamma' parameter .* a float in the range \(0\.0, inf\) or a str"),
    (dict(address=5), r"'address' parameter .* must be None or an instance of 'str'"),
    (dict(random_state=-1), r"'random_state' parameter .* Got -1 instead"),
    (dict(keep_workers="yes"), r"'keep_workers' parameter .* an instance of 'bool'"),
    (dict(n_groups=20, n_patterns=16), r"n_groups=20 is larger than n_patterns=16"),
    (dict(checkpoint_dir="s3://bucket/ck"), r"checkpoint_dir='s3://bucket/ck': a folder on "
                                            r"each worker node's disk, not an object-store URI"),
])
def test_distributed_parameter_errors(over, message):
    # checked before any worker starts, with GFTGrouper's machinery (logosp.grouping._params)
    # and its error type: a ValueError and a TypeError, as scikit-learn's own
    from logosp.distributed import DistributedGFTGrouper
    from logosp.grouping import GrouperParameterError

    with pytest.raises(GrouperParameterError, match=message) as got:
        DistributedGFTGrouper(**{**KW, **over})._validate()
    assert isinstance(got.value, ValueError) and isinstance(got.value, TypeError)
    assert DistributedGFTGrouper(**KW)._validate() == (16, "amplitude")


# --------------------------------------------------------------------------------- on Ray
def _dist(**over):
    from logosp.distributed import DistributedGFTGrouper

    return DistributedGFTGrouper(**{**KW, "tol": 1e-6, "num_workers": 2, **over})


@pytest.mark.ray
def test_distributed_matches_single_and_one_worker(ray_local, mixture, reference, tmp_path):
    X, _ = mixture
    paths = []
    for i, part in enumerate(np.array_split(X, 4)):
        paths.append(str(tmp_path / f"s{i}.npy"))
        np.save(paths[-1], part)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        two = _dist().fit(paths)                               # .npy paths, memory-mapped
        one = _dist(num_workers=1).fit(np.array_split(X, 3))   # arrays via the object store
    assert adjusted_rand_score(reference.labels_, two.labels_) >= 0.99
    np.testing.assert_array_equal(one.labels_, two.labels_)
    np.testing.assert_allclose(two.eigenvalues_, reference.eigenvalues_, atol=1e-8)
    np.testing.assert_allclose(one.cluster_centers_, two.cluster_centers_, atol=1e-5)
    np.testing.assert_array_equal(two.predict(X), two.labels_)
    assert two.cut_edge_share_ > 0 and one.cut_edge_share_ == 0
    stats = two.worker_stats_
    assert len(stats) == 2 and len({s["pid"] for s in stats}) == 2
    assert all(0 < s["peak_rss_gib"] < 3 for s in stats)
    assert stats[0]["sent_bytes"]["eigensolver"] > 0
    assert sum(s["rows"] for s in stats) == X.shape[0]
    assert two.driver_peak_rss_gib_ > 0 and two.fit_attempts_ == 1
    # the Lanczos cycles run on the workers: the driver's objects in the eigensolver are
    # a few per restart cycle and worker, not two or three per step and worker
    eig = two.eigensolver_
    assert eig["solver"] == "chebyshev"
    assert two.driver_objects_["eigensolver"] < eig["lanczos_steps"], (
        two.driver_objects_, eig)


@pytest.mark.ray
@pytest.mark.parametrize("case", ["empty", "width", "nan", "missing", "corrupt"])
def test_distributed_bad_shards(ray_local, mixture, tmp_path, case):
    X, _ = mixture
    a, b = X[:700].copy(), X[700:].copy()
    single_X = None
    if case == "empty":
        shards, exc, msg = [a, b[:0]], InputError, r"shards\[1\]: has 0 sample\(s\)"
        single_X = b[:0]
    elif case == "width":
        shards, exc, msg = [a, b[:, :20]], InputError, r"shards\[1\] has 20 features, but "
    elif case == "nan":
        b[17, 3] = np.nan
        shards, exc, msg = [a, b], InputError, r"shards\[1\]: contains NaN or infinity " \
                                               r"\(first in row 17\)"
        single_X = b
    elif case == "missing":
        shards, exc, msg = [a, str(tmp_path / "nope.npy")], InputError, \
            r"shards\[1\]: no such file"
    else:
        bad = tmp_path / "bad.npy"
        bad.write_bytes(b"not an npy file")
        shards, exc, msg = [a, str(bad)], CorruptFileError, r"shards\[1\]: .* not a readable"
    with pytest.raises(exc, match=msg) as got:
        _dist().fit(shards)
    if single_X is not None:  # GFTGrouper's own message, the shard named instead of X
        with pytest.raises(InputError) as ref:
            GFTGrouper(affinity="knn", **KW).fit(single_X)
        expected = str(ref.value).replace("X:", "shards[1]:", 1).split(";")[0]
        assert str(got.value).split(";")[0] == expected


#: Where a worker is killed (the callback of the stage before: a marker, not a sleep) and
#: the last completed stage the fit then resumes after (None: from the start).
_KILL_AT = {"placement": ("load", None), "knn": ("placement", "placement"),
            "eigensolver": ("eigensolver_iteration", "affinity"),
            "kmeans": ("kmeans_patterns", "eigensolver"),
            "label": ("kmeans_embedding", "kmeans_embedding")}


def _killer(at, sig=signal.SIGKILL):
    """A callback sending ``sig`` to worker 1 the first time stage ``at`` ends (the
    eigensolver's first iteration)."""
    hit = []

    def cb(stage, info):
        if stage == at and not hit:
            hit.append(info["worker_pids"][1])
            os.kill(hit[-1], sig)

    return cb, hit


#: The fault tests' fits: small (each is killed, resumed and compared).
_SMALL = {"n_classes": 4, "n_groups": 6, "n_patterns": 8, "num_cpus_per_worker": 0}


@pytest.fixture(scope="module")
def small():
    return make_unit_mixture(600, 16, 4, noise=0.3, random_state=2)[0]


@pytest.fixture(scope="module")
def undisturbed(ray_local, small):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return _dist(**_SMALL).fit(np.array_split(small, 2))


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
@pytest.mark.parametrize("stage", list(_KILL_AT))
def test_distributed_worker_killed_resumes_from_the_last_stage(small, undisturbed, stage,
                                                               caplog):
    """A worker killed in a stage is replaced and the fit resumes after the last completed
    stage (its blocks restored from the object store; the survivor keeps its features
    unless it had let them go for the graph, and the new worker's come again from the
    shards by route when a stage reads them, each shard read once at most), to the same
    labels."""
    caplog.set_level(logging.INFO, logger="logosp.distributed.gft")
    at, resumed = _KILL_AT[stage]
    cb, killed = _killer(at)
    with pytest.warns(RuntimeWarning, match=rf"grouping worker 1 \(pid \d+\) died .*during "
                                            rf"stage '{stage}\w*'; replacing the lost worker\(s\) and resuming"):
        g = _dist(callback=cb, **_SMALL).fit(np.array_split(small, 2))
    assert killed and g.fit_attempts_ == 2 and g.resumed_from_ == [resumed]
    np.testing.assert_array_equal(g.labels_, undisturbed.labels_)
    np.testing.assert_allclose(g.eigenvalues_, undisturbed.eigenvalues_, atol=1e-10)
    assert killed[0] not in [s["pid"] for s in g.worker_stats_]
    reloaded = [r.getMessage() for r in caplog.records if "read again" in r.getMessage()]
    read = [s["read_bytes"] for s in g.worker_stats_]
    load = sum(r["load"] for r in read)
    said = ("DistributedGFT: rows kept by blocks {}, read again from the shards for blocks {} "
            "by the blocks that loaded them")
    if resumed is None:  # lost in the placement: a restart from the shards, nothing restored
        assert reloaded == []
    elif stage in ("knn", "label"):  # they read the features: the new worker's by route
        assert reloaded == [said.format([0], [1])]
        assert 0 < sum(r.get("restore", 0) for r in read) <= load  # each shard once at most
        if stage == "knn":
            assert [r["reread"] for r in read] == [r["load"] for r in read]
    elif stage == "eigensolver":
        # the survivor had let its features go for the graph: both blocks get theirs in the
        # re-read after the eigensolver, each shard read once, by the block that loaded it
        assert reloaded == [said.format([], [0, 1])]
        assert all("restore" not in r for r in read)
        assert [r["reread"] for r in read] == [r["load"] for r in read]
    else:  # after the re-read: the survivor holds its features, the new worker's are routed
        assert reloaded == [said.format([0], [1])]
        assert all("restore" not in r for r in read)
        assert 0 < sum(r.get("reread", 0) for r in read) <= load


def _fit_started_again(small, undisturbed, cb, checkpoint_dir, lost: str):
    """Fit with ``cb`` (which loses a checkpoint and kills a worker): a warning matching
    ``lost`` says the fit starts again from the beginning, and it does, to the undisturbed
    labels."""
    with pytest.warns(RuntimeWarning) as got:
        g = _dist(callback=cb, checkpoint_dir=checkpoint_dir, **_SMALL).fit(
            np.array_split(small, 2))
    said = [str(w.message) for w in got]
    assert any(re.search(lost + r".*; the fit starts again from the beginning instead of "
                         r"resuming", m) for m in said), said
    assert g.fit_attempts_ == 2 and g.resumed_from_ == [None]
    np.testing.assert_array_equal(g.labels_, undisturbed.labels_)


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_distributed_checkpoints_on_disk_lost_with_a_worker_start_the_fit_again(
        small, undisturbed, tmp_path):
    """The blocks' checkpoints are files of ``checkpoint_dir`` (one per block and kept
    stage, a let-go stage's removed by the next snapshot), removed when the fit ends. A
    worker killed with its files gone (its node's disk lost) cannot be restored: a warning
    names the missing file and the fit starts again from the beginning, to the same
    labels."""
    seen = {}
    kill, killed = _killer("eigensolver_iteration")

    def cb(stage, info):
        if stage == "eigensolver_iteration" and not killed:
            (fit_dir,) = tmp_path.iterdir()
            seen["folder"] = fit_dir.name
            seen["files"] = sorted(p.name for p in fit_dir.iterdir())
            for p in fit_dir.glob("block1-*.npz"):
                p.unlink()
        kill(stage, info)

    _fit_started_again(small, undisturbed, cb, str(tmp_path),
                       r"checkpoint '.*block1-0001\.npz': no such file ")
    assert killed
    # placement (kept all fit long), kNN (let go of at the graph's commit, removed by the
    # next snapshot) and graph: per block
    assert seen["folder"].startswith("logosp-checkpoints-")
    assert seen["files"] == [f"block{b}-{k:04d}.npz" for b in (0, 1) for k in (1, 2, 3)]
    assert list(tmp_path.iterdir()) == []  # the fit's folder removed at its end


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
@pytest.mark.parametrize("checkpoint_dir", [None, "auto"])
def test_distributed_checkpoints_lost_from_the_object_store_start_the_fit_again(
        small, undisturbed, monkeypatch, checkpoint_dir):
    """A checkpoint's objects gone from the object store (their node lost) cannot be
    restored: a warning names the lost object and the fit starts again from the beginning,
    to the same labels (before, the lost object failed every retry as a lost worker).
    Simulated by keeping each snapshot's objects in a holder actor, killed with worker 1:
    their owner gone, getting them raises OwnerDiedError as for a dead node's objects."""
    import ray

    from logosp.distributed.gft import RayExecutor, _Snapshot

    @ray.remote(num_cpus=0)
    class Holder:
        def keep(self, state):
            return [ray.put(state)]  # owned by this actor

    holder = Holder.remote()
    snapshot = RayExecutor.snapshot

    def held_snapshot(self, exclude=()):
        snap = snapshot(self, exclude)
        if killed:  # the resumed fit's snapshots: as they are
            return snap
        return _Snapshot([ray.get(holder.keep.remote(r))[0] for r in snap], snap.number)

    kill, killed = _killer("eigensolver_iteration")
    monkeypatch.setattr(RayExecutor, "snapshot", held_snapshot)

    def cb(stage, info):
        if stage == "eigensolver_iteration" and not killed:
            ray.kill(holder)
        kill(stage, info)

    _fit_started_again(small, undisturbed, cb, checkpoint_dir,
                       r"checkpoint object \w+: lost from the object store \(OwnerDiedError")
    assert killed


@pytest.mark.ray
def test_distributed_checkpoint_dir_that_cannot_be_written_names_it(small, tmp_path):
    """A ``checkpoint_dir`` the workers cannot write (here a file) fails the fit at the
    first checkpoint with a WriteError naming the folder, the block's file and the way out."""
    from logosp.exceptions import WriteError

    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("x")
    with pytest.raises(WriteError, match=rf"checkpoint_dir='{re.escape(str(not_a_folder))}': "
                                         r"cannot write block \d's checkpoint '.*block\d-0001"
                                         r"\.npz' on node .*checkpoint_dir=None"):
        _dist(checkpoint_dir=not_a_folder, **_SMALL).fit(np.array_split(small, 2))


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_distributed_checkpoints_in_the_object_store_resume_alike(small, undisturbed):
    """``checkpoint_dir=None``: the blocks' states kept whole in the object store; a worker
    killed in the eigensolver is restored from there to the same labels."""
    cb, killed = _killer("eigensolver_iteration")
    with pytest.warns(RuntimeWarning, match=r"resuming after stage 'affinity'"):
        g = _dist(callback=cb, checkpoint_dir=None, **_SMALL).fit(np.array_split(small, 2))
    assert killed and g.fit_attempts_ == 2 and g.resumed_from_ == ["affinity"]
    np.testing.assert_array_equal(g.labels_, undisturbed.labels_)


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_distributed_worker_killed_on_a_full_cluster_takes_its_bundle_over(ray_local, small):
    """Workers that fill the cluster's CPUs (2 of one CPU on the 2-CPU head): the lost
    worker's placement-group bundle stays reserved after its death, so its replacement is
    started in that bundle (a new group beside it could never be placed: the fit failed
    with "could not start 1 workers ... 0 free"), and the fit resumes to the same labels."""
    if ray_local.cluster_resources().get("CPU", 0) != 2:
        pytest.skip("needs a 2-CPU Ray cluster (ray start --head --num-cpus 2), so that two "
                    "one-CPU workers fill it")
    full = {**_SMALL, "num_cpus_per_worker": 1}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        ref = _dist(**full).fit(np.array_split(small, 2))
    free = []
    kill, killed = _killer("eigensolver_iteration")

    def cb(stage, info):
        if stage == "eigensolver_iteration" and not killed:
            free.append(ray_local.available_resources().get("CPU", 0))
        kill(stage, info)

    with pytest.warns(RuntimeWarning, match=r"grouping worker 1 \(pid \d+\) died .*resuming "
                                            r"after stage 'affinity'"):
        g = _dist(callback=cb, **full).fit(np.array_split(small, 2))
    assert killed and free == [0] and g.fit_attempts_ == 2
    np.testing.assert_array_equal(g.labels_, ref.labels_)
    assert killed[0] not in [s["pid"] for s in g.worker_stats_]


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_distributed_worker_killed_without_retries_names_worker_and_stage(small):
    from logosp.exceptions import WorkerLostError

    cb, killed = _killer("eigensolver_iteration")
    with pytest.raises(WorkerLostError, match=r"grouping worker 1 \(pid \d+\) died "
                                              r"\(.*\) during stage 'eigensolver'; no labels "
                                              r"were produced after 1 attempt\(s\) "
                                              r"\(max_retries=0") as got:
        _dist(callback=cb, max_retries=0, **_SMALL).fit(np.array_split(small, 2))
    assert killed and got.value.workers == (1,) and got.value.stage == "eigensolver"
    assert not got.value.out_of_memory


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_distributed_stopped_worker_times_out_and_is_replaced(small, undisturbed):
    """A worker stopped by SIGSTOP (alive, never answering) is waited for at most the
    timeout, then replaced; the fit resumes in the stage it was in (a loaded machine's
    slow call may cost an extra attempt, never an unbounded wait)."""
    cb, stopped = _killer("eigensolver_iteration", signal.SIGSTOP)
    try:
        with pytest.warns(RuntimeWarning, match=r"grouping worker 1 .* did not answer within "
                                                r"\d+ s .*during stage 'eigensolver'"):
            # a generous factor of a short floor: a loaded machine's slow call is no loss
            g = _dist(callback=cb, timeout_floor=20, timeout_factor=10, max_retries=3,
                      **_SMALL).fit(np.array_split(small, 2))
    finally:
        for pid in stopped:  # never leave a stopped process behind, whatever happened
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
    assert stopped and "affinity" in g.resumed_from_
    np.testing.assert_array_equal(g.labels_, undisturbed.labels_)


def test_worker_lost_error_keeps_its_attributes_through_pickle():
    import pickle

    from logosp.exceptions import LogospError, WorkerLostError

    e = pickle.loads(pickle.dumps(WorkerLostError("lost", (2,), "knn", True)))
    assert isinstance(e, LogospError) and isinstance(e, RuntimeError)
    assert (str(e), e.workers, e.stage, e.out_of_memory) == ("lost", (2,), "knn", True)


def test_blocks_let_go_of_the_graph_after_the_eigensolver(mixture):
    """No stage after the eigensolver multiplies by the graph: every block holds it at the
    end of the affinity stage, none at the end of the eigensolver (so neither the K-means
    stages' memory nor the eigensolver's checkpoint holds it)."""
    X, _ = mixture
    blocks = [RowBlock(i, 2) for i in range(2)]
    seen = {}

    def holds_graph(b):
        return b._Mloc_sp is not None or b._graph_ordered is not None

    def cb(stage, info):
        if stage in ("affinity", "eigensolver"):
            seen[stage] = [holds_graph(b) for b in blocks]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit_blocks(LocalExecutor(blocks), _sources(np.array_split(X, 4), 2),
                   n_features=X.shape[1], n_classes=6, n_groups=10, n_neighbors=8,
                   n_patterns=16, pattern_weighting="amplitude", gamma=1.0 / X.shape[1],
                   tol=1e-6, callback=cb)
    assert seen == {"affinity": [True, True], "eigensolver": [False, False]}


def test_blocks_read_their_features_again_after_the_eigensolver(mixture, tmp_path):
    """With the blocks able to read their shards again (``Checkpoint.reread``, as
    DistributedGFTGrouper sets it), no block holds its features from the graph stage to the end of the eigensolver,
    each reads them again from the shards after it bit for bit (each shard read once, by
    the block that loaded it), and the labels, centroids and eigenvalues are those of a fit
    that kept them; the Lloyd steps' end lets go of the embedding. Shards as arrays and as
    .npy paths (the checkpoints are taken without them either way)."""
    from logosp.grouping.block_gft import Checkpoint

    X, _ = mixture
    shards = np.array_split(X, 4)
    paths = []
    for i, sh in enumerate(shards):
        paths.append(str(tmp_path / f"s{i}.npy"))
        np.save(paths[-1], sh)
    offs = np.concatenate([[0], np.cumsum([len(sh) for sh in shards])])

    def fit(data, reread):
        blocks = [RowBlock(i, 2) for i in range(2)]
        seen = {}

        def cb(stage, info):
            if stage in ("knn", "affinity", "eigensolver_iteration", "eigensolver", "reread",
                         "label"):
                seen.setdefault(stage, [b.F is not None for b in blocks])
            if stage == "kmeans_embedding":
                seen[stage] = [getattr(b, "V", None) is not None for b in blocks]
            if stage in ("eigensolver", "reread") and blocks[0].F is not None:
                seen["F"] = [b.F.copy() for b in blocks]

        ck = Checkpoint()
        ck.reread = reread
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            srcs = [[(i, int(offs[i]), data[i], None) for i in range(b, len(data), 2)]
                    for b in range(2)]
            res = fit_blocks(LocalExecutor(blocks), srcs, n_features=X.shape[1],
                             n_classes=6, n_groups=10, n_neighbors=8, n_patterns=16,
                             pattern_weighting="amplitude", gamma=1.0 / X.shape[1], tol=1e-6,
                             callback=cb, checkpoint=ck)
        return res, seen

    kept, kept_seen = fit(shards, reread=False)
    assert kept_seen["eigensolver_iteration"] == [True, True]
    assert "reread" not in kept["timings"]
    for data in (shards, paths):
        res, seen = fit(data, reread=True)
        assert seen["knn"] == [True, True]
        assert seen["affinity"] == seen["eigensolver_iteration"] == seen["eigensolver"] \
            == [False, False]
        assert seen["reread"] == seen["label"] == [True, True]
        assert seen["kmeans_embedding"] == [False, False]
        for a, b in zip(seen["F"], kept_seen["F"]):
            assert a.dtype == np.float32 and np.array_equal(a, b)
        assert res["timings"]["reread"] >= 0
        for key in ("labels", "graph_labels", "cluster_centers", "eigenvalues"):
            assert np.array_equal(res[key], kept[key]), key
        # each shard read once again, by the block that loaded it (X is float32 here)
        read = [blk["read_bytes"] for blk in res["blocks"]]
        assert [r["reread"] for r in read] == [r["load"] for r in read]
        assert sum(r["reread"] for r in read) == X.astype(np.float32).nbytes
        assert res["reread_runs"] == 1


def test_checkpoints_keep_no_features():
    """The placement's checkpoint leaves the features and search rows out (a restored block
    reads them again), every later one the row numbers, the weights and where each loaded
    row went (the re-read's plan) as well."""
    from logosp.grouping.block_gft import Checkpoint, _Run
    from logosp.grouping.row_block import PLACED, RELOADED

    class Recording(LocalExecutor):
        def snapshot(self, exclude=()):
            seen.append(tuple(exclude))
            return [f"state {len(seen)}"]

    seen = []
    ex = Recording([RowBlock(0, 1)])
    ck, run = Checkpoint(), _Run(ex)
    for stage in ("placement", "knn", "affinity"):
        ck.snap(ex)
        ck.commit(run, stage)
    assert seen == [RELOADED, RELOADED + PLACED, RELOADED + PLACED]
    assert set(RELOADED) == {"F", "Z"}
    assert set(PLACED) == {"orig", "weight", "_reread_plan"}
    assert ck.rows == ["state 1"] and ck.blocks == ["state 3"] and ck.stage == "affinity"


def test_a_restored_block_gets_its_placed_rows_again_by_route(tmp_path):
    """A block restored from a checkpoint without features (``restore_rows``) has none
    until a stage reads them; then each shard holding its rows is read again by the block
    that loaded it (arrays and .npy files), and only its rows are sent: the placed rows and
    search rows bit for bit, the survivor's own arrays untouched and none of the shards
    without a row of the restored block opened. A shard that changed since the fit read it
    is named."""
    from logosp.grouping.block_gft import _route_features
    from logosp.grouping.row_block import RELOADED

    rng = np.random.default_rng(3)
    X = make_unit_mixture(300, 8, 3, noise=0.2, random_state=1)[0]
    X = (X * rng.uniform(0.5, 2.0, (300, 1))).astype(np.float32)  # normalising matters
    bounds = [0, 50, 120, 200, 300]
    data = []
    for i in range(4):
        part = X[bounds[i]:bounds[i + 1]]
        if i % 2:
            path = tmp_path / f"s{i}.npy"
            np.save(path, part)
            data.append(str(path))
        else:
            data.append(part)
    w = np.linspace(1.0, 2.0, 300)
    blocks = [RowBlock(i, 2) for i in range(2)]
    mean = X.mean(0)
    comps = rng.standard_normal((8, 3)).astype(np.float32)
    for b, shards in zip(blocks, ((0, 1), (2, 3))):
        b.load([(i, bounds[i], data[i], w[bounds[i]:bounds[i + 1]]) for i in shards], 8)
        b.set_projection(mean, comps)
        for p in b._parts:  # cell c belongs to block c; shards 2 and 3 all go to block 1
            p["cell"] = (np.arange(p["F"].shape[0]) % 2 if p["orig"][0] < 120
                         else np.ones(p["F"].shape[0], np.int64))
    ids = [b.place_ids_send(np.array([0, 1])) for b in blocks]
    sizes = [b.place_ids_recv([ids[0][j], ids[1][j]]) for j, b in enumerate(blocks)]
    sent = [b.place_send() for b in blocks]
    for j, b in enumerate(blocks):
        b.place_recv([sent[0][j], sent[1][j]])
        b.set_offsets(np.concatenate([[0], np.cumsum(sizes)]))
    assert blocks[0].orig.max() < 120  # block 0 holds no row of shards 2 and 3
    loaded = [[(i, bounds[i], data[i], None) for i in shards] for shards in ((0, 1), (2, 3))]

    def restored(lost):
        out = []
        for b in blocks:
            state = b.state(exclude=RELOADED)
            assert "F" not in state and "Z" not in state
            r = RowBlock.from_state(state)
            kept = r.restore_rows(None if b.index == lost else (b.F, b.Z))
            assert kept is (b.index != lost) and r.n == b.n > 0
            out.append(r)
        return out

    for lost in (0, 1):
        rs = restored(lost)
        assert rs[lost].F is None and rs[lost].Z is None
        assert "restore" not in rs[lost].read_bytes  # nothing read when restored
        before = [dict(r.read_bytes) for r in rs]
        missing = list(loaded)
        if lost == 0:  # block 1's shards hold no row of block 0: never opened
            missing[1] = [(2, 120, None, None), (3, 200, "/no/such.npy", None)]
        assert _route_features(LocalExecutor(rs), missing) == 1
        for r in rs:
            r.search_rows_again()
        survivor = rs[1 - lost]
        assert survivor.F is blocks[1 - lost].F and survivor.Z is blocks[1 - lost].Z
        np.testing.assert_array_equal(rs[lost].F, blocks[lost].F)
        np.testing.assert_array_equal(rs[lost].Z, blocks[lost].Z)
        np.testing.assert_array_equal(rs[lost].weight, blocks[lost].weight)
        read = [r.read_bytes.get("reread", 0) - b.get("reread", 0)
                for r, b in zip(rs, before)]
        # lost block 0: its rows are in shards 0 and 1 only, which block 0 loaded itself
        assert read == ([X[:120].nbytes, 0] if lost == 0 else [X[:120].nbytes, X[120:].nbytes])
        assert _route_features(LocalExecutor(rs), loaded) == 0  # nobody lacks them now
    np.save(data[1], X[50:110])  # shard 1 rewritten since the fit read it
    with pytest.raises(CorruptFileError, match=r"shards\[1\]: has shape \(60, 8\) now, "
                                               r"\(70, 8\) when the fit read it"):
        _route_features(LocalExecutor(restored(0)), loaded)


@pytest.mark.parametrize("n_parts", [1, 3])
def test_placement_keeps_its_own_rows_and_moves_the_rest(n_parts):
    """Placement sends only the rows that change block (the block's own stay in process,
    never through the object store) and every row lands exactly once, in input order, when
    sent all at once or in runs."""
    X, _ = make_unit_mixture(300, 8, 3, noise=0.2, random_state=0)
    w = np.linspace(1.0, 2.0, 300)
    blocks = [RowBlock(i, 2) for i in range(2)]
    for b, rows in zip(blocks, (np.arange(0, 120), np.arange(120, 300))):
        b.load([(0, int(rows[0]), X[rows[:50]], w[rows[:50]]),
                (1, int(rows[0]) + 50, X[rows[50:]], w[rows[50:]])], 8)
        b._parts[0]["cell"] = np.arange(50) % 2          # cell c belongs to block c
        b._parts[1]["cell"] = np.arange(rows.size - 50) % 2
    ids = [b.place_ids_send(np.array([0, 1])) for b in blocks]
    assert ids[0][0] is None and ids[1][1] is None
    assert [b.place_ids_recv([ids[0][j], ids[1][j]]) for j, b in enumerate(blocks)] == [150, 150]
    moved = [ids[i][1 - i].nbytes for i in range(2)]
    for r in range(n_parts):
        sent = [b.place_send((r, n_parts)) for b in blocks]
        assert sent[0][0] is None and sent[1][1] is None  # own rows are not sent
        assert all(isinstance(sent[i][1 - i], list) for i in range(2))
        for i in range(2):
            moved[i] += sum(q["F"].nbytes + q["orig"].nbytes + q["w"].nbytes
                            for q in sent[i][1 - i])
            for q in sent[i][1 - i]:  # as read from the object store
                for v in q.values():
                    v.flags.writeable = False
        n = [b.place_recv([sent[0][j], sent[1][j]]) for j, b in enumerate(blocks)]
        assert all(b._parts for b in blocks) == (r < n_parts - 1)
    # bytes accounted: only the moved rows (features, ids, weights)
    assert [b.sent_bytes["placement"] for b in blocks] == moved
    assert n == [150, 150]
    for b in blocks:
        assert np.all(np.diff(b.orig) > 0)               # input order
        np.testing.assert_array_equal(b.F, X[b.orig])
        np.testing.assert_array_equal(b.weight, w[b.orig])


@pytest.fixture(scope="module")
def ivf_mixture():
    # 96-d rows: the IVF path with its PCA to 32 dimensions (the one whose sums an empty
    # block broke), at a size where every worker count still gets rows after placement
    return make_unit_mixture(1500, 96, 4, noise=0.3, random_state=2)[0]


def test_row_blocks_empty_before_and_after_placement_same_labels(ivf_mixture, monkeypatch):
    """A block that loads no shard (more blocks than shards) and one that gets no rows from
    the placement are normal blocks: the labels do not change, weighted or not."""
    from logosp.grouping import block_gft

    X = ivf_mixture
    w = np.random.default_rng(0).uniform(1.0, 5.0, X.shape[0])
    shards, weights = np.array_split(X, 3), np.array_split(w, 3)

    def fit(n_blocks, weighted):
        offs = np.concatenate([[0], np.cumsum([len(s) for s in shards])])
        sources = [[] for _ in range(n_blocks)]
        for i, s in enumerate(shards):  # shard i on block i + 1: block 0 loads nothing
            sources[(i + 1) % n_blocks].append(
                (i, int(offs[i]), s, weights[i] if weighted else None))
        ex = LocalExecutor([RowBlock(i, n_blocks) for i in range(n_blocks)])
        return fit_blocks(ex, sources, n_features=X.shape[1], n_classes=4, n_groups=6,
                          n_neighbors=8, n_patterns=8, pattern_weighting="amplitude",
                          gamma=1.0 / X.shape[1], index="ivf", kmeans_sample=500)

    one = {wt: fit(1, wt) for wt in (False, True)}
    balance = block_gft.balance_cells
    # every cell on blocks 1 and 3 of 4: blocks 0 and 2 end the placement empty
    monkeypatch.setattr(block_gft, "balance_cells",
                        lambda c, n, b, **k: 2 * balance(c, n, 2, **k) + 1)
    for wt in (False, True):
        four = fit(4, wt)
        assert four["block_rows"][0] == four["block_rows"][2] == 0
        np.testing.assert_allclose(four["eigenvalues"], one[wt]["eigenvalues"], atol=1e-10)
        np.testing.assert_array_equal(four["labels"], one[wt]["labels"])
    assert not np.array_equal(one[True]["labels"], one[False]["labels"])


def test_search_pca_of_a_hash_sample_the_same_with_any_blocking(ivf_mixture, monkeypatch):
    """Beyond ``_PCA_ROWS`` rows the search projection's statistics are those of a hash
    sample of the rows' numbers: the same rows, sums and projection whatever the blocks,
    so 1 and 3 blocks give the same labels; the sample is really used (another projection
    than all rows')."""
    from logosp.grouping import block_gft
    from logosp.utils import derive_seed

    X = ivf_mixture
    shards = np.array_split(X, 4)
    offs = np.concatenate([[0], np.cumsum([len(s) for s in shards])])
    frac, seed = 0.3, derive_seed(0, "pca")
    blocks = [RowBlock(i, 2) for i in range(2)]
    for b, blk in enumerate(blocks):
        blk.load([(i, int(offs[i]), shards[i], None) for i in range(b, 4, 2)], X.shape[1])
    parts = [blk.pca_stats(frac, seed) for blk in blocks]
    keep = hash_uniform(np.arange(X.shape[0]), 1, seed)[:, 0] < frac
    S = X[keep].astype(np.float64)
    assert sum(p[0] for p in parts) == keep.sum() and 0.2 < keep.mean() < 0.4
    np.testing.assert_allclose(sum(p[1] for p in parts), S.sum(0), rtol=1e-10)
    np.testing.assert_allclose(sum(p[2] for p in parts), S.T @ S, rtol=1e-10)

    def fit(n_blocks):
        ex = LocalExecutor([RowBlock(i, n_blocks) for i in range(n_blocks)])
        res = fit_blocks(ex, _sources(shards, n_blocks), n_features=X.shape[1], n_classes=4,
                         n_groups=6, n_neighbors=8, n_patterns=8, pattern_weighting="amplitude",
                         gamma=1.0 / X.shape[1], index="ivf", kmeans_sample=500)
        return res, ex.blocks[0]._comps

    full_comps = fit(1)[1]
    monkeypatch.setattr(block_gft, "_PCA_ROWS", 450)  # 30 % of the 1,500 rows
    (one, comps), (three, _) = fit(1), fit(3)
    assert not np.allclose(comps, full_comps)
    np.testing.assert_allclose(three["eigenvalues"], one["eigenvalues"], atol=1e-10)
    np.testing.assert_array_equal(three["labels"], one["labels"])


@pytest.mark.ray
def test_distributed_any_worker_count_same_labels(ray_local, ivf_mixture):
    """1, 2, 4 and 8 workers on 3 shards (5 of the 8 load nothing) give the same labels on
    the IVF path (workers reserve no CPU: 8 of them share the 2-core test cluster)."""
    X = ivf_mixture
    shards = np.array_split(X, 3)
    got = {}
    for W in (1, 2, 4, 8):
        g = _dist(num_workers=W, index="ivf", **_SMALL).fit(shards)
        assert g.knn_method_ == "ivf" and len(g.worker_stats_) == W
        assert sum(g.placement_) == X.shape[0]
        got[W] = g
    for W in (2, 4, 8):
        np.testing.assert_allclose(got[W].eigenvalues_, got[1].eigenvalues_, atol=1e-10)
        np.testing.assert_array_equal(got[W].labels_, got[1].labels_)


def _npy_bytes(a) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def test_open_shard_reads_an_object_store_header_alone(s3_server, small):
    """An object-store shard's header gives its shape and dtype without its rows (a
    stand-in of no data: zero strides); the whole read gives the rows bit for bit."""
    from logosp.grouping.row_block import open_shard
    from logosp.utils.fs import RemotePath, write_bytes

    uri = f"s3://{s3_server['bucket']}/shards-{os.getpid()}/h.npy"
    write_bytes(uri, _npy_bytes(small))
    head = open_shard(uri, "shards[0]", header=True)
    assert head.shape == small.shape and head.dtype == small.dtype
    assert head.strides == (0, 0) and not head.flags.writeable
    np.testing.assert_array_equal(open_shard(RemotePath(uri), "shards[0]"), small)


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_distributed_fit_reads_object_store_shards(s3_server, small, undisturbed):
    """Shards given as s3:// URIs (a string, a RemotePath) are read by the workers from
    the store (described from their headers, loaded, and read again after the eigensolver;
    the driver's credentials reach them): the labels of the same rows as arrays. A missing
    object and a truncated one are named (the truncated one from its header and size,
    before any work)."""
    from logosp.utils.fs import RemotePath, write_bytes

    base = f"s3://{s3_server['bucket']}/shards-{os.getpid()}"
    rows = np.array_split(small, 2)
    uris = [f"{base}/s{i}.npy" for i in range(2)]
    for uri, part in zip(uris, rows):
        write_bytes(uri, _npy_bytes(part))
    g = _dist(**_SMALL).fit([uris[0], RemotePath(uris[1])])
    np.testing.assert_array_equal(g.labels_, undisturbed.labels_)
    np.testing.assert_allclose(g.eigenvalues_, undisturbed.eigenvalues_, atol=1e-10)
    with pytest.raises(InputError, match=r"shards\[1\]: no such object 's3://.*/nope\.npy'"):
        _dist(**_SMALL).fit([uris[0], f"{base}/nope.npy"])
    write_bytes(f"{base}/cut.npy", _npy_bytes(rows[1])[:-100])
    with pytest.raises(CorruptFileError, match=r"shards\[1\]: 's3://.*/cut\.npy' is not a "
                                               r"readable \.npy array \(\d+ bytes, its "
                                               r"header says \d+\)"):
        _dist(**_SMALL).fit([uris[0], f"{base}/cut.npy"])


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
@pytest.mark.ray
def test_distributed_verbose_logs_each_stage_at_info(small, undisturbed, caplog):
    caplog.set_level(logging.INFO, logger="logosp")
    g = _dist(verbose=True, **_SMALL).fit(np.array_split(small, 2))
    stages = {r.getMessage().split()[1] for r in caplog.records
              if r.name == "logosp.grouping.block_gft" and r.levelno == logging.INFO
              and r.getMessage().startswith("DistributedGFT: ")
              and "resuming" not in r.getMessage()}
    # every stage of fit_blocks; the estimator's own entries are not stages
    assert stages == set(g.timings_) - {"start_workers", "validate", "total"}, (
        stages, g.timings_)
    assert {"placement", "knn", "eigensolver"} <= stages
    np.testing.assert_array_equal(g.labels_, undisturbed.labels_)


def test_distributed_fit_takes_a_dask_array_its_chunks_the_shards(small, undisturbed):
    """A dask array's row chunks (computed by Dask on Ray, never gathered on the driver)
    are the shards: the labels of the same rows as arrays; empty chunks are left out."""
    import dask.array as da  # a core dependency (pyproject.toml)

    rows = np.array_split(small, 2)
    X = da.concatenate([da.from_array(rows[0], chunks=(200, 8)), da.zeros((0, 16)),
                        da.from_array(rows[1], chunks=(300, 16))])
    assert X.numblocks[1] > 1  # column chunks too: joined into whole rows
    g = _dist(**_SMALL).fit(X)
    np.testing.assert_array_equal(g.labels_, undisturbed.labels_)
    with pytest.raises(InputError, match="a dask array of 1 dimension"):
        _dist(**_SMALL).fit(da.zeros(10))
