# Preset for dense solid-state LiDARs (Livox Avia-like, ~24k points per 0.1 s scan) in buildings.
# Use: r2live-mapper run DATASET --out DIR --config configs/solid_state_indoor.yaml
#
# A finer odometry map than the defaults (which are sized for sparse spinning LiDARs such as the
# nuScenes 32-beam: 0.5 m voxels, 1.0 m neighbour radius). Measured on the simulated `building`
# (350 m, Avia-like, LIO only, one run each on the same tree): ATE RMSE 0.068 m vs 0.163 m with
# the defaults, RPE 100 m 0.119 % vs 0.194 %, per-scan median 14.1 vs 17.8 ms. On the sparse
# nuScenes scans this preset loses a third of the inliers: keep the defaults there.
map:
  voxel_size_m: 0.25        # m, edge of an odometry-map voxel
  capacity_voxels: 400000   # voxels (pool 96 MB at 20 points per voxel); the building needs 160k
lidar:
  max_knn_dist_m: 0.5       # m, about 2x the voxel edge
