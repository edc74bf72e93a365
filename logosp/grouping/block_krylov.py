"""The eigensolvers' kernels on a row block's rows: block products with the halo rows,
Gram and Rayleigh-Ritz reductions, null-space projections and the basis updates of the
filtered Lanczos and the subspace iteration (:mod:`logosp.grouping.block_eigen`)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from logosp.grouping.block_base import Basis, BlockBase, chunks, hash_uniform
from logosp.grouping.eigensolvers import (
    _block_product_into,
    _locality_order,
    _on_row_blocks,
    _product_add,
    _row_block_view,
    _row_split,
    _step_rows,
)

__all__ = ["KrylovKernels"]


def _torch_csr(M: sp.csr_matrix):
    """A torch CSR tensor sharing ``M``'s arrays (torch's sparse x dense product was measured
    ~2x faster than scipy's on one thread for kNN-sized rows and b ~ 50 columns)."""
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(
            torch.from_numpy(M.indptr.astype(np.int64)),
            torch.from_numpy(M.indices.astype(np.int64)), torch.from_numpy(M.data),
            size=M.shape)


#: Widest block whose products go through scipy rather than torch (block_eigen's vectors).
_SCIPY_MAX_COLS = 2



class KrylovKernels(BlockBase):
    """Stage ``eigensolver`` of a row block: the kernels the solvers of
    :mod:`logosp.grouping.block_eigen` call, each on own rows of named basis blocks
    (:class:`~logosp.grouping.block_base.Basis`); reductions are partial sums over own
    rows, ``*_recv`` kernels take the halo rows of a product."""

    def random_block(self, name: Basis, b: int, seed: int) -> None:
        self.basis[name] = (2.0 * hash_uniform(self.orig, b, seed) - 1.0).astype(self.dtype)

    def null_coeffs(self, name: Basis) -> np.ndarray:
        """``Y^T X`` partial (n_comp, b): coefficients of the null space in ``X``."""
        X = self.basis[name]
        if self.n_comp == 1:
            return (self.ynull @ X)[None, :].astype(np.float64)
        Yi = sp.csr_matrix((self.ynull, (self.comp, np.arange(self.n))),
                           shape=(self.n_comp, self.n))
        return np.asarray(Yi @ X, dtype=np.float64)

    def null_subtract(self, name: Basis, C: np.ndarray) -> None:
        X = self.basis[name]
        C = np.asarray(C, dtype=X.dtype)
        for a, b in chunks(self.n):
            X[a:b] -= self.ynull[a:b, None].astype(X.dtype) * C[self.comp[a:b]]

    def gram(self, a: Basis, b: Basis) -> np.ndarray:
        """``A^T B`` partial (float64; float32 blocks summed in float64 by row chunks)."""
        return self._tdot(self.basis[a], self.basis[b])

    def transform(self, name: Basis, Q: np.ndarray, out: Basis | None = None) -> None:
        """``out = name @ Q`` (in place of ``name`` when ``out`` is None)."""
        X = self.basis[name]
        Q = np.asarray(Q, dtype=self.dtype)
        if out is None and Q.shape[0] == Q.shape[1] and X.flags.c_contiguous:
            for a, b in chunks(self.n):  # by rows: no second copy of the block
                X[a:b] = X[a:b] @ Q
            return
        self.basis[out or name] = X @ Q

    def drop(self, *names: Basis) -> None:
        for nm in names:
            self.basis.pop(nm, None)

    def rename(self, src: Basis, dst: Basis) -> None:
        self.basis[dst] = self.basis.pop(src)

    def hstack(self, dst: Basis, a: Basis, b: Basis) -> None:
        A, B = self.basis.pop(a), self.basis.pop(b)
        self.basis[dst] = np.concatenate([A, B.astype(A.dtype, copy=False)], axis=1)

    def _product_graph(self):
        """``(Ml, Mh, order)``: the graph the block products use, its own rows (and local
        columns) in ``order``, the reverse Cuthill-McKee order of the local graph (None:
        row order, for a block under the single process's ``_REORDER_MIN_NODES`` rows, or
        a graph given in its product order already, :meth:`~logosp.grouping.row_block.
        RowBlock.of_graph`).

        A kNN graph's neighbours are scattered over a block's rows, so in row order nearly
        every entry of a product misses the caches: at 2M rows per block the products were
        three quarters of the eigensolver and cost twice as much per row as at 0.5M
        (benchmarks/README.md). Here only the products see the order: a block product
        gathers its input's rows into it and scatters the result back, and the filter's
        recurrence runs in it from one Lanczos vector to the next (:meth:`filter_recv`), so
        the rows, the basis and the exchanges keep their numbering. Made at the first
        product, replacing the row-order matrices (no second copy of the graph); with
        ``threads`` > 1, also cut into one row range per thread (views)."""
        if self._Mloc_sp is not None:
            # the block lets go of the row-order copies first: each is freed as soon as its
            # reordered copy exists
            Ml, Mh = self._Mloc_sp, self._Mhalo_sp
            self._Mloc_sp = self._Mhalo_sp = None
            self._Mloc = self._Mhalo = None
            order = None if self._in_product_order else _locality_order(Ml)
            if order is not None:
                inv = np.empty(order.size, dtype=Ml.indices.dtype)
                inv[order] = np.arange(order.size, dtype=inv.dtype)
                # rows gathered, then the columns renamed in place by chunks (one copy of
                # the graph at a time, not the two of M[order][:, order])
                Ml = Ml[order]
                idx = Ml.indices
                for a, b in chunks(idx.size, 1 << 20):
                    idx[a:b] = inv[idx[a:b]]
                Ml.has_sorted_indices = False
                Ml.sort_indices()
                Mh = Mh[order]
                # the filter's halo rows are read from vectors in product order
                self._send_idx_o = {i: inv[idx_] for i, idx_ in self._send_idx.items()}
            else:
                self._send_idx_o = self._send_idx
            self._graph_ordered = (Ml, Mh, order)
            self._split = None
        return self._graph_ordered

    def drop_graph(self) -> None:
        """Let go of the graph's rows (every copy and the products' row ranges): no stage
        after the eigensolver multiplies by the graph."""
        self._Mloc = self._Mhalo = self._Mloc_sp = self._Mhalo_sp = None
        self._graph_ordered = self._split = None

    def _row_ranges(self, Ml, Mh):
        """``(parts, bounds, pool)``: ``Ml`` and ``Mh`` cut into ``threads`` row ranges
        (views; ``parts[t] = (Ml rows, Mh rows)``) and the threads' executor, or one range
        and no executor. scipy's CSR products release the GIL (the single process's
        filter measured 1.9x on 2 cores at a million rows)."""
        local, bounds, pool = _row_split(Ml, self.threads)
        if pool is None:
            return [(Ml, Mh)], bounds, None
        return ([(B, _row_block_view(Mh, a, b)) for B, a, b in zip(local, bounds[:-1],
                                                                    bounds[1:])],
                bounds, pool)

    def _on_ranges(self, fn, *args):
        """``fn((Ml rows, Mh rows), a, b, *args)`` for each row range of
        :meth:`_row_ranges`, on its threads when there are several (the ranges made at
        the first call after the graph's; a checkpoint leaves them out)."""
        if self._split is None:
            Ml, Mh, _ = self._product_graph()
            self._split = self._row_ranges(Ml, Mh)
        parts, bounds, pool = self._split
        _on_row_blocks(parts, bounds, pool, fn, *args)

    def _product(self, X: np.ndarray, H: np.ndarray, wide_torch: bool = True) -> np.ndarray:
        """``M X`` on own rows, ``H`` the halo rows of ``X``; blocks wider than
        ``_SCIPY_MAX_COLS`` through torch unless ``wide_torch`` is False (then, as the
        narrow ones, scipy's products on the block's row ranges)."""
        import torch

        Ml, Mh, order = self._product_graph()
        Xo = X if order is None else X[order]
        if X.shape[1] <= _SCIPY_MAX_COLS or not wide_torch:
            Xo = np.ascontiguousarray(Xo)
            H = np.ascontiguousarray(H)
            Z = np.empty((Xo.shape[0], Xo.shape[1]),
                         dtype=np.result_type(Ml.dtype, Xo.dtype, H.dtype))

            def rows(part, a, b):
                _block_product_into(part[0], Xo, Z[a:b])
                if H.shape[0]:
                    Z[a:b] += part[1] @ H

            self._on_ranges(rows)
        else:
            if self._Mloc is None:
                self._Mloc, self._Mhalo = _torch_csr(Ml), _torch_csr(Mh)
            with torch.no_grad():
                Z = (self._Mloc @ torch.from_numpy(np.ascontiguousarray(Xo))).numpy()
                if H.shape[0]:
                    Z += (self._Mhalo @ torch.from_numpy(np.array(H))).numpy()
        if order is None:
            return Z
        out = np.empty_like(Z)
        out[order] = Z
        return out

    def _to_product_order(self, x: np.ndarray) -> np.ndarray:
        """A new vector: own rows of ``x`` (n,) in the products' order, the blocks' dtype."""
        order = self._product_graph()[2]
        return (x if order is None else x[order]).astype(self.dtype)

    def filter_halo_send(self) -> list:
        """:meth:`halo_send` of the filter's input ``lz_t1`` (a vector in the products'
        order)."""
        self._product_graph()
        x = self.basis[Basis.LZ_T1]
        out = [None] * self.n_blocks
        for i, idx in self._send_idx_o.items():
            out[i] = x[idx]
        return self._account("eigensolver", out)

    def halo_cols_send(self, name: Basis, a: int, b: int, stage: str = "eigensolver") -> list:
        """:meth:`halo_send` of columns ``a:b`` of basis block ``name``."""
        X = self.basis[name]
        out = [None] * self.n_blocks
        for i, idx in self._send_idx.items():
            out[i] = np.ascontiguousarray(X[idx, a:b])
        return self._account(stage, out)

    def rr_recv(self, name: Basis, a: int, b: int, payloads: list) -> np.ndarray:
        """Partial ``X^T (M X[:, a:b])`` (float64, k x (b - a)) with the halo rows of those
        columns: one column block of a Rayleigh quotient, without keeping ``M X``."""
        X = self.basis[name]
        # scipy: a few such products per fit do not pay for torch's int64 copy of the graph
        # (and gives the graph's float64 products for a float32 X)
        Z = self._product(X[:, a:b], self._halo(payloads, X[:0, a:b]), wide_torch=False)
        return self._tdot(X, Z)

    def residual_cols_recv(self, name: Basis, a: int, b: int, mu, payloads: list) -> np.ndarray:
        """Partial ``||M x_j - mu_j x_j||^2`` for the columns ``a:b`` of ``name``."""
        X = self.basis[name]
        Z = self._product(X[:, a:b], self._halo(payloads, X[:0, a:b]), wide_torch=False)
        Z -= X[:, a:b] * np.asarray(mu, dtype=Z.dtype)[None, :]
        return np.einsum("ij,ij->j", Z, Z, dtype=np.float64)

    def product_recv(self, src: Basis, dst: Basis, coefs, payloads: list) -> None:
        """``dst = a1 * (M src) + a0 * src + ap * prev`` with the halo rows of ``src``.

        ``coefs``: (a1, a0, ap, prev name or None). ``(1, 0, 0, None)`` is ``M src``.
        """
        a1, a0, ap, prev = coefs
        X = self.basis[src]
        Z = self._product(X, self._halo(payloads, X))
        if a1 != 1.0:
            Z *= a1
        if a0 != 0.0:
            Z += a0 * X
        if prev is not None and ap != 0.0:
            Z += ap * self.basis[prev]
        self.basis[dst] = Z

    def axpby(self, dst: Basis, a: Basis, alpha: float, b: Basis, beta: float) -> None:
        """``dst = alpha * a + beta * b`` (local)."""
        self.basis[dst] = alpha * self.basis[a] + beta * self.basis[b]

    def residual_sq(self, x: Basis, mx: Basis, mu: np.ndarray) -> np.ndarray:
        """Partial ``||M x_j - mu_j x_j||^2`` per column."""
        R = self.basis[mx] - self.basis[x] * np.asarray(mu, dtype=self.dtype)[None, :]
        return np.einsum("ij,ij->j", R, R, dtype=np.float64)

    def col_absmax(self, name: Basis) -> np.ndarray:
        X = self.basis[name]
        if X.shape[0] == 0:
            return np.zeros(X.shape[1])
        return np.abs(X).max(axis=0).astype(np.float64)

    def col_pivot(self, name: Basis, top: np.ndarray, rtol: float):
        """Per column: smallest ``orig`` among rows within ``rtol`` of the global largest
        magnitude ``top``, and the sign there (canonical_sign's pivot, in input order)."""
        X = self.basis[name]
        b = X.shape[1]
        first = np.full(b, np.iinfo(np.int64).max, dtype=np.int64)
        sign = np.ones(b)
        if X.shape[0] == 0:
            return first, sign
        near = np.abs(X) >= (np.asarray(top) * (1.0 - rtol))[None, :]
        for j in np.flatnonzero(near.any(0)):
            rows = np.flatnonzero(near[:, j])
            r = rows[np.argmin(self.orig[rows])]
            first[j] = self.orig[r]
            sign[j] = 1.0 if X[r, j] >= 0 else -1.0
        return first, sign

    def scale_columns(self, name: Basis, s: np.ndarray) -> None:
        self.basis[name] *= np.asarray(s, dtype=self.dtype)[None, :]

    def col_sq(self, name: Basis) -> np.ndarray:
        """Partial squared norms of the columns of ``name`` (float64)."""
        X = self.basis[name]
        return np.einsum("ij,ij->j", X, X, dtype=np.float64)

    def _null_part(self, x: np.ndarray) -> np.ndarray:
        """``Y^T x`` partial (n_comp,) of one vector."""
        if self.n_comp == 1:
            return np.array([float(self.ynull @ x)])
        return np.bincount(self.comp, weights=self.ynull * x, minlength=self.n_comp)

    def lanczos_init(self, V: Basis, n_cols: int) -> None:
        """A zero float32 Lanczos basis of ``n_cols`` columns, column-major (a column is one
        contiguous vector)."""
        self.basis[V] = np.zeros((self.n, int(n_cols)), dtype=np.float32, order="F")

    def _lanczos_subtract(self, x, V, j, sub):
        if sub is None:
            return
        sub = np.asarray(sub, dtype=np.float64)
        nY = self.n_comp
        x -= self.ynull * sub[:nY][self.comp]
        if j:
            x -= self.basis[V][:, :j] @ sub[nY:nY + j].astype(np.float32)

    def lanczos_coeffs(self, w: Basis, V: Basis, j: int, sub=None) -> np.ndarray:
        """One Gram-Schmidt pass of the one-column block ``w`` against the null space ``Y``
        and the first ``j`` basis columns.

        When ``sub`` is given, ``w -= Y sub[:n_comp] + V[:, :j] sub[n_comp:]`` first. Returns
        the partial ``[Y^T w, V[:, :j]^T w, w^T w]`` (float64, n_comp + j + 1) of the result.
        """
        x = self.basis[w].reshape(-1)
        self._lanczos_subtract(x, V, j, sub)
        cV = self.basis[V][:, :j].T @ x.astype(np.float32) if j else np.zeros(0)
        return np.concatenate([self._null_part(x), cV.astype(np.float64),
                               [float(x @ x)]])

    def lanczos_store(self, w: Basis, V: Basis, j: int, sub, scale: float,
                      next_input: Basis | None = None) -> None:
        """``V[:, j] = scale * (w - Y sub[:n_comp] - V[:, :j] sub[n_comp:])``; ``w`` dropped.

        ``next_input``: also keep the new column as that vector, in the products' order
        and the blocks' dtype (the filter's products run in the graph's precision): the
        input of the next filter application."""
        x = self.basis.pop(w).reshape(-1)
        self._lanczos_subtract(x, V, j, sub)
        self.basis[V][:, j] = x * scale
        if next_input is not None:
            self.basis[next_input] = self._to_product_order(self.basis[V][:, j])

    def filter_local(self, coefs) -> None:
        """The part of :meth:`filter_recv`'s step that needs no halo row: ``M_own lz_t1 +
        alpha lz_t1 + beta lz_t0`` on this block's rows, written into ``lz_t0``'s array
        (kept for :meth:`filter_recv`, which adds the halo rows' product). A program runs it
        while the halo rows of ``lz_t1`` travel (:class:`~logosp.grouping.block_eigen.Halo`'s
        ``meanwhile``), so a block does not wait idle for its neighbours; each row's sums are
        those of :meth:`filter_recv` alone, in the same order."""
        alpha, beta = float(coefs[0]), float(coefs[1])
        self._product_graph()
        u = self.basis[Basis.LZ_T1]
        out = self.basis.pop(Basis.LZ_T0, None) if beta != 0.0 else None
        if out is None:
            out, beta = np.empty_like(u), 0.0
        tmp = None
        if beta != 0.0:
            tmp = self._filter_tmp
            if tmp is None or tmp.shape != u.shape or tmp.dtype != u.dtype:
                tmp = self._filter_tmp = np.empty_like(u)
        self._on_ranges(lambda part, a, b: _step_rows(part[0], a, b, u, out, alpha, beta, tmp))
        self._filter_pending = ((float(coefs[0]), float(coefs[1])), u, out)

    def filter_recv(self, coefs, finish, payloads: list):
        """One step of the filter's recurrence, in place: ``lz_t0, lz_t1 = lz_t1,
        M lz_t1 + alpha lz_t1 + beta lz_t0`` (``coefs = (alpha, beta)``; ``lz_t0`` is not
        read when ``beta`` is 0, the first step), with the halo rows of ``lz_t1``
        (:meth:`filter_halo_send`). Both vectors are in the products' order; the new one
        overwrites ``lz_t0``'s array (the single process's step: one pass besides the
        product, no temporaries). The own rows' part is :meth:`filter_local`'s, unless that
        ran already for this step.

        ``finish``: None, or ``(V, j)`` when this is the filter's last step: the result,
        back in row order, becomes ``lz_w`` and the first Gram-Schmidt pass of
        :meth:`lanczos_coeffs` against ``V[:, :j]`` is returned."""
        _, _, order = self._product_graph()
        u = self.basis[Basis.LZ_T1]
        pending = self._filter_pending
        if pending is None:
            self.filter_local(coefs)
            pending = self._filter_pending
        done, u_done, out = pending
        self._filter_pending = None
        if u_done is not u or done != (float(coefs[0]), float(coefs[1])):
            # lz_t0 was overwritten by that step: it cannot be redone from here
            raise RuntimeError(f"filter_recv{tuple(coefs)}: block {self.index} holds the own "
                               f"rows of another step {done} (an interrupted program)")
        H = np.ascontiguousarray(self._halo(payloads, u), dtype=u.dtype)
        if H.shape[0]:
            self._on_ranges(lambda part, a, b: _product_add(part[1], H, out[a:b]))
        self.basis[Basis.LZ_T0], self.basis[Basis.LZ_T1] = u, out
        if finish is None:
            return None
        del self.basis[Basis.LZ_T0]
        w = self.basis.pop(Basis.LZ_T1)
        if order is not None:
            back = np.empty_like(w)
            back[order] = w
            w = back
        self._filter_tmp = None
        self.basis[Basis.LZ_W] = w
        V, j = finish
        return self.lanczos_coeffs(Basis.LZ_W, V, j, None)

    def lanczos_restart(self, V: Basis, S: np.ndarray, k: int,
                        next_input: Basis | None = None) -> None:
        """Thick restart: ``V[:, :k] = V[:, :m] S`` (S: m x k), ``V[:, k] = V[:, m]``
        (also kept as the filter's input ``next_input`` when given, as
        :meth:`lanczos_store` keeps it)."""
        Vb = self.basis[V]
        S = np.asarray(S, dtype=np.float32)
        m = S.shape[0]
        last = Vb[:, m].copy()
        for a, b in chunks(self.n):  # row chunks: no second basis-sized array
            Vb[a:b, :k] = Vb[a:b, :m] @ S
        Vb[:, k] = last
        Vb[:, k + 1:] = 0.0
        if next_input is not None:
            self.basis[next_input] = self._to_product_order(last)

    def lanczos_vectors(self, V: Basis, S: np.ndarray, out: Basis) -> None:
        """``out = V[:, :m] S`` (the Ritz vectors); ``V`` dropped.

        Stored in the block's ``ritz_dtype``: float32 (the basis' precision) on the
        distributed grouper's blocks, where the Rayleigh-Ritz step that follows takes its
        products in the graph's dtype and its sums in float64 by column and row blocks
        (:meth:`gram`, :meth:`rr_recv`, :meth:`transform`), so only the stored vectors are
        rounded; a float64 copy was the workers' memory peak (the basis and it side by side:
        1,400 bytes per row at 100 patterns; benchmarks/README.md). The one block of
        :meth:`~logosp.grouping.row_block.RowBlock.of_graph` stores them in the graph's
        dtype, as the single process returns them.
        """
        Vb = self.basis.pop(V)
        S = np.asarray(S, dtype=np.float32)
        m = S.shape[0]
        X = np.empty((self.n, S.shape[1]), dtype=self.ritz_dtype)
        for a, b in chunks(self.n):
            X[a:b] = Vb[a:b, :m] @ S
        self.basis[out] = X

    def sq_coeffs(self, w: Basis, v: Basis) -> np.ndarray:
        """Partial ``[Y^T w (n_comp x c); (v_j^T w_j)_j (1 x c)]`` of two c-column blocks
        (the three-term Lanczos of the spectrum count)."""
        W, Vv = self.basis[w], self.basis[v]
        a = np.einsum("ij,ij->j", Vv, W, dtype=np.float64)[None, :]
        return np.concatenate([self.null_coeffs(w), a])

    def sq_update(self, w: Basis, v: Basis, vprev: Basis, C, a, b) -> np.ndarray:
        """``w -= Y C + v diag(a) + vprev diag(b)``; partial squared column norms of ``w``."""
        self.null_subtract(w, C)
        W = self.basis[w]
        W -= self.basis[v] * np.asarray(a, dtype=W.dtype)[None, :]
        if vprev in self.basis:
            W -= self.basis[vprev] * np.asarray(b, dtype=W.dtype)[None, :]
        return np.einsum("ij,ij->j", W, W, dtype=np.float64)

    def sq_shift(self, w: Basis, v: Basis, vprev: Basis, beta) -> None:
        """``vprev = v``; ``v = w diag(1 / beta)``; ``w`` dropped."""
        self.basis[vprev] = self.basis.pop(v)
        W = self.basis.pop(w)
        W *= (1.0 / np.asarray(beta, dtype=np.float64)).astype(W.dtype)[None, :]
        self.basis[v] = W

    # -- a warm start: the caller's block, read where its rows were given, moved to their
    # owners (each row once), then turned into the filtered Lanczos's start -----------------
    def init_load(self, parts: list) -> int:
        """Keep this block's share of a warm-start block (the rows it was given to read,
        before they go to the blocks that own them: :meth:`init_request_send`).

        Parameters
        ----------
        parts : list of (row_offset, ndarray of shape (rows, k), float64)
            Consecutive input rows ``row_offset:row_offset + rows`` each.

        Returns
        -------
        int
            Rows kept.
        """
        self._init_parts = [(int(o), np.asarray(a)) for o, a in parts]
        return sum(a.shape[0] for _, a in self._init_parts)

    def init_request_send(self, ranges: np.ndarray) -> list:
        """Ask the blocks that read the warm block's rows for those of own rows.

        ``ranges``: (n_parts, 3) int64 ``(block, start, stop)`` of every part given to
        :meth:`init_load`, sorted by ``start`` and covering all input rows. Returns, per
        block, the input row numbers of own rows it holds (sorted; None: none)."""
        ranges = np.asarray(ranges, dtype=np.int64)
        part = np.searchsorted(ranges[:, 1], self.orig, side="right") - 1
        holder = ranges[part, 0]
        self._init_holder = holder
        out = [None] * self.n_blocks
        for j in np.unique(holder):
            out[int(j)] = self.orig[holder == j]
        return self._account("eigensolver", out)

    def init_request_recv(self, payloads: list) -> None:
        """Keep the row numbers each block asked this one for (in sender order)."""
        self._init_asked = payloads

    def init_reply_send(self) -> list:
        """The warm block's rows each block asked for, in the order asked; the parts read
        are let go."""
        out = [None] * self.n_blocks
        parts = self._init_parts
        starts = np.array([o for o, _ in parts], dtype=np.int64)
        for j, ids in enumerate(self._init_asked):
            if ids is None:
                continue
            k = parts[0][1].shape[1]
            rows = np.empty((ids.size, k), dtype=np.float64)
            which = np.searchsorted(starts, ids, side="right") - 1
            for p in np.unique(which):
                at = which == p
                o, a = parts[int(p)]
                rows[at] = a[ids[at] - o]
            out[j] = rows
        self._init_parts = self._init_asked = None
        return self._account("eigensolver", out)

    def init_reply_recv(self, name: Basis, k: int, payloads: list) -> int:
        """Own rows of the warm block (``k`` columns), as basis block ``name`` (the blocks'
        dtype); returns the rows."""
        X = np.empty((self.n, int(k)), dtype=self.dtype)
        for j, p in enumerate(payloads):
            if p is not None:
                X[self._init_holder == j] = p
        self._init_holder = None
        self.basis[name] = X
        return self.n

    def warm_start_columns(self, name: Basis, out: Basis, seed: int) -> None:
        """``out`` (n x 2): the column sum of basis block ``name`` and a uniform random
        column in [-1, 1) (the filtered Lanczos's start, mixed by the caller as the single
        process mixes ARPACK's: :data:`~logosp.grouping.eigensolvers.WARM_NOISE`)."""
        X = self.basis[name]
        r = (2.0 * hash_uniform(self.orig, 1, seed) - 1.0).astype(self.dtype)
        self.basis[out] = np.concatenate([X.sum(axis=1, keepdims=True).astype(self.dtype),
                                          r], axis=1)

    def basis_rows(self, name: Basis):
        """(orig, own rows of basis block ``name`` in the blocks' dtype): a block gathered in
        input order by the caller (the eigenvectors, when asked for)."""
        return self.orig, self.basis[name].astype(self.dtype, copy=False)

    def between_components(self, name: Basis, Q: np.ndarray) -> None:
        """Basis block of the between-component patterns ``Y Q`` (``Y`` the null space
        columns, one per component; ``Q`` (n_comp, n_comp - 1))."""
        self.basis[name] = (self.ynull[:, None] * np.asarray(Q)[self.comp]).astype(self.dtype)
