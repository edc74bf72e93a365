"""The GFT grouper's steps that do not depend on where the rows live.

Both estimators run these: :class:`~logosp.grouping.GFTGrouper` on all rows in this process,
and the row-block path (:func:`~logosp.grouping.block_gft.fit_blocks`, behind
:class:`~logosp.distributed.DistributedGFTGrouper`) on the driver's reductions or on each
block's own rows. A step that works row by row (the embedding, the class sums, the cosine
argmax) gives the same rows whichever block computes them, so the labels do not depend on
the number of blocks.

- parameters: :func:`auto_n_patterns`, :func:`check_groups_fit_patterns`,
  :func:`check_n_patterns`, :func:`resolve_weighting`;
- the graph's rows: :func:`subsample_rows` (``max_graph_size``);
- the spectrum: :func:`between_component_basis`, :func:`describe_components`,
  :func:`report_components`;
- pattern selection and the frequency embedding: :func:`select_patterns`,
  :func:`group_patterns`, :func:`group_embedding`;
- labelling: :func:`contiguous`, :func:`class_sums`, :func:`unit_centroids`,
  :func:`cosine_argmax`.
"""

from __future__ import annotations

import numbers
import warnings

import numpy as np
import scipy.sparse as sp

from logosp.exceptions import ConfigError, ConvergenceWarning, InputError
from logosp.grouping.kmeans import kmeans

__all__ = ["GrouperParameterError", "auto_n_patterns", "between_component_basis",
           "check_init_finite", "check_init_shape", "checked_init",
           "check_groups_fit_patterns", "check_n_patterns", "class_sums", "contiguous",
           "cosine_argmax", "describe_components", "group_embedding", "group_patterns",
           "report_components", "resolve_weighting", "select_patterns", "subsample_rows",
           "unit_centroids"]

#: Rows per block of the row-wise steps: a float64 copy of a block of a million-row float32
#: table stays a few tens of MB.
_ROWS = 65536


class GrouperParameterError(ConfigError, TypeError):
    """A :class:`~logosp.grouping.GFTGrouper` (or
    :class:`~logosp.distributed.DistributedGFTGrouper`) parameter is invalid.

    A ``ValueError`` (through :class:`~logosp.exceptions.ConfigError`) and a ``TypeError``, as
    scikit-learn's own ``InvalidParameterError``, so either ``except`` catches it.
    """


