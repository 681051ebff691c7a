"""Trajectory exporters (TUM, KITTI, EuRoC CSV); implemented in r2live_ti.eval.trajectory."""
from ...eval.trajectory import Trajectory, trajectory_from_poses, write_euroc_csv, write_kitti, write_trajectory, write_tum

__all__ = ["Trajectory", "trajectory_from_poses", "write_tum", "write_kitti", "write_euroc_csv", "write_trajectory"]
