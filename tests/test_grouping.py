"""GFTGrouper: estimator contract, input handling, presets, and the two paths' quality."""

from __future__ import annotations

import logging
import pickle
import warnings

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.metrics import adjusted_rand_score

from logosp.exceptions import ConfigError, ConvergenceWarning, InputError
from logosp.grouping import (
    GROUPER_PRESETS,
    GFTGrouper,
    GrouperParameterError,
    make_unit_mixture,
)

SMALL = dict(n_classes=4, n_groups=6, gamma=1.0)


@pytest.fixture(scope="module")
def mix():
    return make_unit_mixture(240, 24, 4, noise=0.08, random_state=7)


def fit_quiet(est, X, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return est.fit(X, **kw)


# -------------------------------------------------------------------------------- contract
def test_params_roundtrip_and_clone():
    g = GFTGrouper(n_classes=7, n_groups=9, affinity="knn", n_neighbors=5, random_state=3)
    p = g.get_params()
    assert p["n_classes"] == 7 and p["affinity"] == "knn" and p["random_state"] == 3
    c = clone(g)
    assert c is not g and c.get_params() == p
    g.set_params(n_groups=11)
    assert g.n_groups == 11 and c.n_groups == 9
    assert not hasattr(c, "labels_")


def test_init_stores_params_only():
    g = GFTGrouper(gamma="auto", n_patterns=-5)  # invalid, but __init__ must not check
    assert g.n_patterns == -5
    with pytest.raises(GrouperParameterError, match="n_patterns"):
        g.fit(np.eye(30, 8))


@pytest.mark.parametrize("verbose", [False, True])
def test_verbose_logs_each_stage_at_info(mix, caplog, verbose):
    X, _ = mix
    caplog.set_level(logging.INFO, logger="logosp")
    g = fit_quiet(GFTGrouper(verbose=verbose, **SMALL), X)
    lines = [r.getMessage() for r in caplog.records if r.name == "logosp.grouping.gft"]
    if verbose:
        assert {f"GFTGrouper: {stage} " for stage in g.timings_} == {
            line.rsplit(" ", 1)[0] + " " for line in lines}, lines
    else:
        assert lines == []


def test_fit_attributes(mix):
    X, y = mix
    g = GFTGrouper(**SMALL)
    assert fit_quiet(g, X) is g
    S, d = X.shape
    assert g.labels_.shape == (S,) and g.labels_.dtype == np.int64
    assert g.cluster_centers_.shape == (4, d)
    np.testing.assert_allclose(np.linalg.norm(g.cluster_centers_, axis=1), 1, atol=1e-5)
    assert g.n_features_in_ == d
    assert g.eigenvalues_.shape == (g.n_patterns_,)
    assert g.eigenvectors_.shape == (S, g.n_patterns_)
    assert g.pattern_groups_.shape == (g.n_patterns_,)
    assert set(np.unique(g.pattern_groups_)) == set(range(6))
    assert 0.99 <= g.captured_energy_ <= 1.0 or g.n_patterns_ == S - 1
    assert g.solver_ == "eigh" and g.n_graph_components_ == 1
    assert {"affinity", "eigensolver", "kmeans_patterns", "label"} <= set(g.timings_)
    assert adjusted_rand_score(y, g.labels_) > 0.99
    np.testing.assert_array_equal(g.predict(X), g.labels_)
    T = g.transform(X)
    assert T.shape == (S, 4) and T.dtype == np.float32
    np.testing.assert_array_equal(T.argmax(1), g.labels_)


def test_fit_predict_and_fit_transform_match_fit(mix):
    X, _ = mix
    a = fit_quiet(GFTGrouper(**SMALL), X)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        np.testing.assert_array_equal(GFTGrouper(**SMALL).fit_predict(X), a.labels_)
        np.testing.assert_allclose(GFTGrouper(**SMALL).fit_transform(X), a.transform(X))


@pytest.mark.parametrize("affinity", ["dense", "knn"])
def test_idempotent_and_deterministic(mix, affinity):
    X, _ = mix
    kw = dict(SMALL, affinity=affinity, n_neighbors=8, n_patterns=20, solver="auto")
    if affinity == "dense":
        kw.pop("n_patterns")
    g = GFTGrouper(**kw)
    first = fit_quiet(g, X).labels_.copy()
    vals = g.eigenvalues_.copy()
    np.testing.assert_array_equal(fit_quiet(g, X).labels_, first)  # refit: same
    np.testing.assert_array_equal(g.eigenvalues_, vals)
    other = fit_quiet(GFTGrouper(**kw), X)
    np.testing.assert_array_equal(other.labels_, first)  # same seed: same
    np.testing.assert_array_equal(other.pattern_groups_, g.pattern_groups_)


def test_pickle_roundtrip(mix):
    X, _ = mix
    g = fit_quiet(GFTGrouper(**SMALL), X)
    h = pickle.loads(pickle.dumps(g))
    np.testing.assert_array_equal(h.predict(X), g.predict(X))


def test_unfitted_predict_raises():
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError):
        GFTGrouper().predict(np.eye(3))


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("bad, match", [
    (lambda X: np.where(np.arange(X.size).reshape(X.shape) == 5, np.nan, X), "NaN or infinity"),
    (lambda X: np.where(np.arange(X.size).reshape(X.shape) == 5, np.inf, X), "NaN or infinity"),
    (lambda X: np.vstack([X[:3], np.zeros((1, X.shape[1])), X[3:]]), r"zero norm \(first: row 3\)"),
    (lambda X: X[:, 0], "2-D array.*reshape"),
    (lambda X: X.astype(np.complex64), "Complex data not supported"),
    (lambda X: X[:3], "fewer than n_classes=4"),
    (lambda X: np.where(np.arange(X.size).reshape(X.shape) == 5, "a", X.astype(object)),
     "dtype object holding values that are not numbers"),
])
def test_bad_input_errors(mix, bad, match):
    X, _ = mix
    with pytest.raises(InputError, match=match):
        GFTGrouper(**SMALL).fit(bad(X))