def auto_n_patterns(n_groups: int, n_samples: int) -> int:
    """Patterns the sparse path keeps for ``n_patterns="auto"``.

    ``max(100, 2 * n_groups)``, capped at half the graph rows so that a small graph keeps a
    well-posed partial eigenproblem, and never fewer than ``n_groups``.

    >>> auto_n_patterns(50, 100_000), auto_n_patterns(30, 76)
    (100, 38)
    """
    return int(max(n_groups, min(max(100, 2 * n_groups), n_samples // 2)))


def check_groups_fit_patterns(n_groups: int, n_patterns) -> None:
    """K-means cannot make more pattern groups than there are patterns: a
    :class:`GrouperParameterError` when an int ``n_patterns`` is below ``n_groups``
    (``"auto"`` and ``"energy"`` are resolved later and checked then)."""
    if isinstance(n_patterns, numbers.Integral) and n_groups > n_patterns:
        raise GrouperParameterError(
            f"n_groups={n_groups} is larger than n_patterns={n_patterns}: K-means "
            "cannot make more groups than there are patterns; lower n_groups or raise "
            "n_patterns")


def check_n_patterns(n_patterns: int, n_rows: int) -> None:
    """An :class:`~logosp.exceptions.InputError` when a graph of ``n_rows`` nodes has fewer
    than ``n_patterns`` nontrivial patterns."""
    if n_patterns > n_rows - 1:
        raise InputError(
            f"n_patterns={n_patterns} exceeds the {n_rows - 1} nontrivial patterns "
            f"of a {n_rows}-node graph; lower n_patterns")


def resolve_weighting(weighting: str, n_patterns) -> str:
    """``pattern_weighting="auto"``: ``"mean"`` (the authors) with the energy rule,
    ``"amplitude"`` with a number of patterns; other values as they are."""
    if weighting != "auto":
        return weighting
    return "mean" if n_patterns == "energy" else "amplitude"


def between_component_basis(norms: np.ndarray) -> np.ndarray:
    """The rotation of a disconnected graph's null space that leaves out its global constant
    pattern.

    Parameters
    ----------
    norms : ndarray of shape (n_components,), float64
        ``||d_c^{1/2}||`` per component: the global pattern ``d^{1/2}`` is ``Y a`` with
        ``a = norms / ||norms||`` (``Y``: one unit null vector per component). All zero (only
        isolated nodes): any orthonormal completion does, that of a constant ``a``.

    Returns
    -------
    Q : ndarray of shape (n_components, n_components - 1), float64
        Orthonormal, orthogonal to ``a``: ``Y Q`` are the between-component patterns
        (frequency 0, constant on each component), before their canonical signs.
    """
    a = np.asarray(norms, dtype=np.float64).copy()
    if np.linalg.norm(a) == 0:
        a = np.ones(a.size)
    a /= np.linalg.norm(a)
    _, Q = np.linalg.eigh(np.eye(a.size) - np.outer(a, a))  # eigenvalue 0 (a) first, then 1s
    return Q[:, 1:]


def describe_components(n_comp: int, n_classes: int, n_patterns=None) -> tuple[str, bool]:
    """The report on a graph of ``n_comp > 1`` components, and whether it is a warning.

    A graph of few superpoints often falls into a handful of components, and the fit
    handles them exactly (the global constant pattern is removed, the ``n_comp - 1``
    between-component patterns are kept as the lowest, frequency 0), so the report is an
    INFO log line. It is a :class:`~logosp.exceptions.ConvergenceWarning`, advising a larger
    ``n_neighbors``, only when the components crowd out what was asked for:

    - more components than ``n_classes``: some classes must then join components that no
      edge relates, which the graph cannot inform; or
    - more between-component patterns than half of an integer ``n_patterns``: the frequency
      features then say mostly which component a row lies in.

    Parameters
    ----------
    n_comp : int
        Connected components of the graph (> 1).
    n_classes : int
        Classes asked for.
    n_patterns : int, str or None, default=None
        Patterns kept; not an int (the energy rule, no fixed count): only the class rule.

    Returns
    -------
    message : str
    warn : bool

    Examples
    --------
    >>> describe_components(3, n_classes=12, n_patterns=100)[1]
    False
    >>> describe_components(30, n_classes=12, n_patterns=100)[1]
    True
    """
    message = (f"graph is not connected: {n_comp} components; the global constant pattern is "
               f"removed and the {n_comp - 1} between-component patterns (frequency 0) are "
               "kept as the lowest patterns")
    crowded = []
    if n_comp > n_classes:
        crowded.append(f"more components than n_classes={n_classes}")
    if isinstance(n_patterns, numbers.Integral) and 2 * (n_comp - 1) > n_patterns:
        crowded.append(f"more than half of n_patterns={n_patterns}")
    if not crowded:
        return message, False
    return (f"{message}: {' and '.join(crowded)} (raise n_neighbors for a connected kNN "
            "graph)"), True


def report_components(n_comp: int, n_classes: int, n_patterns, *, logger, owner: str,
                      stacklevel: int) -> None:
    """Report a graph of ``n_comp > 1`` components as :func:`describe_components` says: a
    :class:`~logosp.exceptions.ConvergenceWarning` (``stacklevel``: the caller's own, so it
    points at the user's call) or an INFO line of ``logger`` that names ``owner``."""
    if n_comp <= 1:
        return
    message, warn = describe_components(n_comp, n_classes, n_patterns)
    if warn:
        warnings.warn(message, ConvergenceWarning, stacklevel=stacklevel + 1)
    else:
        logger.info("%s: %s", owner, message)


def select_patterns(energies: np.ndarray, *, n_groups: int, n_rows: int, n_components: int,
                    total: float | None = None,
                    energy: float | None = None) -> tuple[np.ndarray, float]:
    """The patterns kept for grouping, and the share of the nontrivial energy they hold.

    Parameters
    ----------
    energies : ndarray of shape (n_found,), float64
        ``||u_i^T F||^2`` of every pattern found.
    n_groups : int
        Groups the patterns must fill: fewer patterns kept is an
        :class:`~logosp.exceptions.InputError`.
    n_rows, n_components : int
        The graph's nodes and connected components (named in that error).
    total : float, optional
        Nontrivial energy ``||F||_F^2 - ||g^T F||^2`` (Parseval; ``g`` the removed global
        constant pattern): the denominator of the share when every pattern is kept.
    energy : float, optional
        The authors' rule (every eigenpair found): patterns by descending energy until
        their sum exceeds ``energy`` of the total, all of them if that keeps no more than
        ``n_groups``. None: every pattern, in order.

    Returns
    -------
    sel : ndarray of shape (n_kept,), int64
        Kept patterns (indices into ``energies``).
    captured : float
        Their share of the nontrivial energy (1 when there is none).
    """
    e = np.asarray(energies, dtype=np.float64)
    if energy is not None:
        total = e.sum()
        order = np.argsort(-e, kind="stable")
        acc = np.cumsum(e[order])
        # the authors' loop: append, then stop once acc > ratio * total
        over = np.flatnonzero(acc > total * energy)
        i = int(over[0]) if over.size else len(order) - 1
        sel = np.arange(e.size) if i < n_groups else order[:i + 1]  # too few: all
        captured = float(e[sel].sum() / total) if total > 0 else 1.0
    else:
        sel = np.arange(e.size)
        captured = float(e.sum() / total) if total > 0 else 1.0
    if sel.size < n_groups:
        raise InputError(
            f"n_groups={n_groups} is larger than the {sel.size} patterns available "
            f"({n_rows} graph rows, {n_components} components); lower n_groups")
    return sel, captured


def contiguous(labels: np.ndarray) -> np.ndarray:
    """Cluster numbers renumbered 0..m-1 over the ones present, in order (as the authors'
    LabelEncoder), int64."""
    return np.unique(labels, return_inverse=True)[1].astype(np.int64)


def group_patterns(P: np.ndarray, n_groups: int, *, n_init: int, random_state,
                   backend: str = "auto") -> np.ndarray:
    """K-means of the pattern rows ``P`` (n_patterns x n_features, the frequency features
    ``U^T F``) into ``n_groups`` groups, numbered 0..n_groups-1; int64 (n_patterns,)."""
    return contiguous(kmeans(P.astype(np.float32), n_groups, n_init=n_init, backend=backend,
                             random_state=random_state)[0])


def group_embedding(U: np.ndarray, groups: np.ndarray, energies: np.ndarray, n_groups: int,
                    weighting: str) -> np.ndarray:
    """The group embedding ``V`` of the rows of ``U``: each group's patterns averaged
    (authors: scatter_mean over columns), each scaled by its amplitude ``sqrt(e_i)`` first
    for ``weighting="amplitude"``.

    Row by row: the rows of a block of ``U`` give the same rows of ``V`` as all of ``U``.

    Parameters
    ----------
    U : ndarray of shape (n_rows, n_patterns)
        The patterns (eigenvectors) on these rows.
    groups : ndarray of shape (n_patterns,), int64
        Group of each pattern (:func:`group_patterns`).
    energies : ndarray of shape (n_patterns,), float64
    n_groups : int
    weighting : {"mean", "amplitude"}

    Returns
    -------
    V : ndarray of shape (n_rows, n_groups), float32
        (the sums in U's precision, only the result cast: every K-means step reads float32)
    """
    amp = np.sqrt(energies).astype(U.dtype) if weighting == "amplitude" else None
    counts = np.bincount(groups, minlength=n_groups).astype(U.dtype)
    V = np.zeros((U.shape[0], counts.size), dtype=np.float32)
    for g in range(counts.size):
        cols = np.flatnonzero(groups == g)
        block = U[:, cols] if amp is None else U[:, cols] * amp[cols]
        V[:, g] = block.sum(axis=1) / counts[g]
    return V


def class_sums(F: np.ndarray, labels: np.ndarray, weight: np.ndarray | None,
               n_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """Per class, the weighted sum of its rows of ``F`` and its mass.

    By blocks of rows: a float64 copy of all of ``F`` would be the peak of a fit at a
    million superpoints. Partial sums of row blocks add up to the sums of their union.

    Returns
    -------
    sums : ndarray of shape (n_classes, n_features), float64
    mass : ndarray of shape (n_classes,), float64
    """
    n = F.shape[0]
    w = np.ones(n) if weight is None else np.asarray(weight, dtype=np.float64)
    sums = np.zeros((n_classes, F.shape[1]), dtype=np.float64)
    for s in range(0, n, _ROWS):
        e = min(s + _ROWS, n)
        member = sp.csr_matrix((w[s:e], (labels[s:e], np.arange(e - s))),
                               shape=(n_classes, e - s))
        sums += member @ F[s:e].astype(np.float64)
    return sums, np.bincount(labels, weights=w, minlength=n_classes)


def unit_centroids(sums: np.ndarray, mass: np.ndarray, *, stacklevel: int) -> np.ndarray:
    """Class centroids for the cosine argmax: each class's feature sum scaled to unit length.

    Parameters
    ----------
    sums : ndarray of shape (n_classes, n_features), dtype float64
        Weighted feature sum of each class's members.
    mass : ndarray of shape (n_classes,)
        Each class's total weight; a class with none (empty after K-means) gets a zero
        centroid, which never wins, and one warning names how many.
    stacklevel : int
        The ``stacklevel`` the caller would give ``warnings.warn`` itself (so that the
        warning points at the user's call).

    Returns
    -------
    ndarray of shape (n_classes, n_features), dtype float32
    """
    empty = mass <= 0
    if empty.any():
        warnings.warn(
            f"{int(empty.sum())} of {len(mass)} classes are empty after K-means; their "
            "centroids are zero and never win the cosine argmax", ConvergenceWarning,
            stacklevel=stacklevel + 1)
    norms = np.linalg.norm(sums, axis=1, keepdims=True)
    return np.where(norms > 0, sums / np.where(norms > 0, norms, 1.0), 0.0).astype(np.float32)


def cosine_argmax(F: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Class of each (unit) row of ``F``: the largest cosine to the unit ``centers``
    (cast to F's precision), by blocks of rows; int64 (n_rows,)."""
    out = np.empty(F.shape[0], dtype=np.int64)
    C = np.asarray(centers).astype(F.dtype)
    for s in range(0, F.shape[0], _ROWS):
        out[s:s + _ROWS] = (F[s:s + _ROWS] @ C.T).argmax(axis=1)
    return out


def subsample_rows(n_rows: int, max_graph_size, rng: np.random.Generator) -> np.ndarray:
    """The rows a graph is built on: all of them, or ``max_graph_size`` of them drawn by
    ``rng`` without replacement, in the draw's order (the authors'
    ``np.random.choice(S, 30000, replace=False)``, random order kept).

    Parameters
    ----------
    n_rows : int
        Rows of the table.
    max_graph_size : int or None
        None: every row (``rng`` is not used).
    rng : numpy.random.Generator
        The fit's subsample stream.

    Returns
    -------
    rows : ndarray of shape (min(n_rows, max_graph_size),), int64
    """
    if max_graph_size is None or n_rows <= max_graph_size:
        return np.arange(n_rows, dtype=np.int64)
    return rng.choice(n_rows, int(max_graph_size), replace=False).astype(np.int64)


def check_init_shape(shape, n_rows: int) -> None:
    """A warm-start block's shape, checked where every estimator takes
    ``init_eigenvectors``: (``n_rows``, k), one row per row of X."""
    if len(shape) != 2 or shape[0] != n_rows:
        raise InputError(
            f"init_eigenvectors: expected shape ({n_rows}, k) (one row per row of X), got "
            f"{tuple(shape)}; carry the previous round's eigenvectors over with "
            "logosp.grouping.transfer_eigenvectors")


def check_init_finite(init: np.ndarray) -> None:
    """A warm-start block (or a part of it) without NaN or infinity."""
    if not np.isfinite(init).all():
        raise InputError("init_eigenvectors: contains NaN or infinity")


def checked_init(init, n_rows: int):
    """``init_eigenvectors`` as a float64 (``n_rows``, k) array with finite values, or None
    (:func:`check_init_shape`, :func:`check_init_finite`)."""
    if init is None:
        return None
    init = np.asarray(init, dtype=np.float64)
    check_init_shape(init.shape, n_rows)
    check_init_finite(init)
    return init
