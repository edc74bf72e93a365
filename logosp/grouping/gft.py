"""The GFT grouper: top-down grouping of superpoints in the graph-frequency domain.

LogoSP (CVPR 2025, Sec. 3.3; DESIGN.md section 2 step 5). Given unit superpoint features
``F`` (S x d): build an affinity graph ``a_ij = exp(-gamma ||f_i - f_j||)``, take the
eigenvectors ``U`` of its normalised Laplacian (the global patterns), compute frequency
features ``U^T F`` (one row per pattern), drop the constant pattern(s), select patterns,
K-means the pattern rows into ``n_groups`` groups, average the eigenvectors of each group into
``V`` (S x n_groups), K-means the rows of ``V`` into ``n_classes`` classes, take the normalised
mean feature of each class as its centroid, and label every superpoint by cosine argmax to the
centroids.

Two paths:

- **dense** (``affinity="dense"``, ``solver="eigh"``): the authors' algorithm step for step, on
  the full S x S graph (or a random ``max_graph_size`` subsample of it, as their code does
  above 30,000), with their 99 %-energy pattern rule. Cost O(S^3) time, O(S^2) memory.
- **sparse** (``affinity="knn"``): a symmetrised kNN graph with the same weights, and a partial
  eigensolver (ARPACK or LOBPCG) for the ``n_patterns`` lowest-frequency nontrivial patterns.
  The energy rule cannot be used there (on a kNN graph it keeps nearly every pattern, and a
  partial solver never sees them all), so the sparse path keeps the ``n_patterns``
  lowest-frequency patterns and reports the share of the (nontrivial) energy they hold in
  ``captured_energy_``; and it scales each pattern by its amplitude ``||u_i^T F||`` when
  averaging a group (``pattern_weighting="amplitude"``), because among a kNN graph's lowest
  patterns many are within-class oscillations carrying almost no feature energy, which the
  plain average lets into the embedding (benchmarks/README.md, "pattern weighting").

Disconnected graphs: the global constant pattern ``d^{1/2}`` is removed as on a connected
graph, and the other ``n_components - 1`` null-space patterns (constant per component,
contrasting components: the most informative patterns such a graph has) are kept as the
lowest, frequency 0. The components are an INFO log line (logger ``logosp.grouping.gft``), or
a :class:`~logosp.exceptions.ConvergenceWarning` when they outnumber the classes or take more
than half of the patterns (:func:`describe_components`).
"""

from __future__ import annotations

import contextlib
import logging
import numbers
import time
import warnings
from typing import NamedTuple, Optional

import numpy as np
from sklearn.base import BaseEstimator, ClusterMixin, TransformerMixin
from sklearn.utils.validation import check_is_fitted

from logosp.exceptions import ConfigError, ConvergenceWarning, InputError
from logosp.grouping._params import Interval, Options, validate_parameters
from logosp.grouping._validation import check_features, check_sample_weight
from logosp.grouping.eigensolvers import (
    canonical_sign,
    dense_eigh,
    laplacian_eigenpairs,
    require_pyamg,
)
from logosp.grouping.kmeans import kmeans
from logosp.grouping.knn_graph import knn_graph, knn_search
from logosp.grouping.laplacian import (
    _degrees,
    dense_affinity,
    graph_components,
    normalized_laplacian,
    trivial_eigenvectors,
)
from logosp.grouping.steps import (
    GrouperParameterError,
    subsample_rows,
    auto_n_patterns,
    between_component_basis,
    check_groups_fit_patterns,
    check_n_patterns,
    checked_init,
    class_sums,
    contiguous,
    cosine_argmax,
    describe_components,
    group_embedding,
    group_patterns,
    report_components,
    resolve_weighting,
    select_patterns,
    unit_centroids,
)
from logosp.utils import check_random_state, derive_seed
from logosp.utils.memory import check_memory

__all__ = ["GROUPER_PRESETS", "GFTGrouper", "GrouperParameterError", "auto_n_patterns",
           "describe_components", "unit_centroids"]

log = logging.getLogger(__name__)


#: Named parameter sets for :meth:`GFTGrouper.from_preset`.
#:
#: ``"paper"``
#:     The method as the paper writes it: dense graph of all superpoints, gamma = 1, exact
#:     float64 ``eigh``, 99 % energy, K-means with 10 restarts. O(S^3).
#: ``"authors_code"``
#:     What the published code does: gamma = 1 / n_features, float32 ``eigh``, a random
#:     30,000-superpoint subsample for the graph when S is larger, scikit-learn
#:     ``KMeans(random_state=0)`` with the then-default ``n_init=10``, 99 % energy (all patterns
#:     when fewer than ``n_groups`` reach it), every superpoint labelled by cosine argmax.
#: ``"sparse"``
#:     Dataset scale without subsampling: 10-NN graph (exact search up to 50,000 rows, IVF on a
#:     PCA-32 copy with full-dimension re-ranking beyond), gamma = 1 / n_features, the
#:     Chebyshev-filtered Lanczos solver (``solver="chebyshev"``: float32 products, float64
#:     Rayleigh-Ritz; tol 1e-4) for the :func:`auto_n_patterns` lowest-frequency patterns
#:     (100 for ScanNet's 50 groups), amplitude-weighted group averages.
GROUPER_PRESETS: dict[str, dict] = {
    "paper": dict(affinity="dense", solver="eigh", gamma=1.0, dtype="float64",
                  n_patterns="energy", energy=0.99, max_graph_size=None, n_init=10),
    "authors_code": dict(affinity="dense", solver="eigh", gamma="auto", dtype="float32",
                         n_patterns="energy", energy=0.99, max_graph_size=30_000, n_init=10,
                         kmeans_backend="sklearn", random_state=0),
    "sparse": dict(affinity="knn", n_neighbors=10, solver="chebyshev", gamma="auto",
                   dtype="float64", n_patterns="auto", pattern_weighting="amplitude",
                   index="auto", max_graph_size=None, n_init=10, tol=1e-4),
}


