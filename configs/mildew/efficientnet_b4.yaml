# efficientnet_b4 for powdery mildew at 1056 px, as in the reference thesis: SGD with momentum, lr 0.001
# (non-YOLO family), 40 epochs, best checkpoint by val accuracy. Pick the balancing variant with
# --set data.variant=undersample|duplicate|augment and your images with --set data.source=PATH (a class
# folder or labels.csv); without a source it trains on the embedded synthetic leaves.
name: efficientnet_b4
task: mildew
seed: 0
model:
  name: efficientnet_b4
data:
  image_size: 1056
  variant: augment
  batch_size: 8
  num_workers: 4
optim:
  name: sgd
  lr: 0.001
  momentum: 0.9
  weight_decay: 0.0005
  warmup_steps: 100
trainer:
  max_epochs: 40
checkpoint:
  monitor: val/accuracy
  mode: max
