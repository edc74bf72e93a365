"""The matching of clusters to classes as an artefact: ``matching.json``.

A trained network predicts cluster ids; only an evaluation against ground truth says which
class each cluster is (the Hungarian matching over the evaluated split). Every evaluation
writes that matching beside its ``metrics.json``, with what it was computed on (the split and
its scenes, the checkpoint's digest, the dataset the scenes came from), so that exports and
predictions of other splits (a test split has no labels) can apply it later.

The file assigns *every* cluster of the checkpoint a class, by three rules in turn:

1. ``hungarian``: the one-to-one matching the evaluation scored (its metrics are unchanged);
2. ``majority``: a cluster the one-to-one matching left out (more clusters than classes) takes
   the class most of its labelled points have;
3. ``unseen``: a cluster with no labelled point in the split takes a class no other cluster
   took, in class order, or, when every class is taken, the split's most frequent class.

A benchmark needs one class per point; the paper-style metrics count rules 2 and 3 as wrong
(their points are false negatives), the exported files carry their classes.

The file (JSON)::

    {"format": "logosp-matching", "version": 1,
     "split": "val", "scenes": [...], "n_scenes": 2,
     "checkpoint": "<16 hex digits>", "n_clusters": 16, "class_names": [...],
     "clusters": {"0": {"class_id": 8, "class_name": "trailer", "rule": "hungarian"}, ...},
     "source": {"dataset": "nuscenes", "format": "raw", "root": "...",
                "reader_options": {...}, "store": "..."}}
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from logosp.exceptions import CorruptFileError, InputError
from logosp.utils.atomic import atomic_write_text
from logosp.utils.fs import as_path

__all__ = ["MATCHING_FILE", "Matching", "complete_matching", "load_matching"]

#: File name of the artefact inside an evaluation's (or a job's) output folder.
MATCHING_FILE = "matching.json"
_FORMAT, _VERSION = "logosp-matching", 1
_RULES = ("hungarian", "majority", "unseen")


def complete_matching(hungarian: Mapping[int, int], cluster_confusion, n_clusters: int) -> tuple:
    """Extend a one-to-one matching to every cluster (module docstring, rules 1-3).

    Parameters
    ----------
    hungarian : mapping of int to int
        ``{cluster: class}`` as the evaluation matched them.
    cluster_confusion : array-like of shape (n_clusters, n_classes), int
        Labelled points of each cluster per true class over the matched split.
    n_clusters : int

    Returns
    -------
    classes : ndarray of shape (n_clusters,), dtype int64
        The class of every cluster.
    rules : list of str
        The rule that gave each cluster its class.

    Examples
    --------
    >>> cm = [[5, 0], [0, 4], [1, 3], [0, 0]]
    >>> classes, rules = complete_matching({0: 0, 1: 1}, cm, 4)
    >>> classes.tolist(), rules
    ([0, 1, 1, 1], ['hungarian', 'hungarian', 'majority', 'unseen'])
    """
    cm = np.asarray(cluster_confusion, dtype=np.int64)
    if cm.ndim != 2 or cm.shape[0] != n_clusters or cm.shape[1] < 1:
        raise InputError(f"cluster_confusion: expected shape ({n_clusters}, n_classes), got "
                         f"{cm.shape}")
    n_classes = cm.shape[1]
    classes = np.full(n_clusters, -1, np.int64)
    rules = [""] * n_clusters
    for k, c in hungarian.items():
        k, c = int(k), int(c)
        if not (0 <= k < n_clusters and 0 <= c < n_classes):
            raise InputError(f"matching: cluster {k} -> class {c} outside {n_clusters} "
                             f"clusters x {n_classes} classes")
        classes[k], rules[k] = c, "hungarian"
    seen = cm.sum(axis=1) > 0
    for k in np.flatnonzero((classes < 0) & seen):
        classes[k], rules[k] = int(np.argmax(cm[k])), "majority"
    free = [c for c in range(n_classes) if c not in set(classes.tolist())]
    commonest = int(np.argmax(cm.sum(axis=0)))
    for k in np.flatnonzero(classes < 0):
        classes[k], rules[k] = (free.pop(0) if free else commonest), "unseen"
    return classes, rules


@dataclass(frozen=True)
class Matching:
    """Clusters of a checkpoint mapped to the classes of a dataset (module docstring).

    Parameters
    ----------
    classes : tuple of int
        Class id of each cluster (index = cluster id), in ``[0, len(class_names))``.
    class_names : tuple of str
    rules : tuple of str
        How each cluster got its class: ``hungarian``, ``majority`` or ``unseen``.
    split : str or None
        The split the matching was computed on (a split name, or a split file).
    scenes : tuple of str
        Its labelled scenes.
    checkpoint : str
        Digest of the checkpoint whose clusters these are
        (:func:`~logosp.evaluation.checkpoint_digest`).
    source : dict
        Where the scenes came from: ``dataset``, ``format``, ``root``, ``reader_options``,
        ``store`` (as known; an export rebuilds the dataset's reader from it).
    """

    classes: tuple
    class_names: tuple
    rules: tuple
    split: str | None
    scenes: tuple
    checkpoint: str
    source: dict = field(default_factory=dict)

    @property
    def n_clusters(self) -> int:
        return len(self.classes)

    @classmethod
    def from_evaluation(cls, metrics: Mapping, *, n_clusters: int, class_names: Sequence[str],
                        split, scenes: Sequence[str], checkpoint: str,
                        source: Mapping | None = None) -> Matching:
        """The matching of an :func:`~logosp.evaluation.evaluate_store` result (its
        ``matching`` and ``cluster_confusion``), completed to every cluster."""
        if metrics.get("matching") is None:
            raise InputError("metrics: the evaluation has no matching (no labelled scene)")
        classes, rules = complete_matching(metrics["matching"], metrics["cluster_confusion"],
                                           n_clusters)
        if len(class_names) != np.asarray(metrics["cluster_confusion"]).shape[1]:
            raise InputError(f"class_names: {len(class_names)} names for "
                             f"{np.asarray(metrics['cluster_confusion']).shape[1]} classes")
        return cls(classes=tuple(int(c) for c in classes), class_names=tuple(class_names),
                   rules=tuple(rules), split=None if split is None else str(split),
                   scenes=tuple(scenes), checkpoint=str(checkpoint),
                   source=dict(source or {}))

    def apply(self, clusters) -> np.ndarray:
        """Class ids of cluster ids.

        Parameters
        ----------
        clusters : ndarray of shape (n_points,), int
            Cluster ids in ``[0, n_clusters)``.

        Returns
        -------
        ndarray of shape (n_points,), dtype int64

        Raises
        ------
        InputError
            An id outside the checkpoint's clusters (predictions of another checkpoint).
        """
        k = np.asarray(clusters)
        if k.dtype.kind not in "iu":
            raise InputError(f"clusters: expected integer cluster ids, got {k.dtype}")
        if k.size and (k.min() < 0 or k.max() >= self.n_clusters):
            raise InputError(f"clusters: ids in [{int(k.min())}, {int(k.max())}] but the matching "
                             f"(checkpoint {self.checkpoint or '?'}) has {self.n_clusters} "
                             "clusters: the predictions come from another checkpoint")
        return np.asarray(self.classes, dtype=np.int64)[k.astype(np.int64)]

    def check_checkpoint(self, n_clusters: int, where: str = "") -> None:
        """Refuse a checkpoint of another cluster count: its ids name other clusters."""
        if int(n_clusters) != self.n_clusters:
            raise InputError(f"{where or 'checkpoint'}: {n_clusters} clusters, but the matching "
                             f"of checkpoint {self.checkpoint or '?'} maps {self.n_clusters}; "
                             "evaluate this checkpoint to get its own matching.json")

    def to_dict(self) -> dict:
        return {
            "format": _FORMAT, "version": _VERSION,
            "split": self.split, "scenes": list(self.scenes), "n_scenes": len(self.scenes),
            "checkpoint": self.checkpoint, "n_clusters": self.n_clusters,
            "class_names": list(self.class_names),
            "clusters": {str(k): {"class_id": int(c), "class_name": self.class_names[c],
                                  "rule": r}
                         for k, (c, r) in enumerate(zip(self.classes, self.rules))},
            "source": self.source,
        }

    def save(self, path) -> Path:
        """Write the matching as JSON (atomically); returns the path."""
        path = as_path(path)
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))
        return path


def load_matching(path) -> Matching:
    """Read a ``matching.json`` (a folder means the file inside it).

    Raises
    ------
    InputError
        No such file.
    CorruptFileError
        Not a logosp matching, or inconsistent (the message names the file).
    """
    path = as_path(path)
    if path.is_dir():
        path = path / MATCHING_FILE
    if not path.is_file():
        raise InputError(f"{path}: no matching file (every `logosp evaluate` and every job "
                         f"with labels writes {MATCHING_FILE})")
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptFileError(f"{path}: unreadable matching ({exc})") from None
    if not isinstance(d, dict) or d.get("format") != _FORMAT:
        raise CorruptFileError(f"{path}: not a logosp matching file (format {_FORMAT!r})")
    try:
        names = tuple(str(n) for n in d["class_names"])
        n = int(d["n_clusters"])
        rows = [d["clusters"][str(k)] for k in range(n)]
        classes = tuple(int(r["class_id"]) for r in rows)
        rules = tuple(str(r["rule"]) for r in rows)
        m = Matching(classes=classes, class_names=names, rules=rules, split=d.get("split"),
                     scenes=tuple(d.get("scenes") or ()),
                     checkpoint=str(d.get("checkpoint") or ""),
                     source=dict(d.get("source") or {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise CorruptFileError(f"{path}: malformed matching ({type(exc).__name__}: {exc})"
                               ) from None
    if any(not 0 <= c < len(names) for c in classes) or any(r not in _RULES for r in rules):
        raise CorruptFileError(f"{path}: cluster classes outside the {len(names)} classes or "
                               "unknown rules")
    return m
