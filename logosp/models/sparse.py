"""A sparse voxel tensor and the coordinate bookkeeping that sparse convolutions share.

A :class:`SparseTensor` holds integer voxel coordinates ``(batch, x, y, z)`` and one feature row
per voxel, at a *tensor stride* ``s``: its coordinates are multiples of ``s`` in units of the
finest voxels (MinkowskiEngine's convention, so a stride-4 voxel at ``x = 8`` covers the fine
voxels ``8..11``). Every tensor derived from the same input shares one :class:`CoordinateManager`,
which computes each stride's coordinates, hash lookups, kernel maps and interpolation weights
once and caches them: the two convolutions of a BasicBlock, and every block of a stage, reuse
one kernel map instead of rebuilding it.

Voxel hashing packs ``(batch, x, y, z)`` into one int64 key (12 bits of batch, 17 bits per
axis); lookups use a dense index grid over the bounding box when it is small enough (one gather
per query, the common case for indoor scenes at 5 cm) and ``torch.searchsorted`` on the sorted
keys otherwise (large outdoor scenes).
"""

from __future__ import annotations

import itertools
import warnings

import torch

from logosp.exceptions import InputError

__all__ = ["CoordinateManager", "SparseTensor", "kernel_offsets"]

# Key layout: batch << 51 | (x + OFF) << 34 | (y + OFF) << 17 | (z + OFF). Coordinates are
# limited to |c| < 2**15 so that a query displaced by up to 2**15 more still lands in its own
# 17-bit field: key arithmetic (key(c + d) = key(c) + key_delta(d)) then never carries.
_AXIS_BITS = 17
_OFF = 1 << 16
_MAX_ABS_COORD = 1 << 15
_MAX_BATCH = 1 << 12
_SHIFT = (2 * _AXIS_BITS + _AXIS_BITS, 2 * _AXIS_BITS, _AXIS_BITS, 0)  # batch, x, y, z
# Dense lookup grids are padded by this many cells per side, so queries up to this reach need no
# bounds check; larger reaches use the sorted-key path.
_PAD = 4
# A dense grid (int32, 4 bytes a cell) is used when it has at most this many cells, or 32 per
# voxel if that is more, and never more than _DENSE_HARD_LIMIT cells (512 MiB).
_DENSE_MAX_CELLS = 1 << 24
_DENSE_CELLS_PER_VOXEL = 32
_DENSE_HARD_LIMIT = 1 << 27


