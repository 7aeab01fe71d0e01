# PointNet++ volume regressor (preset "paper", 393 077 parameters with the uncertainty head) on realistic
# synthetic crops: deformed fruit, detector-box and instance-mask crops with clutter, the D435 depth model with
# every artefact drawn from off to twice typical, and a share through the time-of-flight model
# (data.synthetic.domain: realistic; docs/methods/sensor.md).
# `make train` runs this (meant to fit in 15 minutes on 2 CPU cores). Test sets: the realistic set (the
# headline), the thesis's noisy_segment and the time-of-flight set.
name: pointnet2
task: volume
seed: 0
model:
  name: pointnet2_volume
  preset: paper
  args:
    dropout: 0.0   # no head dropout (the class default is 0.3; docs/history.md says why)
    # evaluation and export average 4 rolls of each crop about the optical axis (accuracy against latency:
    # docs/results.md). Override at inference with `gv-evaluate --test-rotations K` or `gv-export onnx
    # --test-rotations K`.
    test_rotations: 4
    # a heteroscedastic head: each crop's predicted error scale, a feature of the 90 % intervals and of the
    # ensemble's weights (docs/methods/uncertainty.md); it does not train the volume (loss.scale_weight)
    uncertainty_head: true
data:
  num_points: 512
  batch_size: 16
  synthetic:
    domain: realistic
    train_count: 11000
    val_count: 500
    test_count: 500
    # a share of the crops through the time-of-flight model (datasets/synthetic/tof_sensor.py) at 0.3-2.0 m, with
    # generous masks and sunlight: the regressor and its calibration are trained across both camera families
    realistic:
      tof: 0.35
      tof_supersample: 2
    test_sets: [realistic, noisy_segment, realistic_tof]
optim:
  name: adamw
  lr: 0.002
  weight_decay: 0.0001
  warmup_steps: 100
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 5
  gradient_clip_val: 1.0