def test_bad_parameters_name_the_fix(mix):
    X, _ = mix
    with pytest.raises(GrouperParameterError, match="'affinity' parameter of GFTGrouper"):
        GFTGrouper(affinity="full").fit(X)
    with pytest.raises(GrouperParameterError, match="n_groups=30 is larger than n_patterns=20"):
        GFTGrouper(n_classes=4, n_groups=30, affinity="knn", n_patterns=20).fit(X)
    with pytest.raises(GrouperParameterError, match="solver='eigh'"):
        GFTGrouper(affinity="knn", solver="arpack", n_patterns="energy").fit(X)
    with pytest.raises(InputError, match="n_groups=300 is larger than the"):
        fit_quiet(GFTGrouper(n_classes=4, n_groups=300, gamma=1.0), X)
    with pytest.raises(InputError, match="n_neighbors=500"):
        GFTGrouper(n_classes=4, n_groups=6, affinity="knn", n_neighbors=500,
                   n_patterns=10).fit(X)
    # these errors are also ValueErrors (scikit-learn conventions) and ConfigErrors (CLI)
    with pytest.raises(ValueError):
        GFTGrouper(n_classes=0).fit(X)
    with pytest.raises(ConfigError):
        GFTGrouper(n_classes=0).fit(X)


@pytest.mark.parametrize("params, match", [
    (dict(n_classes=2.5), r"'n_classes' parameter of GFTGrouper must be an int in the range "
                          r"\[1, inf\). Got 2.5 instead"),
    (dict(gamma=0), r"'gamma' parameter .* must be a float in the range \(0.0, inf\) or a str "
                    r"among \{'auto'\}. Got 0 instead"),
    (dict(random_state="x"), r"'random_state' parameter .* None, an int .* or an instance of "
                             r"'numpy.random._generator.Generator'"),
    (dict(keep_eigenvectors=1), "'keep_eigenvectors' parameter .* 'bool'"),
    (dict(n_jobs=True), "'n_jobs' parameter"),
])
def test_parameter_messages(mix, params, match):
    with pytest.raises(GrouperParameterError, match=match) as err:
        GFTGrouper(**params).fit(mix[0])
    assert isinstance(err.value, (ValueError, TypeError))


def test_predict_checks_features(mix):
    X, _ = mix
    g = fit_quiet(GFTGrouper(**SMALL), X)
    with pytest.raises(InputError, match="X has 5 features, but GFTGrouper is expecting 24"):
        g.predict(X[:, :5])


