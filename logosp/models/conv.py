"""Sparse 3D convolutions in pure torch: submanifold, strided and transposed.

Each convolution is a gather, one matrix product and (for the pair-wise algorithm) a scatter,
driven by a kernel map that the :class:`~logosp.models.sparse.CoordinateManager` computes once
per (input stride, output stride, kernel size, dilation) and caches.

Two algorithms compute the same result (up to float rounding):

``"pairs"``
    For each kernel tap, ``out[o] += x[i] @ W[k]`` over the existing pairs only: one
    ``index_select`` of all taps' pairs, one GEMM per tap into one buffer, one accumulating
    scatter (CPU adds serially, in tap order; on CUDA each tap is scattered on its own, whose
    indices never collide: deterministic on both). The centre tap of a submanifold kernel is a plain
    GEMM. Measured fastest for every layer of Res16FPN18 but the stem on a real ScanNet scan
    (kernel maps there are 23-57 % full); see ``benchmarks/sparseconv.py`` and
    ``benchmarks/train_step.py``.
``"gather"``
    ``out = gather(x, out_in).reshape(n_out, K*C_in) @ W.reshape(K*C_in, C_out)``: an
    im2col-style gather over the dense (n_out, K) neighbour table (absent neighbours read a
    zero row), a block of rows at a time, each block one GEMM; the input gradient uses the
    reverse table the same way, so there is no scatter at all. It multiplies the zero rows of
    absent neighbours too, which pays off for narrow inputs: the stem's 3 channels. On a dense
    lookup the table's blocks are looked up as they are needed, and the pair lists are never
    built.

``"auto"`` (default) runs the gather algorithm for CPU layers of at most 4 input channels and
the pairs for every other layer (:func:`resolve_algorithm`).

In a training step on CPU, either algorithm keeps its forward's gathered rows for the weight
gradient when they are at most ``_SAVED_ELEMENTS`` values (128 MiB of float32 a layer: every
layer of one ScanNet scan), so the backward does not gather them again; a larger batch's
layers gather again. The gradients are the same bit for bit either way.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from logosp.exceptions import InputError
from logosp.models.backend import spconv_conv
from logosp.models.sparse import SparseTensor, _KernelMap

__all__ = ["SparseBatchNorm", "SparseConv3d", "SparseLinear", "SparseReLU"]

_ALGORITHMS = ("auto", "pairs", "gather")
#: What runs a convolution (:mod:`logosp.models.backend`); ``auto`` is resolved before.
_BACKENDS = ("torch", "spconv")


#: Values one block of the gather algorithm's columns may hold: 16 MiB of float32, so the
#: columns of a whole scan (the stem's 125 taps x 3 channels a voxel) are never one buffer.
_GATHER_ELEMENTS = 1 << 22


def _column_step(K: int, c_in: int) -> int:
    """Output rows in one block of :func:`_column_blocks` (at most ``_GATHER_ELEMENTS``
    gathered values)."""
    return max(1, _GATHER_ELEMENTS // (K * c_in))


def _column_blocks(x: torch.Tensor, rows, n: int, K: int, into: torch.Tensor | None = None):
    """``(start, stop, cols)`` for blocks of the ``n`` output rows: ``cols`` is the
    (stop - start, K * C_in) im2col block ``concat_k(x_z[rows(r)[k]])``.

    ``rows(start, stop)`` gives the (stop - start, K) neighbour rows of a block (``x.shape[0]``
    for an absent neighbour, which reads the zero row ``x_z`` appends); a block holds at most
    ``_GATHER_ELEMENTS`` values. With ``into`` (n, K * C_in), each block is gathered into its
    rows of it (and ``cols`` is that view).
    """
    c_in = x.shape[1]
    xz = torch.cat([x, x.new_zeros(1, c_in)], 0)
    step = _column_step(K, c_in)
    for a in range(0, n, step):
        b = min(n, a + step)
        idx = rows(a, b).reshape(-1)
        if into is None:
            yield a, b, xz.index_select(0, idx).view(b - a, K * c_in)
        else:
            cols = into[a:b]
            torch.index_select(xz, 0, idx, out=cols.view(-1, c_in))
            yield a, b, cols


def _gathered_mm(x: torch.Tensor, rows, n: int, w: torch.Tensor, into=None) -> torch.Tensor:
    """``out[r] = concat_k(x_z[rows(r)[k]]) @ w`` for ``r < n`` (:func:`_column_blocks`);
    ``w`` is (K * C_in, C_out); ``into``: where the columns are gathered (kept)."""
    out = x.new_empty(n, w.shape[1])
    for a, b, cols in _column_blocks(x, rows, n, w.shape[0] // x.shape[1], into):
        torch.mm(cols, w, out=out[a:b])
    return out


class _GatherConv(torch.autograd.Function):
    """out = gather(x, fwd).flatten @ W; grad_x = gather(grad_out, bwd).flatten @ W^T.

    ``fwd(start, stop)`` / ``bwd(start, stop)`` give blocks of the forward and reverse
    neighbour tables (:meth:`~logosp.models.sparse._KernelMap.rows`,
    :meth:`~logosp.models.sparse._KernelMap.reverse_rows`); the columns are gathered a block
    at a time (``_GATHER_ELEMENTS``) and the weight gradient adds the blocks' products in
    block order (deterministic). ``keep``: the forward gathers the columns into one
    (n_out, K * C_in) tensor kept for the weight gradient (the caller decides: a training
    step, at most ``_SAVED_ELEMENTS``), else the backward gathers them again, block by block.
    """

    @staticmethod
    def forward(ctx, x, weight, fwd, bwd, n_out, keep):
        K, c_in, c_out = weight.shape
        kept = x.new_empty(n_out, K * c_in) if keep else None
        out = _gathered_mm(x, fwd, n_out, weight.reshape(K * c_in, c_out), kept)
        ctx.save_for_backward(x, weight, kept)
        ctx.tables = (fwd, bwd)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, weight, kept = ctx.saved_tensors
        fwd, bwd = ctx.tables
        K, c_in, c_out = weight.shape
        grad_out = grad_out.contiguous()
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            w_t = weight.transpose(1, 2).reshape(K * c_out, c_in)
            grad_x = _gathered_mm(grad_out, bwd, x.shape[0], w_t)
        if ctx.needs_input_grad[1]:
            grad_w = weight.new_zeros(K * c_in, c_out)
            if kept is None:
                blocks = _column_blocks(x, fwd, grad_out.shape[0], K)
            else:  # the forward's blocks, summed in the same order
                step = _column_step(K, c_in)
                blocks = ((a, min(a + step, kept.shape[0]), kept[a:a + step])
                          for a in range(0, kept.shape[0], step))
            for a, b, cols in blocks:
                grad_w.addmm_(cols.t(), grad_out[a:b])
            grad_w = grad_w.view(K, c_in, c_out)
        return grad_x, grad_w, None, None, None, None


#: Gathered input rows (elements) a convolution's forward may keep for its weight gradient:
#: 128 MiB of float32 a layer, so the layers of a ScanNet scan keep theirs (the stem's
#: columns are 20M values at 53k voxels) and those of a large batch gather again in the
#: backward.
_SAVED_ELEMENTS = 1 << 25

# Gathered rows (times the wider channel count) one batch of taps may hold: 32 MiB of
# float32, so the stem of a large batch (about a million pairs) gathers in a few pieces.
_BATCH_ELEMENTS = 1 << 23


def _tap_groups(taps: list, width: int) -> list:
    """Consecutive runs of ``(k, start, stop)`` taps of at most ``_BATCH_ELEMENTS / width``
    rows (a tap larger than that is a run of its own)."""
    groups, cur, rows = [], [], 0
    for t in taps:
        n = t[2] - t[1]
        if cur and (rows + n) * width > _BATCH_ELEMENTS:
            groups.append(cur)
            cur, rows = [], 0
        cur.append(t)
        rows += n
    if cur:
        groups.append(cur)
    return groups


def _sum_matrix(index: torch.Tensor, a: int, b: int, n: int, dtype, cache: dict) -> torch.Tensor:
    """The (n, b - a) 0/1 CSR matrix ``A[index[a + j], j] = 1`` (cached in ``cache``): ``A @
    rows`` adds each row ``j`` into row ``index[a + j]``. Each output row lists its columns in
    ascending ``j``, so the product adds them in row order, as a serial scatter would."""
    key = ("sum", index.data_ptr(), a, b, n, dtype)
    A = cache.get(key)
    if A is None:
        idx = index[a:b]
        crow = idx.new_zeros(n + 1)
        crow[1:] = torch.bincount(idx, minlength=n).cumsum(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
            A = torch.sparse_csr_tensor(crow, torch.argsort(idx, stable=True),
                                        torch.ones(b - a, dtype=dtype, device=idx.device), (n, b - a),
                                        check_invariants=False)
        cache[key] = A
    return A


def _scatter(target: torch.Tensor, index: torch.Tensor, a: int, rows: torch.Tensor, group: list,
             cache: dict) -> None:
    """``target[index[a + j]] += rows[j]``, deterministic on every device.

    On CPU, one product with the 0/1 CSR matrix of the indices (:func:`_sum_matrix`, built
    once per kernel map and tap run): every output row is one thread's ordered sum of its
    pairs, so the result does not depend on the thread count, and the rows are summed in
    parallel (an ``index_add_`` adds serially). 2-4x faster than ``index_add_`` on the 16- to
    64-channel layers of Res16FPN18 on one thread (``benchmarks/train_step.py``). On CUDA
    colliding rows would add atomically in any order, so each tap (whose indices are
    distinct) is added on its own.
    """
    if not target.is_cuda:
        target.addmm_(_sum_matrix(index, a, a + rows.shape[0], target.shape[0], rows.dtype, cache), rows)
        return
    for _, s, e in group:
        target.index_add_(0, index[s:e], rows[s - a:e - a])


def _pairs_product(x, weight, pair_in, pair_out, taps, identity, n_out, cache, keep=False):
    """``out[o_k] += x[i_k] @ weight[k]`` over every tap's pairs (the forward of
    :class:`_PairsConv`); with ``keep``, also the gathered rows ``x[pair_in]`` of every tap,
    one (pairs, C_in) tensor (else None)."""
    _, c_in, c_out = weight.shape
    # Start from the identity tap's product when there is one: saves a zero fill and a pass.
    out = x @ weight[identity] if identity >= 0 else x.new_zeros(n_out, c_out)
    kept = x.new_empty(pair_in.shape[0], c_in) if keep else None
    for group in _tap_groups(taps, max(c_in, c_out)):
        a, b = group[0][1], group[-1][2]
        if kept is None:
            cols = x.index_select(0, pair_in[a:b])
        else:
            cols = kept[a:b]
            torch.index_select(x, 0, pair_in[a:b], out=cols)
        prod = cols.new_empty(b - a, c_out)
        for k, s, e in group:
            torch.mm(cols[s - a:e - a], weight[k], out=prod[s - a:e - a])
        _scatter(out, pair_out, a, prod, group, cache)
    return out, kept


def _mirrored_backward(x, grad_out, weight, pair_in, pair_out, taps, identity, cache, kept,
                       need_w):
    """Both gradients of a mirrored (submanifold) map's convolution from one gather of
    ``grad_out``.

    ``grad_x`` is the forward product with ``W'_k = W_{K-1-k}^T`` (see :class:`_PairsConv`),
    which gathers ``grad_out[pair_in_k]`` for every tap ``k``. Those are tap ``m = K-1-k``'s
    ``grad_out[pair_out_m]`` in the same order, the rows its weight gradient
    ``x[pair_in_m]^T grad_out[pair_out_m]`` needs: the gather serves both. ``x[pair_in_m]``
    is the forward's ``kept`` rows, or (over the budget) one gather of ``x[pair_out_k]``.
    The same products, in the same order, as gathering each gradient's rows on its own.
    """
    K = weight.shape[0]
    c_in, c_out = weight.shape[1], weight.shape[2]
    wt = weight.flip(0).transpose(1, 2)
    grad_x = grad_out @ wt[identity]
    grad_w = span = None
    if need_w:
        grad_w = torch.zeros_like(weight)
        grad_w[identity] = x.t() @ grad_out
        span = {k: (s, e) for k, s, e in taps}
    for group in _tap_groups(taps, max(c_in, c_out)):
        a, b = group[0][1], group[-1][2]
        g = grad_out.index_select(0, pair_in[a:b])
        if need_w:
            xs = x.index_select(0, pair_out[a:b]) if kept is None else None
            for k, s, e in group:
                m = K - 1 - k
                if kept is None:
                    rows = xs[s - a:e - a]
                else:
                    rows = kept[span[m][0]:span[m][1]]
                torch.mm(rows.t(), g[s - a:e - a], out=grad_w[m])
            del xs
        prod = g.new_empty(b - a, c_in)
        for k, s, e in group:
            torch.mm(g[s - a:e - a], wt[k], out=prod[s - a:e - a])
        _scatter(grad_x, pair_out, a, prod, group, cache)
    return grad_x, grad_w


class _PairsConv(torch.autograd.Function):
    """For each tap k: out[o_k] += x[i_k] @ W[k], over the existing pairs only.

    The pairs of all taps but the identity one are gathered with one ``index_select``
    (in runs of at most ``_BATCH_ELEMENTS``), multiplied tap by tap into one buffer and
    summed into the output at once (see :func:`_scatter`); a tap whose pairs are the
    identity (the centre of a submanifold kernel) is a plain matrix product.

    ``mirrored``: the map is a submanifold map of a centred odd kernel, whose tap ``K-1-k``
    holds tap ``k``'s pairs swapped (:meth:`~logosp.models.sparse._KernelMap.from_taps`). Its
    input gradient is then the same product with the flipped, transposed weights
    (``grad_x = conv(grad_out, W'), W'_k = W_{K-1-k}^T``): the forward's gathers and sums,
    and no second sum matrix to build; its gather of ``grad_out`` also serves the weight
    gradient (:func:`_mirrored_backward`).

    ``keep``: the forward keeps its gathered rows ``x[pair_in]`` for the weight gradient
    (the caller decides: a training step, and at most ``_SAVED_ELEMENTS`` of them), so the
    backward does not gather them again.
    """

    @staticmethod
    def forward(ctx, x, weight, pair_in, pair_out, taps, identity, n_out, cache, mirrored, keep):
        out, kept = _pairs_product(x, weight, pair_in, pair_out, taps, identity, n_out, cache,
                                   keep)
        ctx.save_for_backward(x, weight, pair_in, pair_out, kept)
        ctx.taps = taps
        ctx.identity = identity
        ctx.cache = cache
        ctx.mirrored = mirrored
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, weight, pair_in, pair_out, kept = ctx.saved_tensors
        _, c_in, c_out = weight.shape
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        identity = ctx.identity
        nones = (None,) * 8
        if need_x and ctx.mirrored:
            return _mirrored_backward(x, grad_out, weight, pair_in, pair_out, ctx.taps, identity,
                                      ctx.cache, kept, need_w) + nones
        grad_x = grad_w = None
        if need_x:
            grad_x = grad_out @ weight[identity].t() if identity >= 0 else torch.zeros_like(x)
        if need_w:
            grad_w = torch.zeros_like(weight)
            if identity >= 0:
                grad_w[identity] = x.t() @ grad_out
        if not (need_w or need_x):
            return (grad_x, grad_w) + nones
        for group in _tap_groups(ctx.taps, max(c_in, c_out)):
            a, b = group[0][1], group[-1][2]
            g = grad_out.index_select(0, pair_out[a:b])
            if need_w:
                cols = kept[a:b] if kept is not None else x.index_select(0, pair_in[a:b])
                for k, s, e in group:
                    torch.mm(cols[s - a:e - a].t(), g[s - a:e - a], out=grad_w[k])
            if need_x:
                prod = g.new_empty(b - a, c_in)
                for k, s, e in group:
                    torch.mm(g[s - a:e - a], weight[k].t(), out=prod[s - a:e - a])
                _scatter(grad_x, pair_in, a, prod, group, ctx.cache)
        return (grad_x, grad_w) + nones


#: ``"auto"`` applies layers with at most this many input channels (the stem: RGB or xyz) by
#: the gather algorithm on CPU (see :func:`resolve_algorithm`).
_GATHER_MAX_CHANNELS = 4


def resolve_algorithm(algorithm: str, c_in: int, kernel_size: int, transposed: bool, device) -> str:
    """What ``"auto"`` runs for a layer: ``"gather"`` for a CPU layer of at most
    ``_GATHER_MAX_CHANNELS`` input channels and a kernel wider than 1 that is not
    transposed, else ``"pairs"``.

    With 3 input channels the stem's 125 per-tap products are (pairs x 3) @ (3 x 32): too
    narrow for a GEMM, and their (pairs x 32) products and scatter move 30 times the input.
    One gathered (voxels x 375) block times a (375 x 32) weight is one efficient GEMM, and the
    zero rows it multiplies for absent neighbours cost little at 3 channels
    (``benchmarks/train_step.py``). On CUDA every layer keeps the pairs.
    """
    if algorithm != "auto":
        return algorithm
    if (c_in <= _GATHER_MAX_CHANNELS and kernel_size > 1 and not transposed
            and torch.device(device).type == "cpu"):
        return "gather"
    return "pairs"


def sparse_conv(x: torch.Tensor, weight: torch.Tensor, km: _KernelMap, *, transposed: bool, algorithm: str):
    """Apply a kernel map to raw features (no validation; used by :class:`SparseConv3d`)."""
    # The forward's gathered rows are kept for the weight gradient only in a training step
    # on CPU (measured there; a GPU's memory is the scarcer), and only up to a budget: they
    # are up to K times the input's memory.
    train = torch.is_grad_enabled() and weight.requires_grad and not x.is_cuda
    if algorithm == "gather":
        n_out = km.n_in if transposed else km.n_out
        keep = train and n_out * weight.shape[0] * x.shape[1] <= _SAVED_ELEMENTS
        if transposed:
            return _GatherConv.apply(x, weight, km.reverse_rows, km.rows, n_out, keep)
        return _GatherConv.apply(x, weight, km.rows, km.reverse_rows, n_out, keep)
    pair_in, pair_out, taps = km.batched
    keep = train and pair_in.numel() * x.shape[1] <= _SAVED_ELEMENTS
    if transposed:
        return _PairsConv.apply(x, weight, pair_out, pair_in, taps, km.identity_tap, km.n_in, km.derived,
                                False, keep)
    return _PairsConv.apply(x, weight, pair_in, pair_out, taps, km.identity_tap, km.n_out, km.derived,
                            km.mirrored, keep)


class SparseConv3d(nn.Module):
    """3D convolution on the active sites of a :class:`SparseTensor`.

    - ``stride=1``: *submanifold* convolution, outputs on the input sites.
    - ``stride>1``: strided convolution, outputs on the parent sites at tensor stride
      ``x.stride * stride`` (``floor(c / s) * s`` of each input site, as MinkowskiEngine).
    - ``transposed=True``: the adjoint of the strided convolution with the same kernel map,
      mapping stride ``x.stride`` back to the finer stride ``x.stride // stride`` of the same
      input (a generative upsampling onto the existing fine sites).

    Equals a dense ``torch.nn.functional.conv3d`` (``padding = dilation * (k//2)`` for odd
    ``k``, ``0`` for even) read at the output sites, with inactive input sites taken as zero.

    Parameters
    ----------
    in_channels, out_channels : int
        Feature widths.
    kernel_size : int, default=3
        Kernel extent per axis; odd kernels are centred, even kernels start at the output site.
    stride : int, default=1
        1 (submanifold) or a power of two.
    dilation : int, default=1
        Tap spacing, in units of the input stride.
    bias : bool, default=False
        Add a learned bias (MinkowskiEngine's convolutions in the authors' net have none).
    transposed : bool, default=False
        Transposed (upsampling) convolution; needs ``stride > 1``.
    algorithm : {"auto", "pairs", "gather"}, default="auto"
        How the kernel map is applied (see the module notes); all give the same values up to
        float rounding. ``"auto"``: the gather algorithm for a CPU layer of at most 4 input
        channels (the stem), the pairs elsewhere (:func:`resolve_algorithm`).
    backend : {"torch", "spconv"}, default="torch"
        Who applies it: these torch algorithms, or spconv's kernels on the same kernel map
        and weight (:mod:`logosp.models.backend`; 1x1x1 kernels stay a torch GEMM). An
        attribute, so :func:`~logosp.models.backend.set_backend` can switch a built network.

    Attributes
    ----------
    weight : Parameter of shape (kernel_size**3, in_channels, out_channels)
        Tap ``(i*k + j)*k + l`` equals the dense weight ``w[:, :, i, j, l].T``.
    bias : Parameter of shape (out_channels,) or None

    Examples
    --------
    >>> import torch
    >>> c = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 2, 2, 2]])
    >>> x = SparseTensor(torch.randn(3, 4), c)
    >>> SparseConv3d(4, 8, kernel_size=3)(x).feats.shape
    torch.Size([3, 8])
    >>> SparseConv3d(4, 8, kernel_size=2, stride=2)(x).stride
    2
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        *,
        stride: int = 1,
        dilation: int = 1,
        bias: bool = False,
        transposed: bool = False,
        algorithm: str = "auto",
        backend: str = "torch",
    ):
        super().__init__()
        for name, v in (("in_channels", in_channels), ("out_channels", out_channels), ("kernel_size", kernel_size),
                        ("stride", stride), ("dilation", dilation)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InputError(f"{name}: expected a positive int for SparseConv3d, got {v!r}")
        if stride & (stride - 1):
            raise InputError(f"stride: expected 1 or a power of two for SparseConv3d, got {stride}")
        if transposed and stride == 1:
            raise InputError("transposed: a transposed SparseConv3d needs stride > 1 (stride=1 is submanifold)")
        if algorithm not in _ALGORITHMS:
            raise InputError(f"algorithm: expected one of {_ALGORITHMS} for SparseConv3d, got {algorithm!r}")
        if backend not in _BACKENDS:
            raise InputError(f"backend: expected one of {_BACKENDS} for SparseConv3d, got {backend!r}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.stride = stride
        self.dilation = dilation
        self.transposed = transposed
        self.algorithm = algorithm
        self.backend = backend
        K = kernel_size**3
        self.weight = nn.Parameter(torch.empty(K, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Uniform(-1/sqrt(n), 1/sqrt(n)) with n = K * C_in (K * C_out when transposed), as
        # MinkowskiEngine initialises the convolutions of the authors' network.
        n = self.weight.shape[0] * (self.out_channels if self.transposed else self.in_channels)
        bound = 1.0 / math.sqrt(n)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if not isinstance(x, SparseTensor):
            raise InputError(f"x: SparseConv3d expects a SparseTensor, got {type(x).__name__}")
        if x.feats.shape[1] != self.in_channels:
            raise InputError(f"x: expected {self.in_channels} channels, got {x.feats.shape[1]}")
        m = x.manager
        if self.transposed:
            if x.stride % self.stride:
                raise InputError(
                    f"x: a transposed convolution with stride {self.stride} needs an input stride divisible by it, "
                    f"got {x.stride}"
                )
            out_stride = x.stride // self.stride
            km = m.kernel_map(out_stride, x.stride, self.kernel_size, self.dilation)
        else:
            out_stride = x.stride * self.stride
            km = m.kernel_map(x.stride, out_stride, self.kernel_size, self.dilation)
        if self.backend == "spconv" and self.kernel_size > 1:
            feats = spconv_conv(x.feats, self.weight, km, kernel_size=self.kernel_size, transposed=self.transposed)
        else:
            algorithm = resolve_algorithm(self.algorithm, self.in_channels, self.kernel_size, self.transposed,
                                          x.feats.device)
            feats = sparse_conv(x.feats, self.weight, km, transposed=self.transposed, algorithm=algorithm)
        if self.bias is not None:
            feats = feats + self.bias
        return SparseTensor(feats, stride=out_stride, manager=m)

    def extra_repr(self) -> str:
        s = f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}"
        if self.dilation != 1:
            s += f", dilation={self.dilation}"
        if self.transposed:
            s += ", transposed=True"
        return s


class SparseBatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d`` over the voxels of a :class:`SparseTensor` (all scenes of the batch)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        if self.training and x.feats.shape[0] < 2:
            raise InputError(
                f"x: batch norm in training needs at least 2 active sites, got {x.feats.shape[0]} at tensor stride "
                f"{x.stride}; the batch spans less than {x.stride} voxels: batch more scenes, use larger scenes "
                "or a smaller voxel size"
            )
        return x.replace(super().forward(x.feats))


class SparseReLU(nn.Module):
    """ReLU on the features of a :class:`SparseTensor`."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu(x.feats))


class SparseLinear(nn.Linear):
    """A per-voxel linear map (a 1x1x1 convolution) on a :class:`SparseTensor`."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))
