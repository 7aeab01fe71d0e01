# A CPU-friendly mildew run on the embedded synthetic leaves: mobilenetv3_small at 128 px, within 10 minutes on
# 2 CPU cores. From scratch on a short schedule AdamW is steadier than the thesis's SGD (which fine-tuned).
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
    count: 1200
    image_size: 256
optim:
  name: adamw
  lr: 0.003
  weight_decay: 0.0001
  warmup_steps: 50
trainer:
  max_epochs: 10
checkpoint:
  monitor: val/accuracy
  mode: max
