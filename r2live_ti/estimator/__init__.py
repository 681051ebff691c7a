"""R2LIVE filter: error state, IMU propagation, deskew, sensor-agnostic ESIKF, models, estimator."""
from .esikf import MeasurementModel, NormalEquations, UpdateResult, iterated_update, prior_jacobian
from .estimator import Estimator, FrameProcessed, Initialized, MapUpdated
from .imu import ImuPropagator, StaticInit, StaticInitializer, error_jacobians, propagate_mean
from .models.lidar_plane import LidarPlaneModel
from .state import DIM, LAYOUT, POSE_NAMES, FilterState, NavState, initial_covariance

__all__ = ["Estimator", "FrameProcessed", "MapUpdated", "Initialized", "NavState", "FilterState", "DIM",
           "LAYOUT", "POSE_NAMES", "initial_covariance", "ImuPropagator", "StaticInitializer", "StaticInit",
           "propagate_mean", "error_jacobians", "MeasurementModel", "NormalEquations", "UpdateResult",
           "iterated_update", "prior_jacobian", "LidarPlaneModel"]