# ------------------------------------------------------------------------- input kinds
def test_integer_list_and_object_input_read_as_floats():
    rng = np.random.default_rng(3)
    centres = rng.integers(0, 40, size=(4, 12))
    Xi = np.repeat(centres, 30, axis=0) + rng.integers(0, 3, size=(120, 12))
    y = np.repeat(np.arange(4), 30)
    ref = fit_quiet(GFTGrouper(**SMALL), Xi.astype(np.float64)).labels_
    assert adjusted_rand_score(y, ref) > 0.99
    for X in (Xi, Xi.astype(np.int8), Xi.tolist(), Xi.astype(object)):
        np.testing.assert_array_equal(fit_quiet(GFTGrouper(**SMALL), X).labels_, ref)
    with pytest.raises(TypeError, match="argument must be a string or a real number"):
        bad = Xi.astype(object)
        bad[0, 0] = {"a": 1}
        GFTGrouper(**SMALL).fit(bad)


def test_sample_weight_array_likes(mix):
    X, _ = mix
    w = np.random.default_rng(1).integers(1, 9, X.shape[0])
    ref = fit_quiet(GFTGrouper(**SMALL), X, sample_weight=w.astype(np.float64))
    for sw in (w, w.tolist(), w.astype(np.int32)):
        g = fit_quiet(GFTGrouper(**SMALL), X, sample_weight=sw)
        np.testing.assert_array_equal(g.labels_, ref.labels_)
    with pytest.raises(InputError, match=r"expected shape \(240,\)"):
        GFTGrouper(**SMALL).fit(X, sample_weight=np.ones((X.shape[0], 2)))


def test_convergence_warning_is_sklearns():
    from sklearn.exceptions import ConvergenceWarning as SkConvergenceWarning

    assert issubclass(ConvergenceWarning, SkConvergenceWarning)
    X, _ = make_unit_mixture(400, 32, 4, noise=0.02, random_state=5)
    # 4 components for 3 classes: a warning (describe_components)
    with pytest.warns(SkConvergenceWarning, match="not connected"):
        GFTGrouper(n_classes=3, n_groups=6, affinity="knn", n_neighbors=5, n_patterns=12,
                   gamma="auto").fit(X)


def test_n_jobs_limits_pools_during_fit_only(mix, monkeypatch):
    import torch
    from threadpoolctl import threadpool_info

    import logosp.grouping.gft as gft

    X, _ = mix
    before_torch = torch.get_num_threads()
    before_pools = [p["num_threads"] for p in threadpool_info()]
    seen = {}
    real = gft.dense_affinity

    def spy(*a, **k):
        seen["torch"] = torch.get_num_threads()
        seen["pools"] = {p["num_threads"] for p in threadpool_info()}
        return real(*a, **k)

    monkeypatch.setattr(gft, "dense_affinity", spy)
    fit_quiet(GFTGrouper(**SMALL, n_jobs=1), X)
    assert seen == {"torch": 1, "pools": {1}}
    assert torch.get_num_threads() == before_torch
    assert [p["num_threads"] for p in threadpool_info()] == before_pools


def test_numpy_torch_memmap_dtypes_agree(mix, tmp_path):
    import torch
    X, _ = mix
    ref = fit_quiet(GFTGrouper(**SMALL, dtype="float32"), X.astype(np.float32)).labels_
    np.testing.assert_array_equal(
        fit_quiet(GFTGrouper(**SMALL, dtype="float32"), torch.from_numpy(X.astype(np.float32))).labels_,
        ref)
    X16 = X.astype(np.float16)
    mm = np.lib.format.open_memmap(tmp_path / "f.npy", mode="w+", dtype=np.float16, shape=X.shape)
    mm[:] = X16
    mm.flush()
    mm = np.load(tmp_path / "f.npy", mmap_mode="r")
    a = fit_quiet(GFTGrouper(**SMALL), X16).labels_
    np.testing.assert_array_equal(fit_quiet(GFTGrouper(**SMALL), mm).labels_, a)
    np.testing.assert_array_equal(fit_quiet(GFTGrouper(**SMALL), torch.from_numpy(X16)).labels_, a)
    assert adjusted_rand_score(a, ref) > 0.99  # half precision input barely matters here


