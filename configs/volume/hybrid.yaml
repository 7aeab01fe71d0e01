# Hybrid (issue 6): PointNet++ predicts per-point inlier weights (and optionally a per-cloud threshold), the
# differentiable RANSAC (soft_ransac) turns them into an ellipsoid and a volume, and a bounded correction head
# adjusts the fit's log-volume; trained end to end on the volume loss (+ the encoder's own regression, which
# answers where no ellipsoid is found). Trained on the thesis's noisy_segment-like crops (train seed 100,
# val 101; the test crops use seed 0): for your own sensor drop data.synthetic.train_set to train on the
# domain randomisation, or point data.crops at real crops.
name: hybrid
task: volume
seed: 0
model:
  name: hybrid_ransac
  preset: paper
  args:
    threshold: 0.0005  # the fitter study's calibrated threshold for these crops
    num_hypotheses: 256
data:
  num_points: 512
  batch_size: 16
  # no jitter: 0.5 mm of it would be noisier than the test crops' own noise, and the fitter (unlike a
  # regressor) fits the noise it is shown; rotation about the optical axis stays
  augment:
    jitter_m: 0.0
  synthetic:
    train_set: noisy_segment
    train_count: 8000
    val_count: 500
    test_count: 500
optim:
  name: adamw
  lr: 0.002
  weight_decay: 0.0001
  warmup_steps: 100
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 4
  gradient_clip_val: 1.0
