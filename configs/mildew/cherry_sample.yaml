# mobilenetv3_small from scratch at 256 px on the 300 real cherry-leaf photos in ../shared/data (healthy vs
# powdery mildew, grouped by leaf). The classes are already balanced, so the duplicate variant changes nothing;
# from scratch on ~225 training images wants a higher learning rate than the thesis's fine-tuning 0.001.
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
  name: sgd
  lr: 0.05
  momentum: 0.9
  weight_decay: 0.00005
  warmup_steps: 30
trainer:
  max_epochs: 40
checkpoint:
  monitor: val/accuracy
  mode: max
