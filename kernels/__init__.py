"""Taichi kernels (installed as r2live_ti.kernels). Taichi only: nothing here imports the rest of
r2live_ti, and nothing calls ti.init (the owner of the fields does, through r2live_ti.runtime).

Submodules are imported on first use so that `import r2live_ti.kernels` stays cheap:
- voxel_hash: open-addressing voxel hash + voxel pool (insert, evict, rebuild, kNN)
- lidar_update: the fused point-to-plane pass, closed-form plane fit, chunked reduction
- raycast: ray casting for the simulator (helper D1)
- downsample: per-scan voxel downsampling (map-insert set + update subset in one launch)
"""
import importlib

__all__ = ["voxel_hash", "lidar_update", "raycast", "downsample"]


def __getattr__(name):
    if name in __all__:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
