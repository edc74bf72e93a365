"""Placement of a row block's rows: the search projection, the quantizer cells and the
rows moved to the block owning their cell (stage 2 of :func:`~logosp.grouping.block_gft.
fit_blocks`)."""

from __future__ import annotations

import numpy as np

from logosp.grouping.block_base import BlockBase, chunks, hash_uniform

__all__ = ["Placement"]


class Placement(BlockBase):
    """Stage ``placement`` of a row block: PCA statistics and the search projection of the
    loaded shards, a hash sample for the quantizer, each row's cell, and the rows moved to
    their cell's owner (``place_ids_*`` then ``place_*`` in runs)."""

    def pca_stats(self, fraction: float = 1.0, seed: int = 0) -> tuple[int, np.ndarray,
                                                                        np.ndarray]:
        """(rows, column sums (d,), X^T X (d, d)), float64, for a PCA of all blocks' rows,
        or (``fraction`` < 1) of those whose hash of ``orig`` falls below ``fraction``: a
        sample that depends on the rows' numbers alone, the same whatever the blocks."""
        # the width every block was told in load: a block that loaded no shard (more
        # workers than shards) adds zeros of the right shape
        d = self._d
        s, c, n = np.zeros(d), np.zeros((d, d)), 0
        for p in self._parts:
            F = p["F"]
            if fraction < 1.0:
                F = F[hash_uniform(p["orig"], 1, seed)[:, 0] < fraction]
            for a, b in chunks(F.shape[0]):
                blk = F[a:b].astype(np.float64)
                s += blk.sum(0)
                c += blk.T @ blk
            n += F.shape[0]
        return n, s, c

    def set_projection(self, mean, comps) -> None:
        """Search-space rows ``Z = (F - mean) @ comps`` (``comps`` None: Z is F)."""
        self._mean, self._comps = mean, comps
        for p in self._parts:
            p["Z"] = self._project(p["F"])

    def _project(self, F):
        if self._comps is None:
            return F
        Z = np.empty((F.shape[0], self._comps.shape[1]), dtype=np.float32)
        for a, b in chunks(F.shape[0]):
            Z[a:b] = (F[a:b] - self._mean) @ self._comps
        return Z

    def sample_search_rows(self, fraction: float, seed: int):
        """Search-space rows whose hash of ``orig`` falls below ``fraction``: (orig, Z)."""
        ids, rows = [], []
        for p in self._parts:
            keep = hash_uniform(p["orig"], 1, seed)[:, 0] < fraction
            ids.append(p["orig"][keep])
            rows.append(p["Z"][keep])
        if not ids:
            return np.zeros(0, np.int64), None
        return np.concatenate(ids), np.concatenate(rows)

    def cell_counts(self, centroids: np.ndarray) -> np.ndarray:
        """Assign every loaded row to its nearest cell; rows per cell, int64 (n_cells,)."""
        import faiss

        q = faiss.IndexFlatL2(centroids.shape[1])
        q.add(np.ascontiguousarray(centroids, dtype=np.float32))
        counts = np.zeros(centroids.shape[0], dtype=np.int64)
        for p in self._parts:
            cell = np.empty(p["Z"].shape[0], dtype=np.int64)
            for a, b in chunks(p["Z"].shape[0]):
                cell[a:b] = q.search(np.ascontiguousarray(p["Z"][a:b]), 1)[1][:, 0]
            p["cell"] = cell
            counts += np.bincount(cell, minlength=centroids.shape[0])
        return counts

    def place_ids_send(self, cell_owner: np.ndarray) -> list:
        """The input row numbers addressed to each block, int64 (None for a block that gets
        none, and for this block: its own stay here)."""
        out: list = [[] for _ in range(self.n_blocks)]
        small = np.min_scalar_type(max(self.n_blocks - 1, 0))
        for p in self._parts:
            # each row's block, kept for place_send's runs (its cell is not needed again),
            # and for the re-read after the eigensolver (RowBlock.reread_send), by offset
            dest = p["dest"] = cell_owner[p.pop("cell")]
            if p["orig"].size:
                self._reread_plan[int(p["orig"][0])] = dest.astype(small)
            for j in np.unique(dest):
                out[int(j)].append(p["orig"][dest == j])
        out = [np.concatenate(o) if o else None for o in out]
        self._own_ids, out[self.index] = out[self.index], None
        return self._account("placement", out)

    def place_ids_recv(self, payloads: list) -> int:
        """Learn this block's rows (in input order) and allocate them; returns their count."""
        ids = [q for q in payloads if q is not None]
        if self._own_ids is not None:
            ids.append(self._own_ids)
        self._own_ids = None
        self.orig = (np.sort(np.concatenate(ids)) if ids else np.zeros(0, np.int64))
        self.F = np.empty((self.orig.size, self._d), dtype=np.float32)
        self.weight = None
        self._placed = self._sent_rows = 0
        self._placing_last = False
        return int(self.orig.size)

    def _place(self, piece: dict) -> None:
        pos = np.searchsorted(self.orig, piece["orig"])
        self.F[pos] = piece["F"]
        if piece["w"] is not None:
            if self.weight is None:
                self.weight = np.empty(self.orig.size, np.float64)
            self.weight[pos] = piece["w"]
        self._placed += pos.size

    def place_send(self, part=None) -> list:
        """Rows addressed to the block owning their cell, as lists of per-shard pieces
        ``{"F", "orig", "w"}`` (None for a block that gets nothing); after
        :meth:`place_ids_send` (which gave every row its block) / :meth:`place_ids_recv`.

        ``part``: ``(r, n_parts)``, only the r-th of ``n_parts`` contiguous ranges of the
        block's loaded rows, shard after shard (default all); the runs are sent in order
        ``r = 0, 1, ...``, and each loaded shard is let go once its last row is sent.

        Memory: the rows addressed to this block are written into place here (``None`` in
        their place), and every piece received goes straight into place too: a block holds
        its rows once, plus one run's pieces. Only the rows that move go through the object
        store, a run at a time: the store's pages that a worker maps to write or read a
        payload stay counted in its resident memory after the object is freed (placing all
        rows at once left a full block's features mapped that way: 0.72 GiB per worker at a
        million rows; benchmarks/README.md).
        """
        r, n_parts = (0, 1) if part is None else (int(part[0]), int(part[1]))
        out: list = [[] for _ in range(self.n_blocks)]
        # run r: the r-th of n_parts contiguous ranges of the loaded rows, shard after shard,
        # each shard let go once its last row is sent (a memory-mapped shard's pages count as
        # resident once read)
        total = sum(p["F"].shape[0] for p in self._parts) + self._sent_rows
        a, b = total * r // n_parts, total * (r + 1) // n_parts
        start = self._sent_rows
        while self._parts and start < b:
            p = self._parts[0]
            m0 = p["F"].shape[0]
            sl = slice(max(a - start, 0), min(b - start, m0))
            dest = p["dest"][sl]
            F, orig = p["F"][sl], p["orig"][sl]
            w = None if p["w"] is None else p["w"][sl]
            for j in np.unique(dest):
                m = dest == j
                piece = {"F": F[m], "orig": orig[m], "w": None if w is None else w[m]}
                if j == self.index:
                    self._place(piece)
                else:
                    out[int(j)].append(piece)
            del dest, F, orig, w
            if sl.stop < m0:
                break
            start += m0
            self._sent_rows += m0
            del p
            self._parts.pop(0)
        self._placing_last = r == n_parts - 1
        if self._placing_last:
            self._parts = []
        out = [(o or None) for o in out]
        return self._account("placement", out)

    def place_recv(self, payloads: list) -> int:
        """Write the pieces addressed to this block into place; returns the rows placed so far
        (all of the block's rows after the last run)."""
        for p in payloads:
            for q in (p or ()):
                self._place(q)
        if self._placing_last and self._placed != self.orig.size:  # cannot happen: a bug
            raise RuntimeError(f"placement: block {self.index} got {self._placed} rows, "
                               f"expected {self.orig.size}")
        return int(self._placed)

    def set_offsets(self, offsets) -> None:
        """Placed-id ranges of every block; computes this block's search-space rows."""
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.off = int(self.offsets[self.index])
        self.Z = self._search_rows()

    def _search_rows(self) -> np.ndarray:
        """The search-space rows of the placed features (float32; (0, 1) for no rows)."""
        return self._project(self.F) if self.n else np.zeros((0, 1), np.float32)
