# mobilenetv3_small from scratch at 256 px on the 300 real cherry-leaf photos in ../shared/data (healthy vs
# powdery mildew, grouped by leaf): the small-data recipe. Photos are letterboxed whole (data.resize), the
# validation split only chooses the epoch count and the model is refit on train + validation (under
# data.small_data photos), and AdamW at 1e-3 with a cosine is the from-scratch default (as in quick.yaml and a
# plain timm loop): SGD, which the thesis used to fine-tune, made this recipe unstable from run to run here.
name: cherry_sample
task: mildew
seed: 0
model:
  name: mobilenetv3_small
data:
  source: ../shared/data/cherry-leaves-sample/labels.csv
  image_size: 256
  variant: duplicate
  batch_size: 16
  num_workers: 2
optim:
  name: adamw
  lr: 0.001
  weight_decay: 0.0001
  warmup_steps: 30
trainer:
  max_epochs: 40
checkpoint:
  monitor: val/accuracy
  mode: max
