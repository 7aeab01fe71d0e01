# The reference thesis's fitter studies on our synthetic sets (python evaluate.py --config this-file).
# Thresholds are searched per set on a calibration set drawn with another seed.
name: thesis_tables
output_dir: runs/fit
seed: 0
noise: 0.01                 # σ of the noisy sets, fraction of the mean semi-axis
iterations: [10, 100, 1000, 10000]
noise_levels: [0.0, 0.005, 0.01, 0.02]
methods: [ransac, llsq, direct, sphere]
batch_size: 50
data:
  root: data/synthetic
  count: 200
  calibration_count: 40
  num_points: 500
  seed: 0
  calibration_seed: 1
ransac:
  num_hypotheses: 1000
  threshold: 0.001
  residual: sampson
  max_axis_ratio: 2.0
  max_axis_factor: 5.0
  confidence: null          # fixed iteration counts for the tables
  local_optimization: true
  refit: true
  scoring: count            # the thesis's fitter: inlier count at the searched threshold, every point, no size prior
  segment: false
  fruit: null
threshold_search:
  enabled: true
  candidates: [0.0002, 0.0005, 0.001, 0.002, 0.004]
  metric: iou
# The fitter's defaults against the best fixed threshold in hindsight (three scorings), realistic sets included.
hindsight:
  enabled: true
  sets: [noisy_segment, realsense_segment, realsense_clutter, realistic, realistic_masked]
  count: 200
  thresholds: [0.0005, 0.001, 0.002, 0.003, 0.004, 0.006]
