"""A row block's rows of the graph: the symmetric affinity, the halo, the normalised
adjacency, the connected components and the null space (stage 4 of
:func:`~logosp.grouping.block_gft.fit_blocks`).

Halo. A block's graph rows have columns owned by other blocks; those distinct columns are its
*halo*, sorted by placed id (hence grouped by owner in block order). Each block product moves
only the halo rows (``*_halo_send`` -> a ``*_recv``), so its cost is the cut-edge share."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from logosp.grouping.block_base import Basis, BlockBase

__all__ = ["GraphRows"]


class GraphRows(BlockBase):
    """Stage ``affinity`` of a row block: ``max(W, W^T)`` from reversed edges
    (``graph_send``/``graph_recv``), the halo lists, degrees, ``M = D^{-1/2} W D^{-1/2}``
    split into local and halo columns, local components joined into global ones, and the
    null space ``Y`` on own rows."""

    def graph_send(self, gamma: float) -> list:
        """Directed kNN edges with weights ``exp(-gamma d)``; reversed ones go to the owner
        of their target, so every block can form ``max(W, W^T)`` for its rows."""
        k = self.knn_ind.shape[1]
        rows = np.repeat(np.arange(self.off, self.off + self.n, dtype=np.int64), k)
        cols = self.knn_ind.reshape(-1)
        keep = (cols >= 0) & (cols != rows)
        w = np.exp(-float(gamma) * self.knn_dist.reshape(-1)[keep].astype(np.float64)).astype(
            self.dtype)
        rows, cols = rows[keep], cols[keep]
        del self.knn_dist
        self.knn_ind = None
        # the search structures are done with (the recall check ran before)
        self.Z = self._ivf = self._quant = self._znorm = self._xnorm = None
        self._edges = (rows, cols, w)
        owner = self._owner(cols)
        out = [None] * self.n_blocks
        for j in range(self.n_blocks):
            if j == self.index:
                continue
            m = owner == j
            if m.any():
                out[j] = (cols[m], rows[m], w[m])  # reversed: row = target
        return self._account("graph", out)

    def graph_recv(self, payloads: list) -> dict:
        """This block's rows of the symmetric affinity, columns remapped to local + halo."""
        rows, cols, w = self._edges
        del self._edges
        S = int(self.offsets[-1])
        n = self.n
        W1 = sp.csr_matrix((w, (rows - self.off, cols)), shape=(n, S))
        W1.sum_duplicates()
        own = self._owner(cols) == self.index
        rr = [cols[own]] + [p[0] for p in payloads if p is not None]
        cc = [rows[own]] + [p[1] for p in payloads if p is not None]
        ww = [w[own]] + [p[2] for p in payloads if p is not None]
        W2 = sp.csr_matrix((np.concatenate(ww), (np.concatenate(rr) - self.off,
                                                 np.concatenate(cc))), shape=(n, S))
        W2.sum_duplicates()
        W = W1.maximum(W2).tocsr()
        del W1, W2
        W.sort_indices()
        gcol = W.indices.astype(np.int64)
        local = (gcol >= self.off) & (gcol < self.off + n)
        self.halo = np.unique(gcol[~local])
        idx = np.where(local, gcol - self.off, n + np.searchsorted(self.halo, gcol))
        W = sp.csr_matrix((W.data, idx, W.indptr), shape=(n, n + self.halo.size))
        self._W = W
        self._halo_owner = self._owner(self.halo)
        return {"nnz": int(W.nnz), "cut_nnz": int((~local).sum()), "halo": int(self.halo.size)}

    def halo_request_send(self) -> list:
        out = [None] * self.n_blocks
        for j in range(self.n_blocks):
            if j != self.index:
                m = self._halo_owner == j
                if m.any():
                    out[j] = self.halo[m]
        return self._account("graph", out)

    def halo_sources(self) -> tuple[int, ...]:
        """The other blocks owning rows of this block's halo: the blocks whose
        :meth:`halo_send` has a payload for this one (every other block's is None)."""
        return tuple(int(j) for j in np.unique(self._halo_owner) if j != self.index)

    def halo_request_recv(self, payloads: list) -> int:
        """Remember which own rows each other block needs in every block product."""
        self._send_idx = {i: p - self.off for i, p in enumerate(payloads) if p is not None}
        return int(sum(v.size for v in self._send_idx.values()))

    def _rows_send(self, arr: np.ndarray, stage: str) -> list:
        out = [None] * self.n_blocks
        for i, idx in self._send_idx.items():
            out[i] = np.ascontiguousarray(arr[idx])
        return self._account(stage, out)

    def halo_send(self, name: Basis) -> list:
        """Rows of basis block ``name`` other blocks need (the halo of a block product)."""
        return self._rows_send(self.basis[name], "eigensolver")

    def degree_halo_send(self) -> list:
        """Rows of ``d^{-1/2}`` other blocks need (:meth:`normalize_recv`)."""
        return self._rows_send(self.inv_sqrt_d, "graph")

    def component_halo_send(self) -> list:
        """Local component numbers of the rows other blocks need (:meth:`components_recv`)."""
        return self._rows_send(self.local_comp, "graph")

    def degrees(self) -> tuple[float, int]:
        """Degrees of own rows (diagonal is empty): (sum, zero-degree rows)."""
        d = np.asarray(self._W.sum(axis=1)).ravel().astype(np.float64)
        self.sqrt_d = np.sqrt(np.maximum(d, 0.0))
        self.inv_sqrt_d = np.where(self.sqrt_d > 0, 1.0 / np.where(self.sqrt_d > 0,
                                                                    self.sqrt_d, 1.0), 0.0)
        return float(d.sum()), int((d <= 0).sum())

    def normalize_recv(self, payloads: list) -> None:
        """``M = D^{-1/2} W D^{-1/2}`` on own rows, with the halo's ``d^{-1/2}``, split into
        local and halo columns (so a block product needs no stacked copy of the basis)."""
        ext = np.concatenate([self.inv_sqrt_d, self._halo(payloads, self.inv_sqrt_d)])
        W = self._W
        del self._W
        M = sp.diags(self.inv_sqrt_d) @ W @ sp.diags(ext)
        M = M.tocsr().astype(self.dtype)
        M.sort_indices()
        n = self.n
        Ml, Mh = M[:, :n].tocsr(), M[:, n:].tocsr()
        # scipy matrices for the component search and the filtered Lanczos (torch's CSR
        # product has a large fixed cost per one-vector call); torch's copies (int64
        # indices) only once a wide block product asks for them (the subspace iteration)
        self._Mloc_sp, self._Mhalo_sp = Ml, Mh
        self._Mloc = self._Mhalo = None
        self.graph_nnz = int(M.nnz)

    def _Mhalo_coo(self):
        return self._Mhalo_sp.tocoo()

    def components_local(self) -> int:
        """Connected components of the local subgraph; number of them."""
        from scipy.sparse.csgraph import connected_components

        nc, lab = connected_components(self._Mloc_sp, directed=False)
        self.local_comp = lab.astype(np.int64)
        return int(nc)

    def components_recv(self, payloads: list):
        """Pairs (own local component, other block, its local component) joined by cut edges,
        and the smallest ``orig`` of every local component."""
        halo_comp = self._halo(payloads, self.local_comp)
        nc = int(self.local_comp.max()) + 1 if self.n else 0
        first = np.full(nc, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(first, self.local_comp, self.orig)
        H = self._Mhalo_coo()
        if H.nnz:
            pairs = np.stack([self.local_comp[H.row], self._halo_owner[H.col],
                              halo_comp[H.col]], axis=1)
            pairs = np.unique(pairs, axis=0)
        else:
            pairs = np.zeros((0, 3), np.int64)
        return first, pairs

    def set_components(self, mapping: np.ndarray, n_comp: int) -> np.ndarray:
        """Global component of every row. Returns partial sums per component (2, n_comp):
        ``v^2`` (``v = d^{1/2}``, 1 for isolated rows: the null-space norms) and ``d``."""
        self.comp = np.asarray(mapping, dtype=np.int64)[self.local_comp]
        del self.local_comp
        self.n_comp = int(n_comp)
        self._v = np.where(self.sqrt_d > 0, self.sqrt_d, 1.0)
        return np.stack([np.bincount(self.comp, weights=self._v**2, minlength=self.n_comp),
                         np.bincount(self.comp, weights=self.sqrt_d**2,
                                     minlength=self.n_comp)])

    def set_null_space(self, norms: np.ndarray) -> None:
        """Null space of L on own rows: ``y = v / ||v_c||`` on component c."""
        self.ynull = self._v / np.asarray(norms)[self.comp]
        del self._v
