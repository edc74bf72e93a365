"""A row block's part of the grouping after the eigensolver: frequency features, the group
embedding, the K-means sample and Lloyd steps, class sums and labels (stages 6-8 of
:func:`~logosp.grouping.block_gft.fit_blocks`)."""

from __future__ import annotations

import numpy as np

from logosp.grouping.block_base import Basis, BlockBase, chunks, hash_uniform
from logosp.grouping.steps import class_sums, cosine_argmax, group_embedding

__all__ = ["EmbeddingKMeans"]


class EmbeddingKMeans(BlockBase):
    """Stages ``patterns`` to ``label`` of a row block: partial ``U^T F``, the embedding
    ``V`` of own rows, its hash sample for the K-means seeding, Lloyd steps over own rows,
    per-class sums and the cosine argmax (the row-wise steps of
    :mod:`logosp.grouping.steps`)."""

    def project_features(self, name: Basis) -> np.ndarray:
        """``U^T F`` partial (b, d), float64, by row chunks."""
        return self._tdot(self.basis[name], self.F)

    def trivial_stats(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(``(d^{1/2})^T F`` partial (d,), column sums of F (d,), ``sum ||f||^2``)."""
        g = np.zeros(self.F.shape[1])
        cs = np.zeros(self.F.shape[1])
        e = 0.0
        for a, b in chunks(self.n):
            blk = self.F[a:b].astype(np.float64)
            g += self.sqrt_d[a:b] @ blk
            cs += blk.sum(0)
            e += float(np.einsum("ij,ij->", blk, blk))
        return g, cs, e

    def make_embedding(self, name: Basis, groups: np.ndarray, energies: np.ndarray,
                       n_groups: int, weighting: str) -> None:
        """Group embedding ``V`` (float32) of own rows of the patterns ``name``
        (:func:`~logosp.grouping.steps.group_embedding`); frees the eigensolver blocks and
        graph."""
        self.V = group_embedding(self.basis[name], groups, energies, n_groups, weighting)
        self.basis.clear()
        self.drop_graph()

    def sample_embedding(self, fraction: float, seed: int):
        """(orig, V rows, weights) of the rows whose hash falls below ``fraction``."""
        keep = hash_uniform(self.orig, 1, seed)[:, 0] < fraction
        return (self.orig[keep], self.V[keep],
                None if self.weight is None else self.weight[keep])

    def lloyd(self, centers: np.ndarray):
        """One Lloyd step: assign own embedding rows to the nearest center.

        Returns
        -------
        (sums (k, m) float64, weights (k,), inertia, rows whose label changed)
        """
        C = np.asarray(centers, dtype=np.float32)
        cn = np.einsum("ij,ij->i", C, C)
        k = C.shape[0]
        labels = np.empty(self.n, dtype=np.int64)
        inertia = 0.0
        for a, b in chunks(self.n):
            blk = self.V[a:b]
            d2 = cn[None, :] - 2.0 * (blk @ C.T)
            labels[a:b] = d2.argmin(1)
            best = d2[np.arange(b - a), labels[a:b]] + np.einsum("ij,ij->i", blk, blk)
            w = 1.0 if self.weight is None else self.weight[a:b]
            inertia += float((np.maximum(best, 0.0) * w).sum())
        # by row chunks (class_sums): a float64 copy of the whole embedding, weighted, was
        # the K-means stage's memory peak at millions of rows per block
        sums, mass = class_sums(self.V, labels, self.weight, k)
        prev = getattr(self, "km_labels", None)
        changed = self.n if prev is None else int((prev != labels).sum())
        self.km_labels = labels
        return sums, mass, inertia, changed

    def class_sums(self, n_classes: int):
        """Per class: weighted feature sums (C, d) float64 and mass (C,) of own rows
        (:func:`~logosp.grouping.steps.class_sums`)."""
        return class_sums(self.F, self.km_labels, self.weight, n_classes)

    def relabel(self, mapping: np.ndarray) -> None:
        """The K-means labels renumbered by ``mapping``, at the end of the Lloyd steps; lets
        go of the embedding, which the labelling does not read (out of its memory and of the
        K-means stage's checkpoint)."""
        self.km_labels = np.asarray(mapping, dtype=np.int64)[self.km_labels]
        self.V = None

    def assign(self, centers: np.ndarray) -> None:
        """Labels of own rows: cosine argmax to the class centroids (worker-local)."""
        self.labels = cosine_argmax(self.F, np.asarray(centers, dtype=np.float32))

    def results(self):
        """(orig, labels, K-means classes) of own rows, int64."""
        return self.orig, self.labels, self.km_labels