# Frames between a warning raised directly in ``GFTGrouper._fit`` and the user's call
# (``_fit`` <- ``fit``/``fit_predict``/``fit_transform`` <- user); helpers add their depth.
_USER_LEVEL = 3


class _Clock:
    """Seconds per named stage of a fit (``timings``), each logged as it ends (at
    ``level``)."""

    def __init__(self, level: int = logging.DEBUG):
        self.timings: dict[str, float] = {}
        self.level = level
        self._t = time.perf_counter()

    def stage(self, name: str) -> None:
        t = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + (t - self._t)
        log.log(self.level, "GFTGrouper: %s %.2fs", name, t - self._t)
        self._t = t


class _Seeds(NamedTuple):
    subsample: np.random.Generator
    eigensolver: np.random.Generator
    kmeans: int


class _Spectrum(NamedTuple):
    eigenvectors: np.ndarray   # (n_graph, n) nontrivial patterns, ascending frequency
    eigenvalues: np.ndarray    # (n,) float64
    n_components: int
    solver: str
    trivial_energy: float      # ||g^T F||^2 of the removed global constant pattern g
    n_iter: int
    solver_info: Optional[dict]  # the Chebyshev filter's (EigenResult.filter), else None


def _trivial_energy(Fg: np.ndarray, sqrt_d: np.ndarray) -> float:
    """Energy of the removed trivial pattern ``d^{1/2} / ||d^{1/2}||`` (eigh: column 0 when
    connected)."""
    nd = np.linalg.norm(sqrt_d)
    g = sqrt_d / nd if nd > 0 else np.full(Fg.shape[0], 1.0 / np.sqrt(Fg.shape[0]))
    gF = _project(g[:, None], Fg)[0]
    return float(gF @ gF)


def _between_component_patterns(Y: np.ndarray, sqrt_d: np.ndarray) -> np.ndarray:
    """The ``c - 1`` between-component patterns of a graph in ``c`` components (``Y``: one
    unit null vector per component), canonical signs (:func:`between_component_basis`)."""
    norms = np.array([np.linalg.norm(sqrt_d[Y[:, j] != 0]) for j in range(Y.shape[1])])
    return canonical_sign(Y @ between_component_basis(norms))


def _project(U: np.ndarray, F: np.ndarray, block: int = 65536) -> np.ndarray:
    """``U^T F`` (n_patterns x d) accumulated in U's precision by row blocks, so that a float32
    F of a million rows is never copied to float64 whole."""
    out = np.zeros((U.shape[1], F.shape[1]), dtype=np.float64)
    for s in range(0, F.shape[0], block):
        out += U[s:s + block].T.astype(np.float64) @ F[s:s + block].astype(np.float64)
    return out if U.dtype == np.float64 else out.astype(U.dtype)


def _all_off_diagonal_positive(A: np.ndarray, block: int = 2048) -> bool:
    """Whether every off-diagonal entry of a dense affinity is positive (a connected graph),
    checked by row blocks so no n x n mask is made."""
    n = A.shape[0]
    for s in range(0, n, block):
        rows = A[s:s + block]
        if np.count_nonzero(rows > 0) + np.count_nonzero(
                rows[np.arange(rows.shape[0]), np.arange(s, s + rows.shape[0])] <= 0) < rows.size:
            return False
    return True


def _dense_laplacian_inplace(A: np.ndarray, sqrt_d: np.ndarray) -> np.ndarray:
    """``I - D^{-1/2} A D^{-1/2}`` written over ``A`` (diagonal ignored, as csgraph)."""
    inv = np.where(sqrt_d > 0, 1.0 / np.where(sqrt_d > 0, sqrt_d, 1.0), 0.0).astype(A.dtype)
    for s in range(0, A.shape[0], 2048):
        blk = A[s:s + 2048]
        blk *= inv[s:s + 2048, None]
        blk *= inv[None, :]
        np.negative(blk, out=blk)
    A[np.diag_indices_from(A)] = (sqrt_d > 0).astype(A.dtype)
    return A