def test_lazy_inputs_give_identical_results(mix):
    import dask
    import dask.array as da

    X, _ = mix
    kw = dict(SMALL, affinity="knn", n_neighbors=8, n_patterns=20)
    ref = fit_quiet(GFTGrouper(**kw), X)
    blocks = [X[i:i + 50] for i in range(0, X.shape[0], 50)]
    # a dask array built from delayed per-"scene" loads, as a store's shards would be
    lazy = da.concatenate([da.from_delayed(dask.delayed(lambda b=b: b)(), shape=b.shape,
                                           dtype=b.dtype) for b in blocks])
    for src in (lazy, iter(blocks), lambda: iter(blocks)):
        g = fit_quiet(GFTGrouper(**kw), src)
        np.testing.assert_array_equal(g.labels_, ref.labels_)
        np.testing.assert_array_equal(g.cluster_centers_, ref.cluster_centers_)
    np.testing.assert_array_equal(ref.predict(lazy), ref.labels_)
    with pytest.raises(InputError, match="no blocks"):
        GFTGrouper(**kw).fit(iter([]))


def test_sample_weight(mix):
    X, _ = mix
    a = fit_quiet(GFTGrouper(**SMALL), X)
    b = fit_quiet(GFTGrouper(**SMALL), X, sample_weight=np.ones(X.shape[0]))
    np.testing.assert_array_equal(a.labels_, b.labels_)
    np.testing.assert_allclose(a.cluster_centers_, b.cluster_centers_, atol=1e-6)
    w = np.random.default_rng(0).uniform(1, 50, X.shape[0])
    c = fit_quiet(GFTGrouper(**SMALL), X, sample_weight=w)
    assert not np.allclose(c.cluster_centers_, a.cluster_centers_)
    with pytest.raises(InputError, match="sample_weight"):
        GFTGrouper(**SMALL).fit(X, sample_weight=np.ones(5))
    with pytest.raises(InputError, match="non-negative"):
        GFTGrouper(**SMALL).fit(X, sample_weight=-np.ones(X.shape[0]))


# ------------------------------------------------------------------------------- presets
def test_presets():
    assert set(GROUPER_PRESETS) >= {"paper", "authors_code", "sparse"}
    a = GFTGrouper.from_preset("authors_code", n_classes=12)
    assert (a.dtype, a.max_graph_size, a.n_init, a.gamma, a.n_classes) == (
        "float32", 30000, 10, "auto", 12)
    assert GFTGrouper.from_preset("sparse").affinity == "knn"
    assert GFTGrouper.from_preset("paper").gamma == 1.0
    with pytest.raises(ConfigError, match="unknown grouper preset 'fast'"):
        GFTGrouper.from_preset("fast")


def test_authors_code_subsample_labels_every_row():
    X, y = make_unit_mixture(500, 24, 4, noise=0.05, random_state=2)
    g = fit_quiet(GFTGrouper.from_preset("authors_code", n_classes=4, n_groups=6,
                                         max_graph_size=200), X)
    assert g.graph_indices_.shape == (200,) and np.unique(g.graph_indices_).size == 200
    assert g.labels_.shape == (500,) and g.graph_labels_.shape == (200,)
    assert adjusted_rand_score(y, g.labels_) > 0.95
    # graph rows keep (nearly all) their K-means class under the cosine relabelling
    assert adjusted_rand_score(g.graph_labels_, g.labels_[g.graph_indices_]) > 0.95


def test_precision_guard():
    # gamma = 1/384 squeezes the nontrivial spectrum within ~1e-4 of 1: too fine for float32
    X, _ = make_unit_mixture(600, 384, 4, noise=0.15, random_state=2)
    with pytest.warns(ConvergenceWarning, match="dtype=float32.*use dtype='float64'"):
        GFTGrouper(n_classes=4, n_groups=6, gamma="auto", dtype="float32").fit(X)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        GFTGrouper(n_classes=4, n_groups=6, gamma="auto", dtype="float64").fit(X)


# ------------------------------------------------------------------------- sparse path
@pytest.mark.parametrize("solver, pre", [("arpack", None), ("lobpcg", None), ("lobpcg", "amg")])
def test_sparse_path_recovers_mixture(solver, pre):
    X, y = make_unit_mixture(1500, 32, 6, noise=0.08, random_state=4)
    g = fit_quiet(GFTGrouper(n_classes=6, n_groups=10, affinity="knn", n_neighbors=10,
                             n_patterns=30, solver=solver, preconditioner=pre, gamma="auto",
                             tol=1e-6), X)
    assert adjusted_rand_score(y, g.labels_) > 0.99
    assert g.n_patterns_ == 30 and 0 < g.captured_energy_ < 1
    assert np.all(np.diff(g.eigenvalues_) >= -1e-8)  # lowest frequencies, ascending


