"""Dataset-level grouping of superpoints into classes, and point labels from it.

The glue between per-scene outputs in the store (point features, superpoint ids) and a
grouper that sees every superpoint of the split at once (method step 5): pool point
features per superpoint, group the superpoint features (GFT dense / sparse, or plain
K-means as GrowSP-style baseline), then label every point from its superpoint, and every
point without a superpoint by cosine argmax to the class centroids.

The pseudo-label step hands the pooled features to a *superpoint grouping*, scene by scene, as
they are computed: an object with ``add(features)`` per scene and ``group()`` once, returning
``(labels, centroids, info)`` for the rows in the order they were added.
:class:`SuperpointGrouping` is the in-process one (it stacks the blocks and calls
:func:`group_superpoints`); :class:`logosp.distributed.DistributedSuperpointGrouping` puts
each block in Ray's object store instead and groups them on Ray workers
(``--grouper distributed``), so the training layer passes blocks on without knowing where
they go.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import scipy.sparse as sp

from logosp.exceptions import ConfigError, InputError
from logosp.grouping.gft import GFTGrouper
from logosp.utils.memory import check_memory

__all__ = [
    "SuperpointTable",
    "pool_superpoint_features",
    "build_superpoint_table",
    "kmeans_centroids",
    "assign_points",
    "normalize_rows",
    "GROUPING_METHODS",
    "make_grouper",
    "group_superpoints",
    "SuperpointGrouping",
    "check_superpoint_block",
    "stack_superpoint_features",
]


def normalize_rows(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Rows scaled to unit L2 norm (zero rows stay zero), float32."""
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(n, eps)


def pool_superpoint_features(ids: np.ndarray, features: np.ndarray,
                             mask: Optional[np.ndarray] = None):
    """Mean feature of each superpoint over its points that have a feature, L2-normalised.

    Parameters
    ----------
    ids : ndarray of shape (N,), int64
        Superpoint id per point, ``-1`` for dropped points; ids in ``[0, M)``.
    features : ndarray of shape (N, D)
    mask : ndarray of shape (N,), bool, optional
        Points whose feature is valid (e.g. seen by at least one frame). Default all.

    Returns
    -------
    pooled : ndarray of shape (M, D), float32
        Unit rows; all-zero for a superpoint with no valid point.
    counts : ndarray of shape (M,), int64
        Valid points per superpoint (0 marks a superpoint without a feature).
    sizes : ndarray of shape (M,), int64
        All points per superpoint.
    """
    ids = np.asarray(ids, dtype=np.int64)
    features = np.asarray(features, dtype=np.float32)
    if features.ndim != 2 or features.shape[0] != ids.shape[0]:
        raise InputError(f"pool_superpoint_features: features must be (N, D) with N = "
                         f"{ids.shape[0]}, got {features.shape}")
    m = int(ids.max(initial=-1)) + 1
    valid = ids >= 0
    sizes = np.bincount(ids[valid], minlength=m)
    use = valid if mask is None else valid & np.asarray(mask, dtype=bool)
    counts = np.bincount(ids[use], minlength=m)
    rows = ids[use]
    # A 0/1 matrix product sums each superpoint's points in point order, as np.add.at does
    # (the same float64 sums, bit for bit), at a tenth of its time (benchmarks/README.md).
    member = sp.csr_matrix((np.ones(rows.shape[0]), (rows, np.arange(rows.shape[0]))),
                           shape=(m, rows.shape[0]))
    sums = np.asarray(member @ features[use].astype(np.float64))
    return normalize_rows(sums), counts.astype(np.int64), sizes.astype(np.int64)


@dataclass
class SuperpointTable:
    """Every superpoint of a split, in scene order.

    Attributes
    ----------
    features : ndarray of shape (S, D), float32
        Unit pooled features of the superpoints that have one.
    scene : ndarray of shape (S,), int64
        Index into ``names`` of each superpoint's scene.
    local_id : ndarray of shape (S,), int64
        The superpoint's id within its scene.
    sizes : ndarray of shape (S,), int64
        Points per superpoint (``sample_weight`` for weighted groupers).
    names : list of str
    """

    features: np.ndarray
    scene: np.ndarray
    local_id: np.ndarray
    sizes: np.ndarray
    names: list

    def __len__(self) -> int:
        return int(self.features.shape[0])

    def rows_of(self, scene_index: int) -> np.ndarray:
        """Table rows belonging to scene ``scene_index``."""
        return np.flatnonzero(self.scene == scene_index)


