"""Res16FPN18: the sparse residual FPN that LogoSP distils DINOv2 features into.

The authors' network (``models/fpn.py`` of their code, MinkowskiEngine), rebuilt on
:mod:`logosp.models.conv`:

- stem: submanifold conv, kernel 5, ``in_channels -> 32``, BN, ReLU (stride 1);
- four stages, each a 2x2x2 stride-2 conv (same width), BN, ReLU, then two BasicBlocks
  (3x3x3 submanifold conv, BN, ReLU, conv, BN, + shortcut, ReLU; a 1x1 conv + BN shortcut
  where the width changes) with planes 32 / 64 / 128 / 256 at strides 2 / 4 / 8 / 16;
- each stage's output mapped to 128 channels by a bias-free linear layer, upsampled to the
  finest voxels by trilinear interpolation and summed (the stem's stride-1 output is not part of
  the sum, as in the authors' net);
- a linear head 128 -> 384 (the DINOv2 ViT-S/14 width).

One difference, by design: MinkowskiEngine interpolates every level at the input points'
continuous coordinates; here every level is interpolated at the centres of the stride-1 voxels
and points read their voxel's row (:meth:`Voxelization.to_points`), so the head runs once per
voxel instead of once per point. Points that share a 5 cm voxel get the same feature.
"""

from __future__ import annotations

import torch
from torch import nn

from logosp.exceptions import InputError
from logosp.models.conv import SparseBatchNorm, SparseConv3d, SparseReLU
from logosp.models.sparse import SparseTensor

__all__ = ["BasicBlock", "Res16FPN18"]


class _Upsample(torch.autograd.Function):
    """Sparse interpolation ``S @ G`` (CSR); the backward multiplies by the COO transpose."""

    @staticmethod
    def forward(ctx, G, S, S_coo):
        ctx.S_coo = S_coo
        return S @ G

    @staticmethod
    def backward(ctx, grad):
        return torch.sparse.mm(ctx.S_coo.t(), grad.contiguous()), None, None


class BasicBlock(nn.Module):
    """Residual block of two 3x3x3 submanifold convolutions (MinkowskiEngine's BasicBlock)."""

    def __init__(self, inplanes: int, planes: int, *, bn_momentum: float = 0.1, shortcut_bn_momentum: float = 0.02,
                 algorithm: str = "auto"):
        super().__init__()
        self.conv1 = SparseConv3d(inplanes, planes, 3, algorithm=algorithm)
        self.norm1 = SparseBatchNorm(planes, momentum=bn_momentum)
        self.conv2 = SparseConv3d(planes, planes, 3, algorithm=algorithm)
        self.norm2 = SparseBatchNorm(planes, momentum=bn_momentum)
        self.relu = SparseReLU()
        self.downsample = None
        if inplanes != planes:
            self.downsample = nn.Sequential(
                SparseConv3d(inplanes, planes, 1, algorithm=algorithm),
                SparseBatchNorm(planes, momentum=shortcut_bn_momentum),
            )

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        res = x if self.downsample is None else self.downsample(x)
        return x.replace(torch.relu(out.feats + res.feats))


