"""Trajectory evaluation: readers/writers, alignment, ATE/RPE/NEES, one-call `evaluate`."""
from .align import ALIGN_METHODS, AlignmentError, align_none, align_posyaw, align_trajectory, align_umeyama
from .api import evaluate, evaluate_files, plot_errors, to_json_dict
from .metrics import (KITTI_LENGTHS_M, associate, associate_trajectories, ate, error_stats, nees,
                      nees_band, nees_monte_carlo, rpe_delta, rpe_segments)
from .trajectory import (Trajectory, read_euroc_csv, read_kitti, read_trajectory,
                         read_trajectory_from_source, read_tum, trajectory_from_poses, write_euroc_csv,
                         write_kitti, write_trajectory, write_tum)

__all__ = [
    "Trajectory", "read_tum", "read_kitti", "read_euroc_csv", "read_trajectory", "read_trajectory_from_source",
    "trajectory_from_poses", "write_tum", "write_kitti", "write_euroc_csv", "write_trajectory",
    "align_umeyama", "align_posyaw", "align_none", "align_trajectory", "AlignmentError", "ALIGN_METHODS",
    "associate", "associate_trajectories", "ate", "rpe_segments", "rpe_delta", "nees", "nees_band",
    "nees_monte_carlo", "error_stats", "KITTI_LENGTHS_M",
    "evaluate", "evaluate_files", "plot_errors", "to_json_dict",
]
