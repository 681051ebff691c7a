# Preset: the fine odometry map for dense solid-state LiDARs (Livox Avia-like, ~24k points per
# 0.1 s scan) in buildings, fixed instead of chosen from the data.
# Use: r2live-mapper run DATASET --out DIR --config configs/solid_state_indoor.yaml
#
# The defaults (map.resolution: auto) already pick these values when the first scans are dense
# (median planar-patch radius <= map.auto_max_patch_m, 0.15 m; simulated Avia scans measure
# 0.04-0.07 m) and keep the coarse 0.5 m map for sparse spinning LiDARs (nuScenes 32-beam:
# 0.26-0.43 m). Use this preset to force the fine map whatever the first scans look like.
# Measured on the simulated `building` (350 m, Avia-like, LIO only): ATE RMSE 0.068 m vs 0.163 m
# with the coarse map. On the sparse nuScenes scans the fine map loses a third of the inliers.
map:
  resolution: fixed         # -, use the values below as given
  voxel_size_m: 0.25        # m, edge of an odometry-map voxel
  capacity_voxels: 400000   # voxels (pool 96 MB at 20 points per voxel); the building needs 160k
lidar:
  max_knn_dist_m: 0.5       # m, about 2x the voxel edge