def build_superpoint_table(per_scene: Sequence[tuple], names: Sequence[str]) -> SuperpointTable:
    """Stack pooled superpoints of several scenes, skipping superpoints without a feature.

    Parameters
    ----------
    per_scene : sequence of (pooled (M, D), counts (M,), sizes (M,))
        Output of :func:`pool_superpoint_features` per scene.
    names : sequence of str
        Scene names, same order.
    """
    feats, scene, local, sizes = [], [], [], []
    for i, (pooled, counts, sz) in enumerate(per_scene):
        keep = np.flatnonzero(counts > 0)
        feats.append(pooled[keep])
        scene.append(np.full(keep.size, i, np.int64))
        local.append(keep.astype(np.int64))
        sizes.append(sz[keep])
    if not feats or sum(f.shape[0] for f in feats) == 0:
        raise InputError("no superpoint has a feature: check that the features stage ran and "
                         "that frames see the points")
    return SuperpointTable(stack_superpoint_features(feats), np.concatenate(scene),
                           np.concatenate(local), np.concatenate(sizes), list(names))


def stack_superpoint_features(blocks: Sequence[np.ndarray]) -> np.ndarray:
    """The (S, D) table of per-scene superpoint feature blocks, checked against available
    memory before it is allocated.

    Parameters
    ----------
    blocks : sequence of ndarray of shape (m_i, D)
        At least one row in all.

    Returns
    -------
    features : ndarray of shape (sum m_i, D)

    Raises
    ------
    InputError
        No block has a row.
    MemoryLimitError
        The table does not fit (the message names the settings to change).
    """
    if not blocks or sum(f.shape[0] for f in blocks) == 0:
        raise InputError("no superpoint has a feature: check that the features stage ran and "
                         "that frames see the points")
    n_rows, width = sum(f.shape[0] for f in blocks), blocks[0].shape[1]
    check_memory(n_rows * width * blocks[0].dtype.itemsize,
                 what=f"the {n_rows} x {width} {blocks[0].dtype} superpoint feature table",
                 fix="use fewer superpoints per scene (growing.m_first, superpoints.n_superpoints) "
                     "or group on Ray workers (--grouper distributed, "
                     "logosp.distributed.DistributedGFTGrouper)")
    return np.concatenate(blocks)


def kmeans_centroids(features: np.ndarray, n_clusters: int, random_state: int = 0,
                     n_init: int = 10, sample_weight=None):
    """GrowSP-style baseline: K-means of unit superpoint features; returns (labels (S,),
    unit centroids (C, D))."""
    from sklearn.cluster import KMeans

    if features.shape[0] < n_clusters:
        raise InputError(f"kmeans: {features.shape[0]} superpoints for {n_clusters} classes; "
                         "need at least as many superpoints as classes")
    km = KMeans(n_clusters=n_clusters, n_init=n_init, random_state=random_state)
    labels = km.fit_predict(features, sample_weight=sample_weight)
    return labels.astype(np.int64), normalize_rows(km.cluster_centers_)


