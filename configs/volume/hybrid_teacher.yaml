# The hybrid as a student: trained on hard-RANSAC pseudo-labels only (no ground-truth volume in training or
# validation; the test sets keep their true volumes), on the thesis's noisy_segment-like crops (figures:
# docs/results.md, "Differentiable RANSAC").
name: hybrid_teacher
task: volume
seed: 0
model:
  name: hybrid_ransac
  preset: paper
  args:
    threshold: 0.0005
    num_hypotheses: 256
data:
  num_points: 512
  batch_size: 16
  augment:
    jitter_m: 0.0
  synthetic:
    train_set: noisy_segment
    train_count: 8000
    val_count: 500
    test_count: 500
teacher:
  enabled: true
  fitter: ransac
  args:
    threshold: 0.0005
    num_hypotheses: 1000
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