class GFTGrouper(ClusterMixin, TransformerMixin, BaseEstimator):
    """Group superpoint features into classes in the graph-frequency domain (LogoSP).

    Parameters
    ----------
    n_classes : int, default=20
        Classes C (ScanNet 20, S3DIS 12, nuScenes 16).
    n_groups : int, default=50
        Pattern groups S' (ScanNet/nuScenes 50, S3DIS 10).
    affinity : {"dense", "knn"}, default="dense"
        Full S x S graph or symmetrised kNN graph.
    n_neighbors : int, default=10
        Neighbours per node for ``affinity="knn"``.
    gamma : float or "auto", default=1/384
        Edge weight ``exp(-gamma * ||f_i - f_j||_2)``. The paper writes gamma = 1; the authors'
        code uses ``1 / n_features`` (``"auto"``), i.e. 1/384 for DINOv2 ViT-S features.
    solver : {"auto", "eigh", "arpack", "chebyshev", "lobpcg", "block_lanczos"}, default="auto"
        ``"auto"``: ``"eigh"`` for dense affinities, ``"chebyshev"`` for kNN ones.
        ``"chebyshev"``: thick-restart Lanczos on a Chebyshev filter of the graph that damps
        the unwanted frequencies (products in the graph's precision on a float32 basis,
        float64 Rayleigh-Ritz): the distributed grouper's eigensolver
        (:func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`) on one block
        holding the whole graph; at 100,000 rows 3.0x faster than plain ARPACK at the same
        tol and closer to its tol-1e-6 patterns (benchmarks/README.md).
        ``"block_lanczos"``: thick-restarted block Lanczos (float32 products, float64
        Rayleigh-Ritz), the solver that makes use of ``fit(..., init_eigenvectors=...)``.
        See :mod:`logosp.grouping.eigensolvers` for the fallbacks.
    n_patterns : int, "energy" or "auto", default="auto"
        Pattern selection. ``"energy"``: the authors' rule (needs every eigenpair, so
        ``solver="eigh"``): patterns by descending energy until ``energy`` of the nontrivial
        energy is reached, all patterns if that keeps no more than ``n_groups``. An int: the
        ``n_patterns`` lowest-frequency nontrivial patterns. ``"auto"``: ``"energy"`` with
        ``solver="eigh"``, else :func:`auto_n_patterns` of the graph rows (the pipeline's
        rule too).
    energy : float, default=0.99
        Energy share of the ``"energy"`` rule.
    pattern_weighting : {"auto", "mean", "amplitude"}, default="auto"
        How each group's eigenvectors are combined into a column of ``V``. ``"mean"``: their
        plain average (the authors). ``"amplitude"``: each eigenvector scaled by its amplitude
        ``||u_i^T F||`` before averaging, so that patterns carrying little of the features
        (the many within-class oscillations a kNN graph's low end holds) weigh little in the
        embedding. ``"auto"``: ``"mean"`` with the energy rule, ``"amplitude"`` with an int
        ``n_patterns`` (the sparse path; measured in ``benchmarks/grouper.py``).
    preconditioner : {None, "amg"}, default=None
        LOBPCG preconditioner (pyamg smoothed aggregation).
    index : {"auto", "exact", "flat", "ivf", "hnsw"}, default="auto"
        kNN search backend (:func:`logosp.grouping.knn_graph.build_knn_index`).
    reduce_dim : int, None or "auto", default="auto"
        PCA dimension of the approximate kNN search (candidates re-ranked in full dimension).
    dtype : {"float64", "float32"}, default="float64"
        Precision of the affinity and eigensolver. With gamma = 1/384 every nontrivial
        eigenvalue of the dense Laplacian lies within ~2e-5 of 1, which float32 resolves to a
        few digits only: a :class:`~logosp.exceptions.ConvergenceWarning` says so when the
        mean eigenvalue spacing falls below 10x the dtype's resolution. The authors used float32.
    matvec_dtype : {"auto", "float64", "float32"}, default="auto"
        Precision of the partial eigensolver's sparse products and Krylov basis (kNN path;
        ARPACK, the Chebyshev filter and block Lanczos). ``"float32"`` halves their memory
        traffic; the patterns then get a float64 Rayleigh-Ritz step. ``"auto"``: with
        ``solver="chebyshev"`` a float32 Lanczos basis with the filter's products in
        ``dtype`` (float32 products left the dense bulk's patterns with residuals ~1e-2 at a
        million rows; benchmarks/README.md); otherwise float32 when ``tol >= 1e-5`` (looser
        than what float32 resolves; agreement with float64 ARPACK is measured by
        ``benchmarks/grouper.py --case accuracy``), else ``dtype``.
    max_graph_size : int or None, default=None
        Build the graph on a random subsample of this many rows when S is larger (the authors'
        code: 30,000); every row is still labelled.
    n_init : int, default=10
        K-means restarts (the authors' scikit-learn 1.3 default).
    kmeans_backend : {"auto", "sklearn", "faiss"}, default="auto"
        ``"auto"``: scikit-learn, fitted on a random 100,000 rows when there are more and
        every row then assigned to its nearest centroid (see :func:`logosp.grouping.kmeans`).
    tol : float, default=1e-6
        Partial eigensolver tolerance.
    max_iter : int or None, default=None
        Partial eigensolver iteration cap.
    keep_eigenvectors : bool, default=True
        Keep the selected patterns in ``eigenvectors_`` (S_graph x n_patterns_).
    knn_search : callable or None, default=None
        Replaces :func:`logosp.grouping.knn_graph.knn_search` (same signature and result),
        e.g. :func:`logosp.distributed.knn.sharded_knn_search` to shard it over Ray.
    random_state : int, Generator or None, default=0
        Seeds the subsample, eigensolver start and both K-means (an int is handed to
        K-means as is: 0 reproduces the authors' ``KMeans(random_state=0)``).
    n_jobs : int or None, default=None
        Threads of the BLAS and OpenMP pools (numpy/scipy, torch, faiss) during ``fit``, set
        with threadpoolctl and restored afterwards (default: leave them as they are).
    verbose : bool, default=False
        Log each stage's seconds at INFO (DEBUG otherwise) on the ``logosp.grouping.gft``
        logger, shown where the program's logging shows INFO (the command line's default,
        :func:`logosp.utils.log.configure_logging`), and show kNN progress on a terminal.

    Attributes
    ----------
    labels_ : ndarray of shape (n_samples,), int64
        Class of every row (cosine argmax to ``cluster_centers_``).
    cluster_centers_ : ndarray of shape (n_classes, n_features), float32
        Unit class centroids.
    eigenvalues_ : ndarray of shape (n_patterns_,), float64
        Laplacian eigenvalue (frequency) of each selected pattern, in pattern order.
    eigenvectors_ : ndarray of shape (n_graph_samples_, n_patterns_) or None
        The selected patterns (``None`` unless ``keep_eigenvectors``).
    pattern_groups_ : ndarray of shape (n_patterns_,), int64
        Group of each selected pattern.
    n_patterns_ : int
        Patterns selected.
    captured_energy_ : float
        Share of the nontrivial energy ``||U^T F||^2`` held by the selected patterns.
    graph_indices_ : ndarray of shape (n_graph_samples_,), int64
        Rows of ``X`` that formed the graph (all rows unless subsampled).
    graph_labels_ : ndarray of shape (n_graph_samples_,), int64
        K-means classes of the graph rows (before the cosine relabelling).
    n_graph_components_ : int
        Connected components of the graph (each one's constant pattern removed).
    solver_ : str
        Eigensolver used after any fallback.
    n_iter_ : int
        Eigensolver iterations: 1 for the direct ``eigh``, operator applications (Lanczos
        steps) for ARPACK, sparse products for the Chebyshev filter, block iterations for
        LOBPCG, restart cycles for block Lanczos.
    solver_info_ : dict or None
        ``solver="chebyshev"``: the filter, ``{"cutoff", "degree", "attempts",
        "lanczos_steps"}`` (cutoff: the eigenvalue of ``I - L`` below which frequencies were
        damped); None for the other solvers.
    timings_ : dict of str to float
        Seconds per stage.
    n_features_in_ : int

    Warns
    -----
    ConvergenceWarning
        Graph in more components than ``n_classes`` or than half of ``n_patterns``
        (:func:`describe_components`; fewer are an INFO log line, as is a small problem sent
        to the dense ``eigh``); eigensolver short of tolerance; dtype too coarse for the
        spectrum; empty classes.

    See Also
    --------
    GROUPER_PRESETS : named parameter sets ("paper", "authors_code", "sparse").

    Notes
    -----
    The dense path costs O(S^3) time and 8 S^2 bytes per S x S float64 matrix (about 7 GB at
    30,000). Eigenvector signs are made canonical (largest-magnitude entry positive) on every
    path: the grouping depends on them.

    Examples
    --------
    >>> from logosp.grouping import GFTGrouper, make_unit_mixture
    >>> X, y = make_unit_mixture(300, 32, 3, noise=0.05)
    >>> g = GFTGrouper(n_classes=3, n_groups=5, gamma=1.0).fit(X)
    >>> g.labels_.shape, g.cluster_centers_.shape
    ((300,), (3, 32))
    >>> from sklearn.metrics import adjusted_rand_score
    >>> bool(adjusted_rand_score(y, g.labels_) > 0.99)
    True
    """

    _parameter_constraints: dict = {
        "n_classes": [Interval(numbers.Integral, 1, None, closed="left")],
        "n_groups": [Interval(numbers.Integral, 1, None, closed="left")],
        "affinity": [Options({"dense", "knn"})],
        "n_neighbors": [Interval(numbers.Integral, 1, None, closed="left")],
        "gamma": [Interval(numbers.Real, 0, None, closed="neither"), Options({"auto"})],
        "solver": [Options({"auto", "eigh", "arpack", "chebyshev", "lobpcg", "block_lanczos"})],
        "n_patterns": [Interval(numbers.Integral, 1, None, closed="left"),
                       Options({"auto", "energy"})],
        "energy": [Interval(numbers.Real, 0, 1, closed="right")],
        "pattern_weighting": [Options({"auto", "mean", "amplitude"})],
        "preconditioner": [None, Options({"amg"})],
        "index": [Options({"auto", "exact", "flat", "ivf", "hnsw"})],
        "reduce_dim": [None, Interval(numbers.Integral, 1, None, closed="left"),
                       Options({"auto"})],
        "dtype": [Options({"float64", "float32"})],
        "matvec_dtype": [Options({"auto", "float64", "float32"})],
        "max_graph_size": [None, Interval(numbers.Integral, 2, None, closed="left")],
        "n_init": [Interval(numbers.Integral, 1, None, closed="left")],
        "kmeans_backend": [Options({"auto", "sklearn", "faiss"})],
        "tol": [Interval(numbers.Real, 0, None, closed="left")],
        "max_iter": [None, Interval(numbers.Integral, 1, None, closed="left")],
        "keep_eigenvectors": ["boolean"],
        "knn_search": [None, callable],
        "random_state": [None, Interval(numbers.Integral, 0, 2**32 - 1, closed="both"),
                         np.random.Generator],
        "n_jobs": [None, Interval(numbers.Integral, 1, None, closed="left")],
        "verbose": ["verbose"],
    }

    def __init__(self, n_classes=20, n_groups=50, *, affinity="dense", n_neighbors=10,
                 gamma=1 / 384, solver="auto", n_patterns="auto", energy=0.99,
                 pattern_weighting="auto", preconditioner=None, index="auto", reduce_dim="auto",
                 dtype="float64", matvec_dtype="auto", max_graph_size=None, n_init=10, kmeans_backend="auto", tol=1e-6,
                 max_iter=None, keep_eigenvectors=True, knn_search=None, random_state=0,
                 n_jobs=None, verbose=False):
        self.n_classes = n_classes
        self.n_groups = n_groups
        self.affinity = affinity
        self.n_neighbors = n_neighbors
        self.gamma = gamma
        self.solver = solver
        self.n_patterns = n_patterns
        self.energy = energy
        self.pattern_weighting = pattern_weighting
        self.preconditioner = preconditioner
        self.index = index
        self.reduce_dim = reduce_dim
        self.dtype = dtype
        self.matvec_dtype = matvec_dtype
        self.max_graph_size = max_graph_size
        self.n_init = n_init
        self.kmeans_backend = kmeans_backend
        self.tol = tol
        self.max_iter = max_iter
        self.keep_eigenvectors = keep_eigenvectors
        self.knn_search = knn_search
        self.random_state = random_state
        self.n_jobs = n_jobs
        self.verbose = verbose

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_preset(cls, name: str, **overrides) -> GFTGrouper:
        """A grouper with the parameters of ``GROUPER_PRESETS[name]``, then ``overrides``.

        Examples
        --------
        >>> GFTGrouper.from_preset("authors_code", n_classes=12).get_params()["max_graph_size"]
        30000
        """
        if name not in GROUPER_PRESETS:
            raise ConfigError(
                f"preset: unknown grouper preset {name!r}; choose one of {sorted(GROUPER_PRESETS)}"
            )
        params = dict(GROUPER_PRESETS[name])
        params.update(overrides)
        try:
            return cls(**params)
        except TypeError as exc:
            raise ConfigError(f"preset {name!r}: {exc}") from exc

    def _validate(self):
        validate_parameters(self._parameter_constraints, self.get_params(deep=False),
                            type(self).__name__, GrouperParameterError)
        solver = self.solver
        if solver == "auto":
            solver = "eigh" if self.affinity == "dense" else "chebyshev"
        n_patterns = self.n_patterns
        if n_patterns == "auto" and solver == "eigh":
            n_patterns = "energy"  # with another solver, auto_n_patterns once S is known
        if n_patterns == "energy" and solver != "eigh":
            raise GrouperParameterError(
                f"n_patterns='energy' needs every eigenpair: use solver='eigh', or an int "
                f"n_patterns with solver={solver!r} (got solver={self.solver!r})")
        check_groups_fit_patterns(self.n_groups, n_patterns)
        if self.affinity == "knn" and self.preconditioner is not None and solver != "lobpcg":
            raise GrouperParameterError(
                f"preconditioner={self.preconditioner!r} is only used by solver='lobpcg' "
                f"(got solver={solver!r})")
        if self.affinity == "knn" and self.preconditioner == "amg":
            require_pyamg()  # an optional extra: say so before the kNN graph is built
        return solver, n_patterns

    # ------------------------------------------------------------------------------ fitting
    def fit(self, X, y=None, sample_weight=None, init_eigenvectors=None):
        """Group the rows of ``X``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features), dtype float16/32/64
            Superpoint features (normalised here). Also a torch tensor, a memory map, a dask
            array, an iterator of row blocks or a callable returning one.
        y : ignored
        sample_weight : array-like of shape (n_samples,), optional
            Superpoint sizes: weight the class centroids and the K-means of the spectral
            embedding. (The authors weight nothing.)
        init_eigenvectors : array-like of shape (n_samples, k), optional
            Warm start of the partial eigensolver (kNN path): approximate patterns of these
            rows, typically the previous round's ``eigenvectors_`` carried over to this
            round's superpoints with :func:`~logosp.grouping.transfer_eigenvectors` (rows
            with nothing to carry over may be zero). Only the graph rows
            (``graph_indices_``) are used. ``solver="block_lanczos"`` starts from the whole
            block, LOBPCG from its first columns, ARPACK from their sum; the dense ``eigh``
            ignores it. The result does not depend on it beyond the solver's tolerance.

        Returns
        -------
        self : GFTGrouper
        """
        self._fit(X, sample_weight, init_eigenvectors)
        return self

    def fit_predict(self, X, y=None, sample_weight=None, init_eigenvectors=None):
        """Fit and return ``labels_`` (the input is read once)."""
        return self._fit(X, sample_weight, init_eigenvectors)[0]

    def fit_transform(self, X, y=None, sample_weight=None, init_eigenvectors=None):
        """Fit and return the cosine similarities of ``X`` to the centroids (input read once)."""
        F = self._fit(X, sample_weight, init_eigenvectors)[1]
        return self._similarities(F)

    def _fit(self, X, sample_weight, init_eigenvectors=None):
        """The fit, as named steps; returns ``(labels, F)`` (F: the validated features)."""
        solver, n_patterns = self._validate()
        clock = _Clock(logging.INFO if self.verbose else logging.DEBUG)
        F, w = self._check_fit_input(X, sample_weight)
        gamma = 1.0 / F.shape[1] if self.gamma == "auto" else float(self.gamma)
        seeds = self._seeds()
        with self._thread_limit():
            clock.stage("validate")
            gidx, Fg, wg = self._graph_rows(F, w, seeds.subsample)
            if n_patterns == "auto":
                n_patterns = auto_n_patterns(self.n_groups, Fg.shape[0])
            if solver == "eigh":  # the S x S matrix, then eigh's S x S vectors and workspace
                n_graph, wdtype = Fg.shape[0], np.dtype(self.dtype)
                check_memory(3.0 * n_graph ** 2 * wdtype.itemsize,
                             what=f"the dense {n_graph} x {n_graph} {wdtype} graph and its eigh",
                             fix="set max_graph_size (logosp config: --set "
                                 "grouper.max_graph_size=30000) or use affinity='knn' (the "
                                 "sparse grouper: --grouper sparse)")
            init = self._check_init(init_eigenvectors, F.shape[0], gidx)
            clock.stage("subsample")
            spec = self._spectrum(Fg, gamma, solver, n_patterns, seeds.eigensolver, clock, init)
            sel, P, energies, captured = self._select_patterns(spec, Fg, n_patterns)
            U, lam = spec.eigenvectors, spec.eigenvalues[sel]
            if not (sel.size == U.shape[1] and np.array_equal(sel, np.arange(sel.size))):
                U = U[:, sel]
            # only U holds the patterns from here (a second copy was the fit's memory peak)
            spec = spec._replace(eigenvectors=None)
            clock.stage("patterns")
            groups = self._group_patterns(P, seeds.kmeans)
            clock.stage("kmeans_patterns")
            V = self._embedding(U, groups, energies[sel], n_patterns)
            classes = self._classify_embedding(V, wg, seeds.kmeans)
            del V
            clock.stage("kmeans_embedding")
            centers = self._centroids(Fg, classes, wg)
            labels = cosine_argmax(F, centers)
            clock.stage("label")

        self.labels_ = labels
        self.cluster_centers_ = centers
        self.eigenvalues_ = np.asarray(lam, dtype=np.float64)
        self.eigenvectors_ = U if self.keep_eigenvectors else None
        self.pattern_groups_ = groups
        self.n_patterns_ = int(sel.size)
        self.captured_energy_ = captured
        self.graph_indices_ = gidx
        self.graph_labels_ = classes
        self.n_graph_components_ = int(spec.n_components)
        self.solver_ = spec.solver
        self.n_iter_ = int(spec.n_iter)
        self.solver_info_ = spec.solver_info
        self.timings_ = clock.timings
        self.n_features_in_ = int(F.shape[1])
        return labels, F

    # -- steps of _fit ------------------------------------------------------------------------
    def _check_fit_input(self, X, sample_weight):
        """Features (unit rows, in the path's precision) and weights, validated once."""
        dtype = np.dtype(self.dtype) if self.affinity == "dense" else np.dtype(np.float32)
        F = check_features(X, name="X", dtype=dtype)
        if F.shape[0] < self.n_classes:
            raise InputError(
                f"X: has {F.shape[0]} samples, fewer than n_classes={self.n_classes}; give at "
                "least n_classes superpoints or lower n_classes")
        return F, check_sample_weight(sample_weight, F.shape[0])

    def _seeds(self) -> _Seeds:
        """One stream per random step; an int ``random_state`` goes to K-means as is."""
        if isinstance(self.random_state, numbers.Integral):
            base = int(self.random_state)
            return _Seeds(np.random.default_rng(derive_seed(base, "subsample")),
                          np.random.default_rng(derive_seed(base, "eigensolver")), base)
        rng = check_random_state(self.random_state)
        return _Seeds(rng, rng, int(rng.integers(2**31 - 1)))

    def _thread_limit(self):
        """BLAS and OpenMP pools (numpy/scipy, torch, faiss) capped at ``n_jobs`` for the fit,
        restored afterwards; ``None`` leaves them alone."""
        if self.n_jobs is None:
            return contextlib.nullcontext()
        from threadpoolctl import threadpool_limits

        return threadpool_limits(limits=int(self.n_jobs))

    def _graph_rows(self, F, w, rng):
        """Rows that form the graph: all, or a random ``max_graph_size`` of them."""
        gidx = subsample_rows(F.shape[0], self.max_graph_size, rng)
        if gidx.shape[0] < F.shape[0]:
            Fg, wg = F[gidx], (None if w is None else w[gidx])
        else:
            Fg, wg = F, w
        if Fg.shape[0] < self.n_classes:
            raise InputError(
                f"max_graph_size: {Fg.shape[0]} graph rows are fewer than "
                f"n_classes={self.n_classes}")
        return gidx, Fg, wg

    @staticmethod
    def _check_init(init, n_samples, gidx):
        """The warm-start block restricted to the graph rows (float64), or None."""
        init = checked_init(init, n_samples)
        if init is None:
            return None
        return init if gidx.size == n_samples else init[gidx]

    def _select_patterns(self, spec, Fg, n_patterns):
        """Selected pattern columns, their frequency features, energies and captured share.

        Returns ``(sel, P, energies, captured)``: ``P = U[:, sel]^T Fg`` (one row per selected
        pattern) and ``energies`` (per computed pattern) ``||u_i^T Fg||^2``.
        """
        P = _project(spec.eigenvectors, Fg)  # authors: eigvectors.T @ feats
        e = np.einsum("ij,ij->i", P, P, dtype=np.float64)
        if n_patterns == "energy":
            sel, captured = select_patterns(e, n_groups=self.n_groups, n_rows=Fg.shape[0],
                                            n_components=spec.n_components, energy=self.energy)
        else:
            # Nontrivial energy = ||F||^2 - energy of the constant patterns (Parseval).
            total = float(np.einsum("ij,ij->", Fg, Fg, dtype=np.float64)) - spec.trivial_energy
            sel, captured = select_patterns(e, n_groups=self.n_groups, n_rows=Fg.shape[0],
                                            n_components=spec.n_components, total=total)
        return sel, P[sel], e, captured

    def _group_patterns(self, P, seed):
        """K-means of the pattern rows into ``n_groups`` groups (numbered 0..n_groups-1)."""
        return group_patterns(P, self.n_groups, n_init=self.n_init, random_state=seed,
                              backend=self.kmeans_backend)

    def _embedding(self, U, groups, energies, n_patterns):
        """``V`` (n_graph x n_groups, float32): each group's eigenvectors averaged (authors:
        scatter_mean over columns), amplitude-weighted when ``pattern_weighting`` says so."""
        return group_embedding(U, groups, energies, self.n_groups,
                               resolve_weighting(self.pattern_weighting, n_patterns))

    def _classify_embedding(self, V, wg, seed):
        """K-means of the rows of ``V`` into ``n_classes`` classes (weighted by ``wg``)."""
        return contiguous(kmeans(V, self.n_classes, n_init=self.n_init,
                                  backend=self.kmeans_backend, sample_weight=wg,
                                  random_state=seed)[0])

    # -- the spectrum ---------------------------------------------------------------------
    def _spectrum(self, Fg, gamma, solver, n_patterns, rng, clock, init=None) -> _Spectrum:
        """Nontrivial patterns (ascending frequency) of the graph on ``Fg``."""
        A = self._affinity(Fg, gamma, rng, clock)
        clock.stage("affinity")
        n_comp, comp = self._components(A, n_patterns)
        sqrt_d = np.sqrt(np.maximum(_degrees(A), 0.0))
        n_solve = self._n_solve(n_patterns, Fg.shape[0], n_comp)
        U, lam, used, n_iter, info = self._solve(A, n_solve, solver, n_comp, comp, sqrt_d, rng,
                                                 clock, init)
        if n_comp > 1:
            C = _between_component_patterns(trivial_eigenvectors(sqrt_d, comp), sqrt_d)
            if n_solve is not None and n_solve < 0:
                C = C[:, :n_patterns]
            U = np.concatenate([C.astype(U.dtype), U], axis=1)
            lam = np.concatenate([np.zeros(C.shape[1]), lam])
        trivial_energy = _trivial_energy(Fg, sqrt_d)
        clock.stage("eigensolver")
        return _Spectrum(U, lam, n_comp, used, trivial_energy, n_iter, info)

    def _affinity(self, Fg, gamma, rng, clock):
        """Dense S x S affinity, or the symmetrised kNN graph (CSR)."""
        if self.affinity == "dense":
            return dense_affinity(Fg, gamma, dtype=np.dtype(self.dtype))
        n_graph = Fg.shape[0]
        if self.n_neighbors >= n_graph:
            raise InputError(
                f"n_neighbors={self.n_neighbors} must be smaller than the number of graph "
                f"rows ({n_graph})")
        search = self.knn_search if self.knn_search is not None else knn_search
        ind, dist = search(Fg, self.n_neighbors, index=self.index, reduce_dim=self.reduce_dim,
                           random_state=derive_seed(int(rng.integers(2**31 - 1)), "knn"),
                           n_jobs=self.n_jobs, verbose=bool(self.verbose))
        clock.stage("knn")
        return knn_graph(ind, dist, gamma=gamma, dtype=np.dtype(self.dtype))

    def _components(self, A, n_patterns):
        """``(n_components, labels)``; a disconnected graph reported as
        :func:`describe_components` says (a warning only when the components crowd out the
        classes or patterns asked for, else an INFO line)."""
        if self.affinity == "dense" and _all_off_diagonal_positive(A):
            return 1, np.zeros(A.shape[0], dtype=np.int64)  # every edge present
        n_comp, comp = graph_components(A)
        report_components(n_comp, self.n_classes, n_patterns, logger=log, owner="GFTGrouper",
                          stacklevel=_USER_LEVEL + 2)
        return n_comp, comp

    @staticmethod
    def _n_solve(n_patterns, n_graph, n_comp):
        """Nontrivial pairs the solver must find beyond the between-component patterns
        (``None``: all of them, for the energy rule)."""
        if not isinstance(n_patterns, numbers.Integral):
            return None
        check_n_patterns(n_patterns, n_graph)
        return n_patterns - (n_comp - 1)

    def _solve(self, A, n_solve, solver, n_comp, comp, sqrt_d, rng, clock, init=None):
        """``(U, eigenvalues, solver used, iterations, filter info or None)`` of the
        nontrivial pairs."""
        wdtype = np.dtype(self.dtype)
        if solver == "eigh":
            if self.affinity == "dense":
                L = _dense_laplacian_inplace(A, sqrt_d)  # A's memory becomes L's
            else:
                L = normalized_laplacian(A.toarray(), dtype=wdtype)
            del A
            clock.stage("laplacian")
            w, U = dense_eigh(L, dtype=wdtype)
            del L
            self._precision_guard(w[n_comp:], wdtype)
            # The null space (eigenvalue 0, one vector per component) comes first; the
            # authors drop column 0 of their connected dense graph.
            U, lam = U[:, n_comp:], w[n_comp:].astype(np.float64)
            if n_solve is not None:
                U, lam = U[:, :max(n_solve, 0)], lam[:max(n_solve, 0)]
            return U, lam, "eigh", 1, None
        if n_solve is not None and n_solve <= 0:
            return np.zeros((A.shape[0], 0), dtype=wdtype), np.zeros(0), solver, 1, None
        mdtype = self.matvec_dtype
        if mdtype == "auto":
            # the filter: its own default (float32 basis, products in dtype)
            mdtype = (None if solver == "chebyshev"
                      else "float32" if self.tol >= 1e-5 else self.dtype)
        res = laplacian_eigenpairs(A, n_solve, solver=solver, tol=self.tol,
                                   max_iter=self.max_iter, preconditioner=self.preconditioner,
                                   random_state=rng, dtype=wdtype, components=(n_comp, comp),
                                   init=init,
                                   matvec_dtype=None if mdtype is None else np.dtype(mdtype))
        return res.eigenvectors, res.eigenvalues, res.solver, res.n_iter, res.filter

    @staticmethod
    def _precision_guard(w: np.ndarray, dtype: np.dtype) -> None:
        if w.size < 2:
            return
        spacing = float(w[-1] - w[0]) / (w.size - 1)
        resolution = float(np.finfo(dtype).eps) * max(1.0, float(np.abs(w).max()))
        if spacing < 10 * resolution:
            warnings.warn(
                f"dtype={dtype.name}: the nontrivial eigenvalues span only "
                f"{float(w[-1] - w[0]):.2e} (mean spacing {spacing:.1e}, resolution "
                f"{resolution:.1e}), so eigenvectors are poorly determined; use dtype='float64'",
                ConvergenceWarning, stacklevel=_USER_LEVEL + 3)

    def _centroids(self, Fg, classes, wg):
        sums, mass = class_sums(Fg, classes, wg, self.n_classes)
        return unit_centroids(sums, mass, stacklevel=_USER_LEVEL + 1)

    def _similarities(self, F) -> np.ndarray:
        return (F @ self.cluster_centers_.astype(F.dtype).T).astype(np.float32)

    # ---------------------------------------------------------------------------- inference
    def _check_X(self, X):
        check_is_fitted(self)
        # Same precision as fit read the features in, so predict(X_fit) == labels_.
        dtype = np.dtype(self.dtype) if self.affinity == "dense" else np.dtype(np.float32)
        return check_features(X, name="X", dtype=dtype, n_features=self.n_features_in_,
                              owner=type(self).__name__)

    def predict(self, X):
        """Class of each row: cosine argmax to ``cluster_centers_``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        labels : ndarray of shape (n_samples,), int64
        """
        return cosine_argmax(self._check_X(X), self.cluster_centers_)

    def transform(self, X):
        """Cosine similarity of each row to each class centroid.

        Returns
        -------
        similarities : ndarray of shape (n_samples, n_classes), float32
        """
        return self._similarities(self._check_X(X))

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        tags.non_deterministic = False
        return tags
