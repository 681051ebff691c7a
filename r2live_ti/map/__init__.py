"""Odometry voxel map: `VoxelMap` facade (Taichi kernels or the NumPy reference backend)."""
from .common import REJECT_REASONS, LidarNormalEquations, UpdateParams
from .dense_map import DenseMap
from .downsample import VoxelDownsampler
from .reference import NumpyVoxelMap
from .voxel_map import BACKENDS, VoxelMap

__all__ = ["VoxelMap", "NumpyVoxelMap", "LidarNormalEquations", "UpdateParams", "REJECT_REASONS",
           "BACKENDS", "DenseMap", "VoxelDownsampler"]
