"""Sparse 3D convolution in pure torch, voxelisation, and the authors' Res16FPN18 network."""

from logosp.models.conv import SparseBatchNorm, SparseConv3d, SparseLinear, SparseReLU
from logosp.models.res16fpn import Res16FPN18
from logosp.models.sparse import SparseTensor
from logosp.models.voxelize import Voxelization, voxelize, voxelize_scenes

__all__ = [
    "Res16FPN18",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseLinear",
    "SparseReLU",
    "SparseTensor",
    "Voxelization",
    "voxelize",
    "voxelize_scenes",
]