def assign_points(ids: np.ndarray, sp_labels: np.ndarray, point_features: np.ndarray,
                  mask: np.ndarray, centroids: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Class of every point of one scene.

    A point takes its superpoint's class (points inherit their superpoint's label, as the
    method does); a point whose superpoint has no class (dropped, or no viewed point) but
    which has a feature takes the cosine argmax to ``centroids``; a point with neither takes
    the class of its nearest labelled point in space.

    Parameters
    ----------
    ids : ndarray of shape (N,), int64
        Superpoint ids, ``-1`` dropped.
    sp_labels : ndarray of shape (M,), int64
        Class per superpoint id, ``-1`` where the superpoint has none.
    point_features : ndarray of shape (N, D)
    mask : ndarray of shape (N,), bool
        Points with a valid feature.
    centroids : ndarray of shape (C, D), unit rows
    xyz : ndarray of shape (N, 3)

    Returns
    -------
    labels : ndarray of shape (N,), int64, every entry in ``[0, C)``
    """
    from scipy.spatial import cKDTree

    n = ids.shape[0]
    out = np.full(n, -1, np.int64)
    has_sp = ids >= 0
    out[has_sp] = sp_labels[ids[has_sp]]
    todo = (out < 0) & mask
    if todo.any():
        sims = normalize_rows(point_features[todo]) @ centroids.T
        out[todo] = sims.argmax(axis=1)
    rest = out < 0
    if rest.any():
        known = np.flatnonzero(~rest)
        if known.size == 0:
            raise InputError("assign_points: no point of the scene has a class or a feature")
        _, nn = cKDTree(xyz[known]).query(xyz[rest], k=1)
        out[rest] = out[known[nn]]
    return out


#: Grouping methods of the pipeline: the GFT grouper's two paths and the K-means baseline.
GROUPING_METHODS = ("sparse", "dense", "kmeans")


def make_grouper(method: str, g, n_samples: Optional[int] = None):
    """A :class:`~logosp.grouping.GFTGrouper` for ``method`` ("sparse" or "dense") with the
    values of a grouper config ``g`` (:class:`~logosp.config.GrouperConfig`: its fields are
    the estimator's parameter names).

    ``dense`` is the authors' exact path (``eigh``, the energy rule unless ``g.n_patterns``);
    ``sparse`` a kNN graph with ``g.solver``, keeping ``g.n_patterns`` patterns or, when it
    is None, the estimator's own rule (:func:`~logosp.grouping.auto_n_patterns`).
    ``n_samples`` is accepted for backward compatibility and not needed.
    """
    common = dict(n_classes=g.n_classes, n_groups=g.n_groups, gamma=g.gamma, dtype=g.dtype,
                  n_init=g.n_init, max_graph_size=g.max_graph_size,
                  random_state=g.random_state)
    if method == "dense":
        return GFTGrouper(affinity="dense", solver="eigh", n_patterns=g.n_patterns or "energy",
                          energy=g.energy, **common)
    if method == "sparse":
        return GFTGrouper(affinity="knn", n_neighbors=g.n_neighbors, solver=g.solver,
                          n_patterns=g.n_patterns or "auto", **common)
    raise InputError(f"grouper: expected one of {GROUPING_METHODS}, got {method!r}")


def group_superpoints(method: str, features: np.ndarray, g, sample_weight=None):
    """Group unit superpoint features into ``g.n_classes`` classes.

    Parameters
    ----------
    method : {"sparse", "dense", "kmeans"}
    features : ndarray of shape (S, D), float32, unit rows
    g : GrouperConfig
    sample_weight : ndarray of shape (S,), optional
        Superpoint sizes (used by the K-means baseline only; the GFT paths follow the
        authors and weigh superpoints equally).

    Returns
    -------
    labels : ndarray of shape (S,), int64
    centroids : ndarray of shape (n_classes, D), float32, unit rows
    info : dict
        ``method`` and, for the GFT paths, ``n_patterns``, ``captured_energy``, ``timings``.
    """
    return _fit_grouping(method, features, g, sample_weight)[:3]


def _fit_grouping(method, features, g, sample_weight=None, init_eigenvectors=None):
    """:func:`group_superpoints`, plus the fitted estimator (None for K-means)."""
    if method == "kmeans":
        labels, cent = kmeans_centroids(features, g.n_classes, random_state=g.random_state,
                                        n_init=g.n_init, sample_weight=sample_weight)
        return labels, cent, {"method": "kmeans"}, None
    est = make_grouper(method, g)
    labels = np.asarray(est.fit_predict(features, init_eigenvectors=init_eigenvectors),
                        np.int64)
    info = {"method": method, "n_patterns": int(est.n_patterns_),
            "captured_energy": float(est.captured_energy_),
            "timings": {k: round(float(v), 3) for k, v in est.timings_.items()},
            "solver": est.solver_, "n_iter": int(est.n_iter_)}
    if est.solver_info_ is not None:
        info["solver_info"] = {k: (round(v, 6) if isinstance(v, float) else v)
                               for k, v in est.solver_info_.items()}
    if init_eigenvectors is not None:
        info["warm_start"] = True
    return labels, np.asarray(est.cluster_centers_, np.float32), info, est


def check_superpoint_block(features) -> np.ndarray:
    """One scene's superpoint features as a float32 (m, D) array, as a superpoint grouping's
    ``add`` takes them; InputError when not 2-D."""
    features = np.asarray(features, dtype=np.float32)
    if features.ndim != 2:
        raise InputError(f"features: expected a 2-D (m, D) block, got shape "
                         f"{features.shape}")
    return features


class SuperpointGrouping:
    """The in-process superpoint grouping: per-scene blocks in, classes of every row out.

    The pseudo-label step calls :meth:`add` once per scene with its pooled superpoint
    features as they are computed, then :meth:`group` once. This implementation keeps the
    blocks, stacks them (:func:`stack_superpoint_features`, memory checked) and groups the
    table with :func:`group_superpoints`. Another grouping (for example
    :class:`logosp.distributed.DistributedSuperpointGrouping`, which sends each block to Ray
    workers) is handed to training as ``TrainSpec(grouping=...)``: a callable
    ``grouping(method, g)`` returning an object with these two methods, which raises
    :class:`~logosp.exceptions.ConfigError` on settings it cannot run and does no work
    before :meth:`add` (training constructs one to check a spec before any work).

    Parameters
    ----------
    method : {"sparse", "dense", "kmeans"}
        As :func:`group_superpoints`.
    g : GrouperConfig
        The grouper settings (:class:`~logosp.config.GrouperConfig`).

    Attributes
    ----------
    n_rows : int
        Rows added so far.
    eigenvectors : ndarray of shape (n_rows, k), float32, or None
        After :meth:`group` on the sparse path: its patterns (the next round's warm start).

    Examples
    --------
    >>> from logosp.config import GrouperConfig
    >>> from logosp.grouping import make_unit_mixture
    >>> X, _ = make_unit_mixture(300, 16, 3, noise=0.2, random_state=0)
    >>> grouping = SuperpointGrouping("kmeans", GrouperConfig(n_classes=3, n_init=2))
    >>> for block in np.array_split(X, 4):  # one block per scene
    ...     grouping.add(block)
    >>> labels, centroids, info = grouping.group()
    >>> labels.shape, centroids.shape, info["method"]
    ((300,), (3, 16), 'kmeans')
    """

    def __init__(self, method: str, g):
        if method not in GROUPING_METHODS:
            raise ConfigError(
                f"grouper: expected one of {GROUPING_METHODS} for the in-process grouping, got "
                f"{method!r}; another method needs its own grouping (TrainSpec.grouping; "
                "logosp.pipeline.train.fit supplies the one of 'distributed')")
        self.method = method
        self.g = g
        self.n_rows = 0
        self.eigenvectors = None
        self._blocks: list = []

    def add(self, features: np.ndarray) -> None:
        """Append one scene's superpoint features.

        Parameters
        ----------
        features : ndarray of shape (m, D), float32, unit rows
            May have no rows (a scene whose superpoints have no feature).
        """
        features = check_superpoint_block(features)
        self._blocks.append(features)
        self.n_rows += int(features.shape[0])

    @property
    def supports_warm_start(self) -> bool:
        """Whether :meth:`group` takes ``init_eigenvectors`` and sets :attr:`eigenvectors`
        (the sparse path)."""
        return self.method == "sparse"

    def group(self, init_eigenvectors=None):
        """Group every row added, in order.

        Parameters
        ----------
        init_eigenvectors : ndarray of shape (n_rows, k), optional
            Warm start of the sparse path's eigensolver (``GFTGrouper.fit``'s argument):
            the previous round's patterns carried over to these rows.

        Returns
        -------
        labels : ndarray of shape (n_rows,), int64
        centroids : ndarray of shape (n_classes, D), float32, unit rows
        info : dict
            As :func:`group_superpoints`, with the eigensolver's ``solver``, ``n_iter`` and
            ``solver_info`` on the GFT paths.

        After a sparse fit, :attr:`eigenvectors` holds its patterns on all ``n_rows`` rows
        (float32; zero on rows outside a subsampled graph), for the next round's warm start.
        """
        if init_eigenvectors is not None and not self.supports_warm_start:
            raise ConfigError(f"grouper {self.method!r}: init_eigenvectors is only used by the "
                              "sparse path")
        features = stack_superpoint_features(self._blocks)
        self._blocks = []
        labels, centroids, info, est = _fit_grouping(self.method, features, self.g,
                                                     init_eigenvectors=init_eigenvectors)
        self.eigenvectors = None
        if self.method == "sparse" and est.eigenvectors_ is not None:
            U = np.zeros((features.shape[0], est.eigenvectors_.shape[1]), np.float32)
            U[est.graph_indices_] = est.eigenvectors_
            self.eigenvectors = U
        return labels, centroids, info