class Res16FPN18(nn.Module):
    """The authors' Res16FPN18 on pure-torch sparse convolutions.

    Parameters
    ----------
    in_channels : int, default=3
        Input width: 3 for ``rgb / 255 - 0.5`` indoors, 3 for ``xyz`` on nuScenes.
    out_channels : int, default=384
        Output width (DINOv2 ViT-S/14 features).
    conv1_kernel_size : int, default=5
        Kernel of the stem convolution (authors: 5).
    planes : tuple of int, default=(32, 64, 128, 256)
        Widths of the four stages.
    blocks : tuple of int, default=(2, 2, 2, 2)
        BasicBlocks per stage (2 each: "18").
    init_dim : int, default=32
        Width of the stem.
    fpn_channels : int, default=128
        Width each stage is mapped to before the sum.
    bn_momentum : float, default=0.02
        Momentum of the stem, stage-transition and shortcut batch norms (authors: 0.02; the
        norms inside the BasicBlocks keep MinkowskiEngine's default 0.1, as in their code).
    algorithm : {"auto", "pairs", "gather"}, default="auto"
        Sparse convolution algorithm (:class:`~logosp.models.SparseConv3d`): ``"auto"`` runs
        the stem (3 input channels) by the gather algorithm on CPU, every other layer by the
        pairs.

    Examples
    --------
    >>> import torch
    >>> from logosp.models import voxelize
    >>> g = torch.Generator().manual_seed(0)
    >>> xyz = torch.rand(500, 3, generator=g) * 2.0
    >>> v = voxelize(xyz, 0.05)
    >>> net = Res16FPN18().eval()
    >>> out = net(v.sparse_tensor(torch.zeros(v.n_voxels, 3)))
    >>> out.shape == (v.n_voxels, 384)
    True
    """

    STRIDES = (2, 4, 8, 16)

    def __init__(
        self,
        in_channels: int = 3,
        out_channels: int = 384,
        *,
        conv1_kernel_size: int = 5,
        planes: tuple[int, ...] = (32, 64, 128, 256),
        blocks: tuple[int, ...] = (2, 2, 2, 2),
        init_dim: int = 32,
        fpn_channels: int = 128,
        bn_momentum: float = 0.02,
        algorithm: str = "auto",
    ):
        super().__init__()
        if len(planes) != 4 or len(blocks) != 4:
            raise InputError(f"planes, blocks: Res16FPN18 has four stages, got planes={planes}, blocks={blocks}")
        if any(int(b) < 1 for b in blocks):
            raise InputError(f"blocks: each stage needs at least one BasicBlock, got {blocks}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.conv0 = SparseConv3d(in_channels, init_dim, conv1_kernel_size, algorithm=algorithm)
        self.bn0 = SparseBatchNorm(init_dim, momentum=bn_momentum)
        self.relu = SparseReLU()
        downs, norms, stages = [], [], []
        width = init_dim
        for p, n in zip(planes, blocks):
            downs.append(SparseConv3d(width, width, 2, stride=2, algorithm=algorithm))
            norms.append(SparseBatchNorm(width, momentum=bn_momentum))
            layers = [BasicBlock(width, p, shortcut_bn_momentum=bn_momentum, algorithm=algorithm)]
            layers += [BasicBlock(p, p, shortcut_bn_momentum=bn_momentum, algorithm=algorithm) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers))
            width = p
        self.downs = nn.ModuleList(downs)
        self.down_norms = nn.ModuleList(norms)
        self.stages = nn.ModuleList(stages)
        self.lateral = nn.ModuleList([nn.Linear(p, fpn_channels, bias=False) for p in planes])
        self.head = nn.Linear(fpn_channels, out_channels)
        for m in self.modules():
            if isinstance(m, nn.BatchNorm1d):
                nn.init.constant_(m.weight, 1.0)
                nn.init.constant_(m.bias, 0.0)

    def forward_hidden(self, x: SparseTensor) -> torch.Tensor:
        """The summed 128-d FPN features at the stride-1 voxels, before the head."""
        return self._upsampled(x, None)

    def _upsampled(self, x: SparseTensor, R: torch.Tensor | None) -> torch.Tensor:
        """``forward_hidden(x)``, or with ``R`` (hidden x hidden) ``forward_hidden(x) @ R.T``
        computed as the upsampling of each level's ``F_s (R L_s)^T`` (``L_s`` the lateral
        weights): the interpolation and the laterals are linear and the laterals have no
        bias, so ``R`` folds into their weights (a hidden x C_s product) instead of an
        n_voxels x hidden x hidden one, forward and backward."""
        if not isinstance(x, SparseTensor):
            raise InputError(f"x: Res16FPN18 expects a SparseTensor, got {type(x).__name__}")
        if x.stride != 1:
            raise InputError(f"x: Res16FPN18 expects a stride-1 input, got stride {x.stride}")
        if x.feats.shape[1] != self.in_channels:
            raise InputError(f"x: expected {self.in_channels} input channels, got {x.feats.shape[1]}")
        out = self.relu(self.bn0(self.conv0(x)))
        levels = []
        for down, norm, stage in zip(self.downs, self.down_norms, self.stages):
            out = stage(self.relu(norm(down(out))))
            levels.append(out)
        G = torch.cat([nn.functional.linear(lv.feats, lat.weight if R is None else R @ lat.weight)
                       for lat, lv in zip(self.lateral, levels)], 0)
        S, S_coo = x.manager.upsampling_matrix(tuple(lv.stride for lv in levels))
        return _Upsample.apply(G, S, S_coo)

    def forward(self, x: SparseTensor, cosine_to: torch.Tensor | None = None, scale: float = 1.0,
                dot_with: torch.Tensor | None = None) -> torch.Tensor:
        """Per-voxel output features, their scaled cosines to a few unit vectors, or their
        normalised dot products with per-voxel targets.

        Parameters
        ----------
        x : SparseTensor at stride 1 with ``in_channels`` features
        cosine_to : Tensor of shape (n_classes, out_channels), optional
            Class centroids (normalised here). When given, the output is
            ``scale * cos(f_v, c_k)`` for every voxel ``v`` and centroid ``k``, computed without
            the (n_voxels, out_channels) features: the head is linear, ``f = W h + b`` with
            ``W = Q R`` (reduced QR), so ``f = Q u + b_perp`` with ``u = R h + Q^T b`` and
            ``b_perp = b - Q Q^T b`` orthogonal to ``Q``; hence ``|f|^2 = |u|^2 + |b_perp|^2``
            and ``f . c = u . Q^T c + b_perp . c``, all in the 128-d hidden width. The
            segmentation loss needs only these logits; passing the centroids through
            ``forward`` keeps data-parallel wrappers (DDP) in the loop.
        scale : float, default=1.0
            Logit scale (with ``cosine_to``).
        dot_with : Tensor of shape (n_voxels, out_channels), optional
            Per-voxel targets ``t_v``: the output is ``(f_v . t_v) / |f_v|`` per voxel, by the
            same factorisation (``f . t = u . Q^T t + b_perp . t``): the distillation loss
            without the 384-d features, their products and norms, or their gradients.

        Returns
        -------
        Tensor of shape (n_voxels, out_channels), (n_voxels, n_classes) with ``cosine_to`` or
        (n_voxels,) with ``dot_with``; one row per input voxel, in ``x.coords`` order
        """
        if cosine_to is not None and dot_with is not None:
            raise InputError("cosine_to, dot_with: give one of them, not both")
        if cosine_to is None and dot_with is None:
            return self.head(self.forward_hidden(x))
        if cosine_to is not None and (cosine_to.ndim != 2 or cosine_to.shape[1] != self.out_channels):
            raise InputError(f"cosine_to: expected shape (n_classes, {self.out_channels}), got {tuple(cosine_to.shape)}")
        W, b = self.head.weight, self.head.bias
        Q, R = torch.linalg.qr(W)  # W: (out, hidden) = Q (out, hidden) R (hidden, hidden)
        qb = Q.t() @ b
        b_perp = b - Q @ qb
        u = self._upsampled(x, R) + qb  # h R^T + Q^T b, with R folded into the laterals
        if dot_with is not None and tuple(dot_with.shape) != (u.shape[0], self.out_channels):
            raise InputError(f"dot_with: expected shape ({u.shape[0]}, {self.out_channels}) (voxels x output width), "
                             f"got {tuple(dot_with.shape)}")
        norm = torch.sqrt((u * u).sum(1, keepdim=True) + b_perp.dot(b_perp)).clamp_min(1e-12)
        if dot_with is not None:
            dot = (u * (dot_with @ Q)).sum(1) + dot_with @ b_perp
            return dot / norm[:, 0]
        c = torch.nn.functional.normalize(cosine_to, dim=1)
        return (scale * torch.addmm(c @ b_perp, u, (c @ Q).t())) / norm
