# KISS-ICP configuration tuned by hand for the simulated indoor scenes (bench_peer.py --kiss-config).
# Not its default: max range 30 m (the rooms are < 30 m), voxel 0.3 m (its default would be
# max_range / 100 = 0.3 m as well), points closer than 0.3 m dropped. Everything else as its defaults.
data:
  max_range: 30.0
  min_range: 0.3
  deskew: true
mapping:
  voxel_size: 0.3
  max_points_per_voxel: 20
