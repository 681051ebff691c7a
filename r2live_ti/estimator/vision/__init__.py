"""Visual front end: camera models, KLT feature tracking, landmarks over a keyframe window."""
from .camera_model import DISTORTION_MODELS, CameraModel, normalise_distortion_model
from .landmarks import (DepthLookup, Landmark, LandmarkManager, LandmarkUpdate, TriangulationBatch,
                        VisibleLandmarks, triangulate_batch, whitening)
from .tracker import FeatureTracker, TrackFrame, klt_match, ransac_inliers, to_gray

__all__ = ["CameraModel", "DISTORTION_MODELS", "normalise_distortion_model", "FeatureTracker", "TrackFrame",
           "klt_match", "ransac_inliers", "to_gray", "LandmarkManager", "Landmark", "LandmarkUpdate",
           "VisibleLandmarks", "TriangulationBatch", "triangulate_batch", "whitening", "DepthLookup"]
