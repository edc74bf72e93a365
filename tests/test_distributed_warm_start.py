"""Warm starts of the distributed grouper: ``DistributedGFTGrouper.fit(...,
init_eigenvectors=...)`` starts the workers' filtered Lanczos from a previous round's patterns
as ``GFTGrouper(solver="chebyshev")`` starts its own, and ``grouper.warm_start`` rounds of
``grouper="distributed"`` keep and carry them over (``patterns_r{r}.npz``)."""

from __future__ import annotations

import dataclasses
import functools
import shutil

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from logosp.exceptions import InputError
from logosp.grouping import GFTGrouper, make_unit_mixture
from logosp.grouping.block_eigen import LocalExecutor
from logosp.grouping.block_gft import WarmStart, fit_blocks
from logosp.grouping.row_block import RowBlock

pytestmark = pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")

KW = {"n_classes": 6, "n_groups": 10, "n_neighbors": 8, "n_patterns": 16, "gamma": "auto",
      "pattern_weighting": "amplitude"}


@pytest.fixture(scope="module")
def rounds():
    """This round's features (3000 x 32, one connected kNN graph) and the previous round's
    patterns on the same rows: those of slightly different features (the network moved)."""
    X, _ = make_unit_mixture(3000, 32, 6, noise=0.3, random_state=2)
    prev = X + 0.05 * np.random.default_rng(5).standard_normal(X.shape).astype(np.float32)
    prev /= np.linalg.norm(prev, axis=1, keepdims=True)
    init = GFTGrouper(affinity="knn", solver="chebyshev", **KW).fit(prev).eigenvectors_
    return X, init


def _dist(**over):
    from logosp.distributed import DistributedGFTGrouper

    # no CPU reserved: the 2-CPU head is shared with the other tests' tasks
    return DistributedGFTGrouper(**{**KW, "tol": 1e-6, "num_workers": 2,
                                    "num_cpus_per_worker": 0, **over})


@pytest.fixture(scope="module")
def fits(ray_local, rounds):
    """A cold and a warm-started fit on 2 Ray workers (4 shards), and the single process's
    warm-started fit."""
    X, init = rounds
    shards = np.array_split(X, 4)
    cold = _dist(keep_eigenvectors=True).fit(shards)
    warm = _dist().fit(shards, init_eigenvectors=init)
    single = GFTGrouper(affinity="knn", solver="chebyshev", **KW).fit(
        X, init_eigenvectors=init)
    return cold, warm, single


def _same_span(A, B) -> float:
    """The cosine of the largest principal angle between the column spans of A and B."""
    qa = np.linalg.qr(np.asarray(A, np.float64))[0]
    qb = np.linalg.qr(np.asarray(B, np.float64))[0]
    return float(np.linalg.svd(qa.T @ qb, compute_uv=False).min())


@pytest.mark.ray
def test_warm_start_reaches_the_cold_labels_in_no_more_steps(fits):
    cold, warm, single = fits
    assert adjusted_rand_score(cold.labels_, warm.labels_) >= 0.99
    np.testing.assert_allclose(warm.eigenvalues_, cold.eigenvalues_, atol=1e-8)
    info, ref = warm.eigensolver_, cold.eigensolver_
    assert info["warm_columns"] == 16
    assert "warm_columns" not in ref
    # the carried patterns start the Lanczos process; the cutoff is the cold one (the
    # spectrum count's), so the warm fit costs no more than the cold one
    assert info["cutoff"] == ref["cutoff"] and info["degree"] == ref["degree"]
    assert info["lanczos_steps"] <= ref["lanczos_steps"], (info, ref)
    assert info["products"] <= ref["products"], (info, ref)
    assert info["attempts"] == 1
    # the patterns, gathered in the shards' row order only when asked for
    assert warm.eigenvectors_ is None
    assert cold.eigenvectors_.shape == (3000, 16)
    assert _same_span(cold.eigenvectors_, single.eigenvectors_) > 0.999