def test_sparse_disconnected_graph_is_logged_and_groups(caplog):
    # one component per class: handled exactly (the contrasts kept as the lowest patterns),
    # so an INFO line and no warning
    X, y = make_unit_mixture(400, 32, 4, noise=0.02, random_state=5)
    with warnings.catch_warnings(), caplog.at_level(logging.INFO, logger="logosp.grouping"):
        warnings.simplefilter("error", ConvergenceWarning)
        g = GFTGrouper(n_classes=4, n_groups=6, affinity="knn", n_neighbors=5, n_patterns=12,
                       gamma="auto").fit(X)
    assert g.n_graph_components_ == 4
    notes = [r for r in caplog.records if "graph is not connected: 4 components" in r.message]
    assert len(notes) == 1
    assert notes[0].levelno == logging.INFO and notes[0].name == "logosp.grouping.gft"
    assert "raise n_neighbors" not in notes[0].message  # nothing to act on
    assert adjusted_rand_score(y, g.labels_) > 0.99


@pytest.mark.parametrize("kw, why", [
    (dict(n_classes=3, n_patterns=12), "more components than n_classes=3"),
    (dict(n_classes=4, n_patterns=5, n_groups=4), "more than half of n_patterns=5"),
])
def test_sparse_graph_in_too_many_components_warns(kw, why):
    # components that crowd out the classes or patterns asked for: worth acting on
    X, _ = make_unit_mixture(400, 32, 4, noise=0.02, random_state=5)
    params = dict(n_groups=6, affinity="knn", n_neighbors=5, gamma="auto")
    params.update(kw)
    with pytest.warns(ConvergenceWarning, match=rf"4 components.*{why}.*raise n_neighbors"):
        GFTGrouper(**params).fit(X)


# --------------------------------------------------------- exact reproduction of the authors
def authors_steps(feats: np.ndarray, n_classes: int, n_groups: int, energy: float = 0.99):
    """The authors' grouping written out straight (DESIGN.md section 2 step 5), float64."""
    from scipy.linalg import eigh
    from scipy.sparse.csgraph import laplacian
    from scipy.spatial.distance import cdist
    from sklearn.cluster import KMeans

    f = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    A = np.exp(-(1.0 / f.shape[1]) * cdist(f, f))
    L = laplacian(A, normed=True)
    _, U = eigh(L)
    piv = np.abs(U).argmax(0)  # canonical sign
    U = U * np.sign(U[piv, np.arange(U.shape[1])])
    amp = U.T @ f
    e = (amp[1:] ** 2).sum(-1)
    U, amp = U[:, 1:], amp[1:]
    order = np.argsort(-e, kind="stable")
    acc, keep = 0.0, []
    for i, j in enumerate(order):
        acc += e[j]
        keep.append(j)
        if acc > e.sum() * energy:
            break
    if i >= n_groups:
        U, amp = U[:, keep], amp[keep]
    groups = KMeans(n_groups, n_init=10, random_state=0).fit_predict(amp.astype(np.float32))
    V = np.stack([U[:, groups == g].mean(1) for g in range(n_groups)], axis=1)
    cls = KMeans(n_classes, n_init=10, random_state=0).fit_predict(V.astype(np.float32))
    C = np.stack([f[cls == c].mean(0) for c in range(n_classes)])
    C /= np.linalg.norm(C, axis=1, keepdims=True)
    return (f @ C.T).argmax(1)


@pytest.mark.slow
def test_dense_path_equals_straight_reimplementation_3000():
    X, _ = make_unit_mixture(3000, 384, 20, noise=0.15, random_state=11)
    ref = authors_steps(X.astype(np.float64), 20, 50)
    g = GFTGrouper(n_classes=20, n_groups=50, gamma="auto", dtype="float64").fit(X)
    assert adjusted_rand_score(ref, g.labels_) >= 0.99


def test_dense_path_equals_straight_reimplementation_small():
    X, _ = make_unit_mixture(400, 48, 5, noise=0.12, random_state=12)
    ref = authors_steps(X.astype(np.float64), 5, 8)
    g = GFTGrouper(n_classes=5, n_groups=8, gamma="auto").fit(X)
    assert adjusted_rand_score(ref, g.labels_) >= 0.99


