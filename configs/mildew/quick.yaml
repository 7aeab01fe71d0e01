# A CPU-friendly mildew run on the embedded synthetic leaves: mobilenetv3_small at 128 px, about 10 minutes on
# 2 CPU cores. The reference recipe (SGD + momentum) with a higher learning rate for the short schedule.
name: quick
task: mildew
seed: 0
model:
  name: mobilenetv3_small
data:
  image_size: 128
  variant: augment
  batch_size: 32
  num_workers: 2
  synthetic:
    count: 800
    image_size: 256
optim:
  name: sgd
  lr: 0.05
  momentum: 0.9
  weight_decay: 0.00005
  warmup_steps: 50
trainer:
  max_epochs: 8
checkpoint:
  monitor: val/accuracy
  mode: max
