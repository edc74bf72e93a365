"""Sparse 3D convolution (pure torch, or spconv's kernels: :mod:`logosp.models.backend`),
voxelisation, the authors' Res16FPN18 network, its factory, per-point inference and
checkpoint files."""

from logosp.models.backend import BACKENDS, resolve_backend, set_backend
from logosp.models.checkpoint import config_hash, latest_checkpoint, load_checkpoint, save_checkpoint
from logosp.models.conv import SparseBatchNorm, SparseConv3d, SparseLinear, SparseReLU
from logosp.models.network import INPUT_MODES, make_network, network_inputs, point_features
from logosp.models.res16fpn import Res16FPN18
from logosp.models.sparse import SparseTensor
from logosp.models.voxelize import Voxelization, voxelize, voxelize_scenes

__all__ = [
    "BACKENDS",
    "INPUT_MODES",
    "config_hash",
    "latest_checkpoint",
    "load_checkpoint",
    "make_network",
    "network_inputs",
    "point_features",
    "resolve_backend",
    "save_checkpoint",
    "set_backend",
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
