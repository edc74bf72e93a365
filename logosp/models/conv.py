"""Sparse 3D convolutions in pure torch: submanifold, strided and transposed.

Each convolution is a gather, one matrix product and (for the pair-wise algorithm) a scatter,
driven by a kernel map that the :class:`~logosp.models.sparse.CoordinateManager` computes once
per (input stride, output stride, kernel size, dilation) and caches.

Two algorithms compute the same result:

``"pairs"`` (default)
    For each kernel tap, ``out[o] += x[i] @ W[k]`` over the existing pairs only: one
    ``index_select`` of all taps' pairs, one GEMM per tap into one buffer, one accumulating
    scatter (CPU adds serially, in tap order; on CUDA each tap is scattered on its own, whose
    indices never collide: deterministic on both). The centre tap of a submanifold kernel is a plain
    GEMM. Measured fastest for every layer of Res16FPN18 on a real ScanNet scan (kernel maps
    there are 23-57 % full); see ``benchmarks/sparseconv.py`` and ``benchmarks/train_step.py``.
``"gather"``
    ``out = gather(x, out_in).reshape(n_out, K*C_in) @ W.reshape(K*C_in, C_out)``: one
    im2col-style gather over a dense (n_out, K) neighbour table (absent neighbours read a zero
    row) and one large GEMM; the input gradient uses the reverse table the same way, so there
    is no scatter at all. It multiplies the zero rows of absent neighbours too, which pays off
    only for dense maps and wide channels.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from logosp.exceptions import InputError
from logosp.models.backend import spconv_conv
from logosp.models.sparse import SparseTensor, _KernelMap

__all__ = ["SparseBatchNorm", "SparseConv3d", "SparseLinear", "SparseReLU"]

_ALGORITHMS = ("pairs", "gather")
#: What runs a convolution (:mod:`logosp.models.backend`); ``auto`` is resolved before.
_BACKENDS = ("torch", "spconv")


class _GatherConv(torch.autograd.Function):
    """out = gather(x, fwd).flatten @ W; grad_x = gather(grad_out, bwd).flatten @ W^T."""

    @staticmethod
    def forward(ctx, x, weight, fwd, bwd):
        K, c_in, c_out = weight.shape
        xz = torch.cat([x, x.new_zeros(1, c_in)], 0)
        cols = xz[fwd].reshape(fwd.shape[0], K * c_in)
        out = cols @ weight.reshape(K * c_in, c_out)
        ctx.save_for_backward(x, weight, fwd, bwd)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, weight, fwd, bwd = ctx.saved_tensors
        K, c_in, c_out = weight.shape
        grad_out = grad_out.contiguous()
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            gz = torch.cat([grad_out, grad_out.new_zeros(1, c_out)], 0)
            gcols = gz[bwd].reshape(bwd.shape[0], K * c_out)
            grad_x = gcols @ weight.transpose(1, 2).reshape(K * c_out, c_in)
        if ctx.needs_input_grad[1]:
            # Recompute the columns instead of saving them: a gather is cheap, memory is not.
            xz = torch.cat([x, x.new_zeros(1, c_in)], 0)
            cols = xz[fwd].reshape(fwd.shape[0], K * c_in)
            grad_w = (cols.t() @ grad_out).reshape(K, c_in, c_out)
        return grad_x, grad_w, None, None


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


#: Rows narrower than this many channels are scattered with ``index_put_`` (see :func:`_scatter`).
_PUT_BELOW = 32


def _scatter(target: torch.Tensor, index: torch.Tensor, rows: torch.Tensor, group: list) -> None:
    """``target[index[j]] += rows[j]`` in row order, deterministic on every device.

    On CPU both ``index_add_`` and an accumulating ``index_put_`` under torch's deterministic
    mode add serially in row order, hence in the per-tap order: the same sums, bit for bit.
    ``index_put_`` took 0.6-0.9x the time of ``index_add_`` for rows of 8-24 channels and
    1.5-3x for 64-256 (250k rows, one thread, torch 2.13), so narrow rows take it. Without
    the mode, on several threads, it would add atomically in any order. On CUDA colliding
    rows would add atomically in any order, so there each tap (whose indices are distinct)
    is added on its own.
    """
    if not target.is_cuda:
        if rows.shape[1] >= _PUT_BELOW:
            target.index_add_(0, index, rows)
        elif torch.are_deterministic_algorithms_enabled():
            target.index_put_((index,), rows, accumulate=True)
        else:
            torch.use_deterministic_algorithms(True)
            try:
                target.index_put_((index,), rows, accumulate=True)
            finally:
                torch.use_deterministic_algorithms(False)
        return
    a = group[0][1]
    for _, s, e in group:
        target.index_add_(0, index[s - a:e - a], rows[s - a:e - a])


class _PairsConv(torch.autograd.Function):
    """For each tap k: out[o_k] += x[i_k] @ W[k], over the existing pairs only.

    The pairs of all taps but the identity one are gathered with one ``index_select``
    (in runs of at most ``_BATCH_ELEMENTS``), multiplied tap by tap into one buffer and
    scattered at once (see :func:`_scatter`); a tap whose pairs are the
    identity (the centre of a submanifold kernel) is a plain matrix product. Per tap the
    values are those of a gather, a GEMM and a scatter of that tap alone, added in tap order.
    """

    @staticmethod
    def forward(ctx, x, weight, pair_in, pair_out, taps, identity, n_out):
        _, c_in, c_out = weight.shape
        # Start from the identity tap's product when there is one: saves a zero fill and a pass.
        out = x @ weight[identity] if identity >= 0 else x.new_zeros(n_out, c_out)
        for group in _tap_groups(taps, max(c_in, c_out)):
            a, b = group[0][1], group[-1][2]
            cols = x.index_select(0, pair_in[a:b])
            prod = cols.new_empty(b - a, c_out)
            for k, s, e in group:
                torch.mm(cols[s - a:e - a], weight[k], out=prod[s - a:e - a])
            _scatter(out, pair_out[a:b], prod, group)
        ctx.save_for_backward(x, weight, pair_in, pair_out)
        ctx.taps = taps
        ctx.identity = identity
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, weight, pair_in, pair_out = ctx.saved_tensors
        _, c_in, c_out = weight.shape
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        identity = ctx.identity
        grad_x = grad_w = None
        if need_x:
            grad_x = grad_out @ weight[identity].t() if identity >= 0 else torch.zeros_like(x)
        if need_w:
            grad_w = torch.zeros_like(weight)
            if identity >= 0:
                grad_w[identity] = x.t() @ grad_out
        for group in _tap_groups(ctx.taps, max(c_in, c_out)):
            a, b = group[0][1], group[-1][2]
            g = grad_out.index_select(0, pair_out[a:b])
            if need_w:
                # Gathered again rather than saved from the forward: a gather is cheap,
                # memory is not.
                cols = x.index_select(0, pair_in[a:b])
                for k, s, e in group:
                    torch.mm(cols[s - a:e - a].t(), g[s - a:e - a], out=grad_w[k])
            if need_x:
                prod = g.new_empty(b - a, c_in)
                for k, s, e in group:
                    torch.mm(g[s - a:e - a], weight[k].t(), out=prod[s - a:e - a])
                _scatter(grad_x, pair_in[a:b], prod, group)
        return grad_x, grad_w, None, None, None, None, None


def sparse_conv(x: torch.Tensor, weight: torch.Tensor, km: _KernelMap, *, transposed: bool, algorithm: str):
    """Apply a kernel map to raw features (no validation; used by :class:`SparseConv3d`)."""
    if algorithm == "gather":
        if transposed:
            return _GatherConv.apply(x, weight, km.in_out, km.out_in)
        return _GatherConv.apply(x, weight, km.out_in, km.in_out)
    pair_in, pair_out, taps = km.batched
    if transposed:
        return _PairsConv.apply(x, weight, pair_out, pair_in, taps, km.identity_tap, km.n_in)
    return _PairsConv.apply(x, weight, pair_in, pair_out, taps, km.identity_tap, km.n_out)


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
    algorithm : {"pairs", "gather"}, default="pairs"
        How the kernel map is applied (see the module notes); both give the same values.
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
        algorithm: str = "pairs",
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
            feats = sparse_conv(x.feats, self.weight, km, transposed=self.transposed, algorithm=self.algorithm)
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