@pytest.mark.ray
def test_warm_start_equals_the_single_process_warm_start(fits):
    _, warm, single = fits
    # the same rule (start vector from the carried patterns, the cold cutoff rule; the
    # spectrum counts' random vectors differ): the eigenvalues to the 1e-8 the distributed
    # grouper agrees with the single process to, and the same filter degree
    np.testing.assert_allclose(warm.eigenvalues_, single.eigenvalues_, atol=1e-8)
    assert warm.eigensolver_["degree"] == single.solver_info_["degree"]
    assert adjusted_rand_score(single.labels_, warm.labels_) >= 0.99


def _local_warm(X, init, n_blocks, shift):
    """``fit_blocks`` on ``n_blocks`` in-process blocks, the warm start's parts given to
    other blocks than the shards they match (``shift``)."""
    shards = np.array_split(X, 5)
    offs = np.concatenate([[0], np.cumsum([len(s) for s in shards])]).astype(int)
    sources = [[] for _ in range(n_blocks)]
    parts = [[] for _ in range(n_blocks)]
    for i, s in enumerate(shards):
        sources[i % n_blocks].append((i, int(offs[i]), s, None))
        parts[(i + shift) % n_blocks].append((int(offs[i]), len(s), init[offs[i]:offs[i + 1]]))
    ex = LocalExecutor([RowBlock(i, n_blocks) for i in range(n_blocks)])
    params = {**KW, "gamma": 1.0 / X.shape[1]}
    return fit_blocks(ex, sources, n_features=X.shape[1], warm_start=WarmStart(parts, 16),
                      **params)


def test_warm_start_rows_reach_their_blocks_whatever_the_blocking(rounds):
    X, init = rounds
    one = _local_warm(X, init, 1, 0)
    three = _local_warm(X, init, 3, 1)
    assert three["eigensolver"]["warm_columns"] == 16
    np.testing.assert_allclose(three["eigenvalues"], one["eigenvalues"], atol=1e-10)
    # the cutoff is the spectrum count's (a warm start gives the start vector only): its
    # random vectors are the same with any blocking, but its Lanczos quadrature sums in
    # another order, so the level moves by round-off amplified (3.5e-4 measured here)
    assert three["eigensolver"]["cutoff"] == pytest.approx(one["eigensolver"]["cutoff"],
                                                           abs=2e-3)
    assert three["eigensolver"]["degree"] == one["eigensolver"]["degree"]
    np.testing.assert_array_equal(three["labels"], one["labels"])
    with pytest.raises(InputError, match="must cover the 3000 input rows once"):
        ex = LocalExecutor([RowBlock(0, 1)])
        fit_blocks(ex, [[(0, 0, X, None)]], n_features=X.shape[1],
                   warm_start=WarmStart([[(0, 2999, init[:2999])]], 16),
                   **{**KW, "gamma": 1.0 / X.shape[1]})


@pytest.mark.ray
@pytest.mark.parametrize("case", ["rows", "ndim", "nan"])
def test_bad_init_is_refused_as_the_single_process_refuses_it(ray_local, rounds, case):
    X, init = rounds
    bad = {"rows": init[:-1], "ndim": init[:, 0],
           "nan": np.where(np.arange(3000)[:, None] == 2000, np.nan, init)}[case]
    with pytest.raises(InputError) as single:
        GFTGrouper(affinity="knn", solver="chebyshev", **KW).fit(X, init_eigenvectors=bad)
    with pytest.raises(InputError, match="init_eigenvectors: ") as dist:
        _dist().fit(np.array_split(X, 4), init_eigenvectors=bad)
    assert str(dist.value) == str(single.value)
    if case != "nan":
        assert "expected shape (3000, k) (one row per row of X)" in str(dist.value)


