"""kNN search over row blocks: each block's part of the index, its rows' queries to the
blocks owning the cells they probe, the merge and the recall check (stage 3 of
:func:`~logosp.grouping.block_gft.fit_blocks`)."""

from __future__ import annotations

import numpy as np

from logosp.grouping.block_base import BlockBase, hash_uniform
from logosp.grouping.knn_graph import full_distances, ivf_index

__all__ = ["KnnSearch"]


class KnnSearch(BlockBase):
    """Stage ``knn`` of a row block: its index part (IVF with the shared cells, or exact),
    queries out (``knn_send``), answers (``knn_answer``, ``knn_reply``), merged top-k lists
    (``knn_merge``); the recall check's sample (``recall_rows``)."""

    def knn_build(self, centroids, method: str, n_neighbors: int, n_candidates: int,
                  nprobe: int, cell_owner) -> None:
        """This block's part of the kNN index: its own rows (IVF cells or exact)."""
        self._k = int(n_neighbors)
        self._method = method
        self.knn_ind = self.knn_dist = None
        self._reduce = self._comps is not None
        self._c = (int(n_candidates) if self._reduce else int(n_neighbors)) + 1
        self._cell_owner = None if cell_owner is None else np.asarray(cell_owner)
        self._xnorm = np.einsum("ij,ij->i", self.F, self.F) if self.n else np.zeros(0, np.float32)
        if method == "ivf":
            import faiss

            self._quant = faiss.IndexFlatL2(centroids.shape[1])
            self._quant.add(np.ascontiguousarray(centroids, dtype=np.float32))
            self._ivf = ivf_index(self._quant, centroids.shape[1], centroids.shape[0])
            # the cells come trained; the float16 codes need no training beyond a call
            self._ivf.train(np.ascontiguousarray(centroids, dtype=np.float32))
            if self.n:
                self._ivf.add_with_ids(np.ascontiguousarray(self.Z),
                                       np.arange(self.off, self.off + self.n, dtype=np.int64))
            self._ivf.nprobe = int(nprobe)
            self._nprobe = int(nprobe)
        else:
            self._znorm = np.einsum("ij,ij->i", self.Z, self.Z).astype(np.float32)

    def _search_part(self, Zq, Xq, c, exact_full=False, cells=None):
        """Top ``c`` candidates among this block's rows: (placed ids, search d2, full d2).

        ``cells``: each query's nearest IVF cell when the caller has it (the search runs cell
        by cell; found with the quantizer otherwise)."""
        import torch

        nq = Zq.shape[0]
        if not Zq.flags.writeable:  # a payload read from the object store: torch wants a copy
            Zq = np.array(Zq)
        if self.n == 0 or nq == 0:
            return (np.full((nq, c), -1, np.int64), np.full((nq, c), np.inf, np.float32),
                    np.full((nq, c), np.inf, np.float32))
        if exact_full or self._method == "exact":
            Zp, zn = (self.F, self._xnorm) if exact_full else (self.Z, self._znorm)
            ce = min(c, self.n)
            cand = np.empty((nq, ce), np.int64)
            sd2 = np.empty((nq, ce), np.float32)
            step = int(np.clip((1 << 24) // max(1, self.n), 16, 4096))
            with torch.no_grad():
                zt = torch.from_numpy(np.ascontiguousarray(Zp))
                znt = torch.from_numpy(np.ascontiguousarray(zn, dtype=np.float32))
                for a in range(0, nq, step):
                    qt = torch.from_numpy(np.ascontiguousarray(Zq[a:a + step]))
                    score = torch.addmm(znt[None, :], qt, zt.T, beta=1.0, alpha=-2.0)
                    val, ix = torch.topk(score, ce, dim=1, largest=False, sorted=True)
                    cand[a:a + step] = ix.numpy()
                    sd2[a:a + step] = (val + (qt * qt).sum(1, keepdim=True)).numpy()
            cand += self.off
            if ce < c:
                cand = np.pad(cand, ((0, 0), (0, c - ce)), constant_values=-1)
                sd2 = np.pad(sd2, ((0, 0), (0, c - ce)), constant_values=np.inf)
        else:
            Zq = np.ascontiguousarray(Zq)
            # Queries cell by cell: the lists a run of them probes stay in the caches (the
            # answers do not depend on the order; see KnnIndex.query_order).
            if cells is None:
                cells = self._quant.search(Zq, 1)[1][:, 0]
            perm = np.argsort(cells, kind="stable")
            sd2, cand = np.empty((nq, c), np.float32), np.empty((nq, c), np.int64)
            sd2[perm], cand[perm] = self._ivf.search(np.ascontiguousarray(Zq[perm]), c)
            sd2 = np.where(cand >= 0, sd2, np.inf).astype(np.float32)
        if exact_full or not self._reduce:
            return cand, sd2, np.maximum(sd2, 0.0)
        # re-rank in full dimension with this block's rows
        valid = cand >= 0
        fd2 = full_distances(self.F, cand - self.off, Xq, valid)
        return cand, sd2, fd2

    def knn_send(self, exact_full: bool = False, rows=None, part=None) -> list:
        """Search own rows in own part; queries for the blocks owning other probed cells.

        ``exact_full``: exact search in full dimension sent to every block (the recall
        check); ``rows``: only these local rows; ``part``: ``(b, n_parts)``, only the b-th
        of ``n_parts`` contiguous runs of own rows (default all rows).
        """
        sl = None
        if part is not None:
            b, n_parts = part
            sl = slice(self.n * b // n_parts, self.n * (b + 1) // n_parts)
        elif rows is None:
            sl = slice(0, self.n)
        rows = (np.arange(sl.start, sl.stop) if sl is not None
                else np.asarray(rows, dtype=np.int64))
        c = self._k + 1 if exact_full else self._c
        # a run of rows: views, not copies (a copy of F was the kNN stage's memory peak)
        X = self.F[sl] if sl is not None else self.F[rows]
        Zq = X if exact_full else (self.Z[sl] if sl is not None else self.Z[rows])
        self._q = {"rows": rows, "c": c, "exact_full": exact_full}
        route = cells = None
        if not (exact_full or self._method == "exact") and self.n_blocks > 1 and rows.size:
            # the cells an IVF search of each row visits: only their owners are asked (the
            # nearest one also orders the own search)
            probes = self._quant.search(np.ascontiguousarray(Zq), self._nprobe)[1]
            route = self._cell_owner[np.maximum(probes, 0)]
            cells = probes[:, 0]
        self._q["cand"], self._q["sd2"], self._q["fd2"] = self._search_part(
            Zq, X, c, exact_full=exact_full, cells=cells)
        out = [None] * self.n_blocks
        self._q["sent"] = {}
        for j in range(self.n_blocks):
            if j == self.index or self.offsets[j + 1] == self.offsets[j]:
                continue
            m = np.arange(rows.size) if route is None else np.flatnonzero((route == j).any(1))
            if m.size == 0:
                continue
            self._q["sent"][j] = m
            out[j] = {"Z": np.ascontiguousarray(Zq[m]),
                      "X": None if (exact_full or not self._reduce)
                      else np.ascontiguousarray(X[m])}
        return self._account("knn_recall" if exact_full else "knn", out)

    def knn_answer(self, exact_full: bool, payloads: list) -> int:
        """Answer other blocks' queries against this block's part (kept for ``knn_reply``)."""
        c = self._k + 1 if exact_full else self._c
        out = [None] * self.n_blocks
        for i, p in enumerate(payloads):
            if p is None:
                continue
            X = p["Z"] if p["X"] is None else p["X"]
            out[i] = self._search_part(p["Z"], X, c, exact_full=exact_full)
        self._answers = self._account("knn_recall" if exact_full else "knn", out)
        return int(sum(p["Z"].shape[0] for p in payloads if p is not None))

    def knn_reply(self) -> list:
        """The answers of :meth:`knn_answer`, one payload per asking block."""
        out, self._answers = self._answers, None
        return out

    def knn_merge(self, payloads: list):
        """Merge the answers into the top-k lists of own rows.

        Returns the number of own rows that were queried on other blocks. For the recall
        check (``knn_send(exact_full=True)``) returns (hits, queries) against own lists.
        """
        q = self._q
        cand, sd2, fd2 = q["cand"], q["sd2"], q["fd2"]
        c = q["c"]
        for j, ans in enumerate(payloads):
            if ans is None:
                continue
            m = q["sent"][j]
            cc = np.concatenate([cand[m], ans[0]], axis=1)
            ss = np.concatenate([sd2[m], ans[1]], axis=1)
            ff = np.concatenate([fd2[m], ans[2]], axis=1)
            order = np.argsort(ss, axis=1, kind="stable")[:, :c]
            cand[m] = np.take_along_axis(cc, order, 1)
            sd2[m] = np.take_along_axis(ss, order, 1)
            fd2[m] = np.take_along_axis(ff, order, 1)
        gid = (self.off + q["rows"])[:, None]
        fd2 = np.where((cand == gid) | (cand < 0), np.inf, fd2)
        order = np.argsort(fd2, axis=1, kind="stable")[:, :self._k]
        ind = np.take_along_axis(cand, order, 1)
        d2 = np.take_along_axis(fd2, order, 1)
        ind = np.where(np.isfinite(d2), ind, -1)
        n_remote = len(np.unique(np.concatenate([np.zeros(0, np.int64)]
                                                + list(q["sent"].values()))))
        self._q = None
        if q["exact_full"]:
            approx = self.knn_ind[q["rows"]]
            hits = sum(np.intersect1d(a[a >= 0], b[b >= 0]).size for a, b in zip(approx, ind))
            return hits, int(ind.shape[0] * self._k)
        if self.knn_ind is None:  # the first run of rows of this search
            self.knn_ind = np.full((self.n, self._k), -1, dtype=np.int64)
            self.knn_dist = np.full((self.n, self._k), np.inf, dtype=np.float32)
        self.knn_ind[q["rows"]] = ind
        self.knn_dist[q["rows"]] = np.sqrt(np.maximum(d2, 0.0))
        return n_remote

    def recall_rows(self, fraction: float, seed: int) -> np.ndarray:
        """Local rows sampled (by hash of orig) for the recall check."""
        return np.flatnonzero(hash_uniform(self.orig, 1, seed)[:, 0] < fraction)