# ------------------------------------------------------------- scikit-learn's own checks
# The two checks GFTGrouper cannot pass by design (every other check of scikit-learn's suite
# runs and passes, integer, list, object and pandas inputs included), each with the exact
# failure it must end in: a check that starts passing, or fails some other way, fails here
# (scikit-learn's own expected_failed_checks would mark them non-strict xfails, which pass
# on any failure and on none).
_EXPECTED_FAILURES = {
    # Its integer copy of the data, 3 * uniform(20, 5) truncated, has an all-zero row (row 15).
    # The grouper works on cosine geometry: a row of zero norm has no direction, so it is
    # rejected with an error naming the row rather than given an arbitrary class (as
    # test_bad_input_errors pins). Float inputs of the same check pass.
    "check_estimators_dtypes": (InputError, r"1 row\(s\) have zero norm \(first: row 15\)"),
    # A weight of 2 is not a duplicated row for a graph method: a duplicate is a new graph node
    # at distance 0 from the original (an edge of affinity 1, a kNN neighbour) and adds a
    # pattern antisymmetric in the pair to the spectrum; weights (superpoint sizes) weigh the centroids and the
    # K-means of the embedding instead. scikit-learn's own SpectralClustering takes none.
    "check_sample_weight_equivalence_on_dense_data": (
        AssertionError, r"fitting with `sample_weight` is not equivalent to fitting with "
                        r"removed or repeated data points"),
}


def _check_name(check) -> str:
    """The name of a scikit-learn check (a function, possibly wrapped in partials)."""
    while hasattr(check, "func"):
        check = check.func
    return check.__name__


from sklearn.utils.estimator_checks import estimator_checks_generator

# check_array_api_input raises SkipTest unless SCIPY_ARRAY_API=1 was set before scipy was
# imported, which would switch scipy's array API mode for the whole test process: it runs
# in its own interpreter instead (test_sklearn_array_api_check_in_its_own_process).
_ARRAY_API_CHECK = "check_array_api_input"
_SKLEARN_CHECKS = [(e, c) for e, c in
                   estimator_checks_generator(GFTGrouper(n_classes=2, n_groups=3, gamma=1.0))
                   if _check_name(c) != _ARRAY_API_CHECK]


def _check_id(check) -> str:
    """``name(kwargs)`` of a check, as scikit-learn's own test ids."""
    kw = getattr(check, "keywords", {}) or {}
    return _check_name(check) + (f"({','.join(f'{k}={v}' for k, v in kw.items())})"
                                 if kw else "")


@pytest.mark.parametrize("estimator, check", _SKLEARN_CHECKS,
                         ids=[_check_id(c) for _, c in _SKLEARN_CHECKS])
def test_sklearn_estimator_checks(estimator, check):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        expected = _EXPECTED_FAILURES.get(_check_name(check))
        if expected is None:
            check(estimator)
        else:
            with pytest.raises(expected[0], match=expected[1]):
                check(estimator)


def test_sklearn_array_api_check_in_its_own_process():
    # The check left out above, with scipy's array API mode on from the start.
    import os
    import subprocess
    import sys

    code = ("from sklearn.utils.estimator_checks import estimator_checks_generator\n"
            "from logosp.grouping import GFTGrouper\n"
            "ran = 0\n"
            "for e, c in estimator_checks_generator(GFTGrouper(n_classes=2, n_groups=3, "
            "gamma=1.0)):\n"
            "    f = c\n"
            "    while hasattr(f, 'func'):\n"
            "        f = f.func\n"
            f"    if f.__name__ == {_ARRAY_API_CHECK!r}:\n"
            "        c(e)\n"
            "        ran += 1\n"
            "print('ran', ran)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300, env={**os.environ, "SCIPY_ARRAY_API": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split() == ["ran", "1"], r.stdout


def test_expected_failures_name_real_checks():
    # A renamed check in a later scikit-learn would otherwise run unguarded and the entry
    # above would silently guard nothing.
    from sklearn.utils.estimator_checks import estimator_checks_generator

    names = {_check_name(c) for _, c in
             estimator_checks_generator(GFTGrouper(n_classes=2, n_groups=3, gamma=1.0))}
    assert set(_EXPECTED_FAILURES) <= names, set(_EXPECTED_FAILURES) - names