@pytest.mark.ray
def test_max_graph_size_starts_from_the_graph_rows(ray_local, rounds):
    from logosp.config import GrouperConfig
    from logosp.distributed import DistributedSuperpointGrouping
    from logosp.grouping import SuperpointGrouping

    X, init = rounds
    X, init = X[:900], init[:900]
    g = GrouperConfig(n_classes=6, n_groups=10, n_patterns=16, n_init=2, max_graph_size=600,
                      warm_start=True)
    # one worker: the exchanges between workers are the fixture's fits' business
    dist = DistributedSuperpointGrouping("distributed", g, num_workers=1,
                                         num_cpus_per_worker=0, keep_workers=True)
    single = SuperpointGrouping("sparse", g)  # g.solver: "chebyshev", the workers' method
    for block in np.array_split(X, 5):
        dist.add(block)
        single.add(block)
    labels, _, info = dist.group(init_eigenvectors=init)
    ref, _, ref_info = single.group(init_eigenvectors=init)
    assert info["warm_start"] is True and info["n_graph_rows"] == 600
    # the single process's graph rows and their carried patterns: every column kept
    assert info["solver_info"]["warm_columns"] == 16
    assert info["solver_info"]["degree"] == ref_info["solver_info"]["degree"]
    assert adjusted_rand_score(ref, labels) >= 0.95
    # the next round's start, on every row: zero outside the graph
    U = dist.eigenvectors
    assert U.shape == (900, 16) and U.dtype == np.float32
    assert int((np.abs(U).sum(1) > 0).sum()) == 600
    assert _same_span(U, single.eigenvectors) > 0.999
    with pytest.raises(InputError, match=r"expected shape \(900, k\)"):
        dist.group(init_eigenvectors=init[:10])


# ------------------------------------------------------------------------- the pipeline
@pytest.mark.ray
def test_a_distributed_round_reads_and_writes_its_patterns(ray_local, tiny_demo_store,
                                                           tmp_path):
    from logosp.config import apply_overrides, get_preset
    from logosp.pipeline.train import with_grouping
    from logosp.training.pseudo_labels import (
        load_pseudo_labels,
        make_pseudo_labels,
        patterns_path,
    )
    from logosp.training.spec import TrainSpec

    store = tmp_path / "store"  # the distributed path writes its rows to the store
    shutil.copytree(tiny_demo_store, store)
    # ~100 superpoints grown to fewer in round 1; few patterns so that the filtered
    # Lanczos (not the subspace iteration of a tiny problem) runs
    cfg = apply_overrides(get_preset("demo"), ["grouper.n_groups=6", "grouper.n_patterns=8",
                                               "grouper.warm_start=true"])

    def spec(run, grouper):
        return TrainSpec(cfg=cfg, store=str(store), names=("room_0000", "room_0001",
                                                            "room_0002"),
                         run_dir=str(tmp_path / run), grouper=grouper, distill=False)

    # round 0's patterns file, written by the in-process path (the same file either way),
    # in both runs
    first = make_pseudo_labels(spec("sparse", "sparse"), 0, evaluate=False)
    (tmp_path / "dist").mkdir()
    shutil.copy(patterns_path(tmp_path / "sparse", 0), patterns_path(tmp_path / "dist", 0))
    wired = with_grouping(spec("dist", "distributed"))
    # one worker reserving no CPU (the 2-CPU head is shared)
    dist = dataclasses.replace(wired, grouping=functools.partial(
        wired.grouping, chunk_rows=40, num_workers=1, num_cpus_per_worker=0,
        keep_workers=True))
    second = make_pseudo_labels(dist, 1, evaluate=False)
    g = second["grouping"]
    assert g["method"] == "distributed" and g["warm_start"] is True
    assert g["solver_info"]["warm_columns"] > 0
    assert second["n_superpoints"] < first["n_superpoints"]  # the superpoints grew
    with np.load(patterns_path(dist.run_dir, 1)) as z:  # for round 2
        assert z["eigenvectors"].shape == (second["n_superpoints"], 8)
        assert z["eigenvectors"].dtype == np.float32
        assert np.abs(z["eigenvectors"]).sum(0).min() > 0
    # the in-process round 1 from the same patterns: the distributed grouper's agreement
    ref = make_pseudo_labels(spec("sparse", "sparse"), 1, evaluate=False)
    assert ref["grouping"]["warm_start"] is True
    names = ("room_0000", "room_0001", "room_0002")
    got = np.concatenate([load_pseudo_labels(dist.run_dir, 1)[0][n] for n in names])
    want = np.concatenate([load_pseudo_labels(tmp_path / "sparse", 1)[0][n] for n in names])
    keep = want >= 0
    assert keep.mean() > 0.5
    assert adjusted_rand_score(want[keep], got[keep]) >= 0.95
