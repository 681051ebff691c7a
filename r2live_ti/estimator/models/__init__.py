"""Measurement models of the ESIKF (each returns esikf.NormalEquations at the current iterate)."""
from .camera_reproj import CameraReprojModel
from .lidar_plane import LidarPlaneModel

__all__ = ["LidarPlaneModel", "CameraReprojModel"]
