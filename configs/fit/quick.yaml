# A two-minute version of thesis_tables.yaml for a first look (make train, until the regressor lands).
name: quick
output_dir: runs/fit
iterations: [10, 100, 1000]
noise_levels: [0.0, 0.01]
methods: [ransac, llsq, direct]
data:
  count: 40
  calibration_count: 20
  root: data/synthetic
threshold_search:
  candidates: [0.0005, 0.001, 0.002]
