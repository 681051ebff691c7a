"""r2live_ti: ROS-free LiDAR-inertial-visual odometry and dense mapping (R2LIVE) with Taichi kernels.

Importing the package never initialises Taichi; apps and test fixtures call
`r2live_ti.runtime.init(arch)`.
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("r2live-ti")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.1.0"

__all__ = ["__version__"]