def kernel_offsets(kernel_size: int, dilation: int = 1) -> torch.Tensor:
    """Kernel offsets in units of the input stride, in the order of a dense ``conv3d`` weight.

    Odd kernels are centred (``-(k//2) .. k//2``); even kernels span ``0 .. k-1`` from the output
    site, as MinkowskiEngine does (a 2x2x2 stride-2 kernel covers exactly one parent voxel).

    Parameters
    ----------
    kernel_size : int
        Kernel extent per axis.
    dilation : int, default=1
        Spacing of the kernel taps.

    Returns
    -------
    offsets : Tensor of shape (kernel_size**3, 3), dtype int64
        Row ``(i*k + j)*k + l`` is the offset of the dense weight's tap ``[..., i, j, l]``.
    """
    lo = -(kernel_size // 2) if kernel_size % 2 == 1 else 0
    r = range(lo, lo + kernel_size)
    off = torch.tensor(list(itertools.product(r, r, r)), dtype=torch.int64)
    return off * dilation


def _pack(coords: torch.Tensor) -> torch.Tensor:
    """int64 keys of (n, 4) coordinates (batch, x, y, z); inputs already range-checked."""
    c = coords.to(torch.int64)
    return (
        (c[:, 0] << _SHIFT[0])
        | ((c[:, 1] + _OFF) << _SHIFT[1])
        | ((c[:, 2] + _OFF) << _SHIFT[2])
        | (c[:, 3] + _OFF)
    )


def _unpack(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`_pack`: (n, 4) int64 coordinates of int64 keys."""
    mask = (1 << _AXIS_BITS) - 1
    b = keys >> _SHIFT[0]
    x = ((keys >> _SHIFT[1]) & mask) - _OFF
    y = ((keys >> _SHIFT[2]) & mask) - _OFF
    z = (keys & mask) - _OFF
    return torch.stack([b, x, y, z], 1)


def _delta_keys(offsets: torch.Tensor) -> torch.Tensor:
    """Key displacement of each (k, 3) spatial offset; keys are linear in the coordinates."""
    o = offsets.to(torch.int64)
    return (o[:, 0] << _SHIFT[1]) + (o[:, 1] << _SHIFT[2]) + o[:, 2]


def _check_coords(coords: torch.Tensor, stride: int) -> torch.Tensor:
    if not isinstance(coords, torch.Tensor):
        raise InputError(f"coords: expected a torch.Tensor of shape (n_voxels, 4), got {type(coords).__name__}")
    if coords.ndim != 2 or coords.shape[1] != 4:
        raise InputError(
            f"coords: expected shape (n_voxels, 4) with columns (batch, x, y, z), got {tuple(coords.shape)}"
        )
    if coords.dtype.is_floating_point or coords.dtype == torch.bool:
        raise InputError(f"coords: expected an integer dtype, got {coords.dtype}; quantise with voxelize() first")
    coords = coords.to(torch.int64)
    if coords.shape[0] == 0:
        raise InputError("coords: no voxels; a sparse tensor needs at least one active site")
    b = coords[:, 0]
    if int(b.min()) < 0 or int(b.max()) >= _MAX_BATCH:
        raise InputError(f"coords: batch indices must lie in [0, {_MAX_BATCH}), got [{int(b.min())}, {int(b.max())}]")
    xyz = coords[:, 1:]
    if int(xyz.abs().max()) >= _MAX_ABS_COORD:
        raise InputError(
            f"coords: spatial coordinates must satisfy |c| < {_MAX_ABS_COORD} voxels, got {int(xyz.abs().max())}; "
            "centre the scene or use a larger voxel size"
        )
    if stride > 1 and bool((xyz % stride != 0).any()):
        raise InputError(f"coords: at tensor stride {stride} every coordinate must be a multiple of {stride}")
    return coords


class _Lookup:
    """Maps voxel coordinates of one stride to row indices (``-1`` where absent)."""

    def __init__(self, coords: torch.Tensor, stride: int):
        self.stride = stride
        self.n = coords.shape[0]
        self.device = coords.device
        grid = coords[:, 1:] // stride
        lo = grid.min(0).values - _PAD
        hi = grid.max(0).values + _PAD
        dims = (hi - lo + 1).tolist()
        n_batch = int(coords[:, 0].max()) + 1
        cells = n_batch * dims[0] * dims[1] * dims[2]
        self.dense = cells <= min(_DENSE_HARD_LIMIT, max(_DENSE_MAX_CELLS, _DENSE_CELLS_PER_VOXEL * self.n))
        if self.dense:
            self.lo = lo
            self.dims = dims
            # Flat index is linear in (b, gx, gy, gz): a spatial offset adds a constant.
            self.mult = torch.tensor(
                [dims[0] * dims[1] * dims[2], dims[1] * dims[2], dims[2], 1], dtype=torch.int64, device=self.device
            )
            flat = self._flat(coords)
            self.table = torch.full((cells,), -1, dtype=torch.int32, device=self.device)
            self.table[flat] = torch.arange(self.n, dtype=torch.int32, device=self.device)
        else:
            keys = _pack(coords)
            self.keys, self.order = torch.sort(keys)

    def _flat(self, coords: torch.Tensor) -> torch.Tensor:
        g = coords[:, 1:] // self.stride - self.lo
        return coords[:, 0] * self.mult[0] + (g * self.mult[1:]).sum(1)

    def find(self, coords: torch.Tensor) -> torch.Tensor:
        """Row index of each (n, 4) coordinate at this stride, -1 where absent or off-grid."""
        return self.find_offsets(coords, torch.zeros((1, 3), dtype=torch.int64, device=coords.device))[:, 0]

    def fast_flat(self, base: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor | None:
        """Flat grid index of each base row when every ``base + offsets[k]`` falls inside the
        padded dense grid (then row ``table[flat + dflat[k]]`` needs no bounds check), else
        None (sorted keys, or a large reach / off-grid base)."""
        if not self.dense:
            return None
        reach = int(offsets.abs().max()) // self.stride if offsets.numel() else 0
        g = base[:, 1:] // self.stride - self.lo
        dims = torch.tensor(self.dims, dtype=torch.int64, device=base.device)
        if reach > _PAD or not bool(((g >= reach) & (g < dims - reach)).all()):
            return None
        return base[:, 0] * self.mult[0] + (g * self.mult[1:]).sum(1)

    def find_offsets(self, base: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """Row index of ``base[i] + offsets[k]`` for all pairs, shape (n_base, n_offsets).

        ``offsets`` are spatial displacements in finest-voxel units (multiples of the stride
        for hits to be possible).
        """
        reach = int(offsets.abs().max()) // self.stride if offsets.numel() else 0
        if self.dense:
            g = base[:, 1:] // self.stride - self.lo
            dims = torch.tensor(self.dims, dtype=torch.int64, device=base.device)
            inside = ((g >= reach) & (g < dims - reach)).all(1)
            if reach <= _PAD and bool(inside.all()):
                flat = base[:, 0] * self.mult[0] + (g * self.mult[1:]).sum(1)
                dflat = ((offsets // self.stride) * self.mult[1:]).sum(1)
                q = flat[:, None] + dflat[None, :]
                # index_select: the same gather as table[q], 2-3x faster on CPU here.
                return self.table.index_select(0, q.view(-1)).view(q.shape).long()
            # Rare path: large reach or off-grid bases; check bounds per query.
            q = g[:, None, :] + (offsets // self.stride)[None, :, :]
            ok = ((q >= 0) & (q < dims)).all(2)
            flat = base[:, 0, None] * self.mult[0] + (q * self.mult[1:]).sum(2)
            out = torch.full(flat.shape, -1, dtype=torch.int64, device=base.device)
            out[ok] = self.table[flat[ok]].long()
            return out
        q = _pack(base)[:, None] + _delta_keys(offsets)[None, :]
        pos = torch.searchsorted(self.keys, q).clamp_(max=self.n - 1)
        hit = self.keys[pos] == q
        return torch.where(hit, self.order[pos], torch.full_like(pos, -1))


class _KernelMap:
    """The pairs of one convolution between two strides.

    ``pair_in``/``pair_out`` list every (input row, output row) pair, grouped by kernel tap
    (``pair_splits[k]`` pairs for tap ``k``, outputs ascending within a tap). A map built on a
    dense lookup (:meth:`from_taps`) computes them on first use, so a layer that reads its
    inputs through :meth:`rows` (the ``"gather"`` algorithm) never builds them. The dense
    neighbour tables of the ``"gather"`` algorithm: ``out_in[o, k]`` is the input row feeding
    output ``o`` through tap ``k`` (or ``n_in``, a zero row, when absent) and ``in_out[i, k]``
    the output row that input ``i`` feeds (or ``n_out``); :meth:`rows` and
    :meth:`reverse_rows` give blocks of them. ``identity_tap`` is the tap that maps every row
    to itself (the centre of a submanifold kernel: a plain GEMM, no gather or scatter), or -1.
    """

    def __init__(self, pair_in: torch.Tensor | None, pair_out: torch.Tensor | None, pair_splits: list | None,
                 n_in: int, n_out: int, identity_tap: int = -1):
        self.n_in = n_in
        self.n_out = n_out
        self.identity_tap = identity_tap
        self._pairs = None if pair_in is None else (pair_in, pair_out, list(pair_splits))
        # (lookup table, flat index of each output, flat displacement of each tap, mirrored):
        # what a dense-lookup map computes its pairs and table rows from.
        self._source = None
        self._filled = None
        self._out_in = self._in_out = None
        self._batched = None
        #: Tables other backends derive from this map (e.g. spconv's indice pairs), by name.
        self.derived: dict = {}

    @property
    def pair_in(self) -> torch.Tensor:
        return self._pair_lists()[0]

    @property
    def pair_out(self) -> torch.Tensor:
        return self._pair_lists()[1]

    @property
    def pair_splits(self) -> list:
        return self._pair_lists()[2]

    @property
    def n_pairs(self) -> int:
        return int(self.pair_in.numel())

    def _pair_lists(self) -> tuple:
        if self._pairs is None:
            self._pairs = self._pairs_from_source()
        return self._pairs

    @property
    def mirrored(self) -> bool:
        """Whether tap ``K-1-k`` holds tap ``k``'s pairs swapped, in the same order (a
        submanifold map of a centred odd kernel built by :meth:`from_taps`)."""
        return self._source is not None and self._source[3]

    def rows(self, start: int, stop: int) -> torch.Tensor:
        """``out_in[start:stop]``: (stop - start, K) input rows of outputs ``start..stop-1``,
        ``n_in`` where absent. From the dense lookup when the map has one (no pairs, no
        whole table: one gather of the block's queries), else sliced from :attr:`out_in`."""
        if self._source is None:
            return self.out_in[start:stop]
        table, flat, dflat, _ = self._source
        if self._filled is None:
            # The lookup grid with absent cells reading n_in, made once: cheaper than
            # replacing the -1 of every K-times-larger block of rows.
            self._filled = torch.where(table >= 0, table, torch.full_like(table, self.n_in))
        q = flat[start:stop, None] + dflat[None, :]
        return self._filled.index_select(0, q.view(-1)).view(q.shape)

    def reverse_rows(self, start: int, stop: int) -> torch.Tensor:
        """``in_out[start:stop]``: (stop - start, K) output rows fed by inputs
        ``start..stop-1``, ``n_out`` where absent. A submanifold map with a centred odd kernel
        is its own mirror (input ``i`` feeds output ``o`` through tap ``k`` exactly when ``o``
        reads ``i`` through tap ``K - 1 - k``), so its rows are :meth:`rows` reversed."""
        if self.mirrored:
            return self.rows(start, stop).flip(1)
        return self.in_out[start:stop]

    @classmethod
    def from_table(cls, table: torch.Tensor, n_in: int, n_out: int) -> _KernelMap:
        """From a (n_out, K) table of input rows (-1 where absent)."""
        K = table.shape[1]
        # Non-zeros of the transposed mask come tap-major with outputs ascending: the pair
        # lists need no sort.
        k_idx, o_idx = (table >= 0).t().nonzero(as_tuple=True)
        splits = torch.bincount(k_idx, minlength=K).tolist()
        identity = -1
        if n_in == n_out:
            ar = torch.arange(n_in, device=table.device)
            for k in range(K):
                if splits[k] == n_in and bool((table[:, k] == ar).all()):
                    identity = k
                    break
        return cls(table[o_idx, k_idx], o_idx, splits, n_in, n_out, identity)

    @classmethod
    def from_taps(cls, lookup: _Lookup, flat: torch.Tensor, offsets: torch.Tensor, n_in: int, n_out: int,
                  identity_tap: int) -> _KernelMap:
        """A map on a dense lookup (``flat`` from :meth:`_Lookup.fast_flat`), its pairs built
        on first use tap by tap: one gather of n_out int32 rows a tap instead of an (n_out, K)
        int64 table, the same pairs in the same order as :meth:`from_table`.
        ``identity_tap`` is known from the strides (the zero offset between equal strides)
        and is not looked up.

        A submanifold map (identity tap at the centre of an odd kernel) looks up half the
        taps: tap ``K-1-k`` is offset ``-d`` of tap ``k``, whose pairs are tap ``k``'s swapped;
        and they are already sorted by output, since rows are sorted by key and
        ``key(c + d) = key(c) + const`` is increasing in ``c``.
        """
        dflat = ((offsets // lookup.stride) * lookup.mult[1:]).sum(1)
        K = dflat.shape[0]
        km = cls(None, None, None, n_in, n_out, identity_tap)
        mirrored = identity_tap == K // 2 and K % 2 == 1 and n_in == n_out
        km._source = (lookup.table, flat, dflat, mirrored)
        return km

    def _pairs_from_source(self) -> tuple:
        """The pair lists of a :meth:`from_taps` map."""
        table, flat, dflat_t, mirrored = self._source
        dflat = dflat_t.tolist()
        K, n_out, identity_tap = len(dflat), self.n_out, self.identity_tap
        ins, outs, splits = [], [], []
        for k, d in enumerate(dflat):
            if mirrored and k > identity_tap:
                ins.append(outs[K - 1 - k])
                outs.append(ins[K - 1 - k])
                splits.append(splits[K - 1 - k])
                continue
            if k == identity_tap:
                rows = torch.arange(n_out, device=flat.device)
                ins.append(rows)
                outs.append(rows)
                splits.append(n_out)
                continue
            # index_select: the same gathers as table[flat + d] and idx[o], 2-3x faster on CPU.
            idx = table.index_select(0, flat + d)
            o = torch.nonzero(idx >= 0).squeeze(1)
            ins.append(idx.index_select(0, o).long())
            outs.append(o)
            splits.append(int(o.numel()))
        return torch.cat(ins), torch.cat(outs), splits

    @property
    def _table(self) -> torch.Tensor:
        """The (n_out, K) table of input rows, -1 where absent (rebuilt from the pairs)."""
        K = len(self.pair_splits)
        dev = self.pair_in.device
        tap = torch.repeat_interleave(torch.arange(K, device=dev), torch.tensor(self.pair_splits, device=dev))
        table = torch.full((self.n_out, K), -1, dtype=torch.int64, device=dev)
        table[self.pair_out, tap] = self.pair_in
        return table

    @property
    def batched(self) -> tuple[torch.Tensor, torch.Tensor, list[tuple[int, int, int]]]:
        """The pairs of every tap but the identity one, for one gather and one scatter.

        Returns ``(pair_in, pair_out, taps)``: the pair lists without the identity tap's
        segment and, per non-empty tap, ``(k, start, stop)`` rows of them. Tap-major order is
        kept, so one ``index_add_`` over all of them adds into each row in the order the
        per-tap loop did.
        """
        if self._batched is None:
            bounds = [0]
            for c in self.pair_splits:
                bounds.append(bounds[-1] + c)
            pi, po = self.pair_in, self.pair_out
            if self.identity_tap >= 0:
                a, b = bounds[self.identity_tap], bounds[self.identity_tap + 1]
                pi, po = torch.cat([pi[:a], pi[b:]]), torch.cat([po[:a], po[b:]])
            taps, start = [], 0
            for k, c in enumerate(self.pair_splits):
                if k != self.identity_tap and c:
                    taps.append((k, start, start + c))
                    start += c
            self._batched = (pi, po, taps)
        return self._batched

    @property
    def out_in(self) -> torch.Tensor:
        if self._out_in is None:
            t = self._table
            self._out_in = torch.where(t >= 0, t, torch.full_like(t, self.n_in))
        return self._out_in

    @property
    def in_out(self) -> torch.Tensor:
        if self._in_out is None:
            K = len(self.pair_splits)
            dev = self.pair_in.device
            in_out = torch.full((self.n_in, K), self.n_out, dtype=torch.int64, device=dev)
            k_idx = torch.repeat_interleave(torch.arange(K, device=dev), torch.tensor(self.pair_splits, device=dev))
            in_out[self.pair_in, k_idx] = self.pair_out
            self._in_out = in_out
        return self._in_out


class CoordinateManager:
    """Coordinates, lookups and kernel maps of one input, cached per stride.

    Created by :class:`SparseTensor` from the stride-1 coordinates; every tensor derived by
    convolutions, norms or activations shares it. Not meant to be built directly.
    """

    def __init__(self, coords: torch.Tensor):
        self.device = coords.device
        self._coords = {1: coords}
        self._lookups: dict[int, _Lookup] = {}
        self._kernel_maps: dict[tuple, _KernelMap] = {}
        self._interp: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def coords(self, stride: int) -> torch.Tensor:
        """Coordinates at ``stride`` (computed from the finest ones on first use)."""
        if stride not in self._coords:
            if stride < 1 or stride & (stride - 1):
                raise InputError(f"stride: expected a power of two, got {stride}")
            fine = self._coords[1]
            c = fine.clone()
            c[:, 1:] = torch.div(c[:, 1:], stride, rounding_mode="floor") * stride
            # Unique keys in sorted order: a deterministic, batch-major layout.
            self._coords[stride] = _unpack(torch.unique(_pack(c)))
        return self._coords[stride]

    def lookup(self, stride: int) -> _Lookup:
        if stride not in self._lookups:
            self._lookups[stride] = _Lookup(self.coords(stride), stride)
        return self._lookups[stride]

    def kernel_map(self, in_stride: int, out_stride: int, kernel_size: int, dilation: int) -> _KernelMap:
        """Kernel map of a convolution from ``in_stride`` to ``out_stride >= in_stride``."""
        key = (in_stride, out_stride, kernel_size, dilation)
        km = self._kernel_maps.get(key)
        if km is None:
            out_coords = self.coords(out_stride)
            offsets = kernel_offsets(kernel_size, dilation).to(self.device) * in_stride
            lookup = self.lookup(in_stride)
            n_in, n_out = self.coords(in_stride).shape[0], out_coords.shape[0]
            flat = lookup.fast_flat(out_coords, offsets)
            if flat is None:
                km = _KernelMap.from_table(lookup.find_offsets(out_coords, offsets), n_in, n_out)
            else:
                # Between equal strides the zero offset maps every site to itself.
                zero = (offsets == 0).all(1).nonzero().flatten().tolist()
                identity = zero[0] if in_stride == out_stride and zero else -1
                km = _KernelMap.from_taps(lookup, flat, offsets, n_in, n_out, identity)
            self._kernel_maps[key] = km
        return km

    def interpolation(self, from_stride: int, to_stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """Trilinear weights from the voxel centres of ``from_stride`` to those of ``to_stride``.

        Returns ``(index, weight)`` of shape (n_to, 8): the eight coarse voxels around each fine
        voxel's centre, in corner order ``(dx, dy, dz)`` lexicographic (index ``-1`` and weight
        0 where absent), with weights renormalised over the voxels that exist. A fine voxel's own
        parent always exists and has weight >= 1/8, so every row sums to one.
        """
        key = (from_stride, to_stride)
        if key not in self._interp:
            fine = self.coords(to_stride)
            s, t = from_stride, to_stride
            # Centres: fine voxel c covers [c, c + t), coarse voxel C covers [C, C + s); u is the
            # fine centre in coarse-grid units, shifted so that integers are coarse centres.
            u = (fine[:, 1:].to(torch.float32) + 0.5 * t) / s - 0.5
            lower = torch.floor(u)
            frac = u - lower
            base = fine.clone()
            base[:, 1:] = lower.to(torch.int64) * s
            corners = torch.tensor(list(itertools.product((0, 1), repeat=3)), dtype=torch.int64, device=self.device)
            idx = self.lookup(s).find_offsets(base, corners * s)  # (n, 8)
            w = torch.where(corners[None].bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(2)
            w = w * (idx >= 0)  # w >= 0: the same zeros as a where(), one pass fewer
            w = w / w.sum(1, keepdim=True)
            self._interp[key] = (idx, w)
        return self._interp[key]

    def upsampling_matrix(self, strides: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """Sparse matrices that interpolate several strides at once onto the stride-1 voxels.

        ``S`` (CSR, shape (n_1, sum of n_s)) holds each level's trilinear weights side by side,
        so ``S @ cat(F_s)`` sums the interpolations of every level's features ``F_s``. Returns
        ``(S, S_coo)``: the same matrix in coalesced COO form, whose transpose product is the
        backward pass without building a transposed copy.
        """
        key = ("upsample", tuple(strides))
        if key not in self._interp:
            idx_parts, keep_parts, w_parts = [], [], []
            col0 = 0
            for st in strides:
                idx, w = self.interpolation(st)
                keep_parts.append(idx >= 0)
                idx_parts.append(idx + col0)  # absent corners are dropped below
                w_parts.append(w)
                col0 += self.coords(st).shape[0]
            idx = torch.cat(idx_parts, 1)
            keep = torch.cat(keep_parts, 1)
            n, width = idx.shape
            # Corners come in lexicographic order and coarse voxels are sorted the same way, so
            # each row's columns are strictly increasing: a valid coalesced layout as is. One
            # nonzero() for the three compactions (a boolean index runs one each).
            pos = keep.view(-1).nonzero().squeeze(1)
            rows = torch.div(pos, width, rounding_mode="floor")
            cols = idx.view(-1)[pos]
            vals = torch.cat(w_parts, 1).view(-1)[pos]
            crow = torch.zeros(n + 1, dtype=torch.int64, device=self.device)
            crow[1:] = keep.sum(1).cumsum(0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
                S = torch.sparse_csr_tensor(crow, cols, vals, (n, col0), check_invariants=False)
                S_coo = torch.sparse_coo_tensor(
                    torch.stack([rows, cols]), vals, (n, col0), is_coalesced=True, check_invariants=False
                )
            self._interp[key] = (S, S_coo)
        return self._interp[key]


class SparseTensor:
    """Features on the active sites of a voxel grid.

    Parameters
    ----------
    feats : Tensor of shape (n_voxels, n_channels), floating dtype
        One feature row per active voxel.
    coords : Tensor of shape (n_voxels, 4), integer dtype
        ``(batch, x, y, z)`` in finest-voxel units, unique rows, ``|x|, |y|, |z| < 32768``,
        batch indices in ``[0, 4096)``. Only needed for a new input (stride 1); derived tensors
        reuse their parent's coordinates.
    stride : int, default=1
        Tensor stride (a power of two); coordinates are multiples of it.

    Attributes
    ----------
    coords : Tensor of shape (n_voxels, 4), dtype int64
    feats : Tensor of shape (n_voxels, n_channels)
    stride : int
    manager : CoordinateManager
        Shared by every tensor derived from the same input.

    Examples
    --------
    >>> import torch
    >>> c = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 5, 5, 5]])
    >>> x = SparseTensor(torch.ones(3, 2), c)
    >>> x.feats.shape, x.stride
    (torch.Size([3, 2]), 1)
    """

    __slots__ = ("feats", "manager", "stride")

    def __init__(self, feats: torch.Tensor, coords: torch.Tensor | None = None, stride: int = 1, *, manager=None):
        if manager is None:
            if stride != 1:
                raise InputError(f"stride: a new sparse tensor starts at stride 1, got {stride}")
            coords = _check_coords(coords, stride)
            if coords.device != getattr(feats, "device", coords.device):
                raise InputError(f"coords and feats: on different devices ({coords.device} vs {feats.device})")
            if int(torch.unique(_pack(coords)).numel()) != coords.shape[0]:
                raise InputError("coords: rows must be unique; average duplicate points with voxelize() first")
            manager = CoordinateManager(coords)
        if not isinstance(feats, torch.Tensor) or feats.ndim != 2 or not feats.dtype.is_floating_point:
            raise InputError(
                "feats: expected a floating tensor of shape (n_voxels, n_channels), got "
                f"{getattr(feats, 'dtype', type(feats).__name__)} {tuple(getattr(feats, 'shape', ()))}"
            )
        n = manager.coords(stride).shape[0]
        if feats.shape[0] != n:
            raise InputError(f"feats: expected {n} rows, one per voxel at stride {stride}, got {feats.shape[0]}")
        self.feats = feats
        self.stride = stride
        self.manager = manager

    @property
    def coords(self) -> torch.Tensor:
        return self.manager.coords(self.stride)

    @property
    def batch_size(self) -> int:
        return int(self.manager.coords(1)[:, 0].max()) + 1

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        """A tensor on the same sites with new features (e.g. after a norm or activation)."""
        return SparseTensor(feats, stride=self.stride, manager=self.manager)

    def __repr__(self) -> str:
        return f"SparseTensor(n_voxels={self.feats.shape[0]}, n_channels={self.feats.shape[1]}, stride={self.stride})"
