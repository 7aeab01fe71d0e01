# The greenhouse robot's on-board computer and its budgets (DESIGN.md). `python -m greenhouse_vision.export bench` runs ONNX
# models with this profile's thread cap on whatever host it is on, says which host that was, and gives a
# pass/fail per budget.
name: robot_laptop
host:
  cpu: Intel Core i5-11400H (6 cores / 12 threads)
  gpu: NVIDIA GeForce RTX 3050 Ti Laptop GPU, 4 GB
  memory_gb: 16
  os: Ubuntu
# onnxruntime intra-op threads: the laptop's six physical cores (hyper-threads add little to ONNX kernels).
threads: 6
budgets:
  mildew:
    # 3 cameras at 0.5 m/s with 5-fold overlap
    frames_per_second: 8
    image_size: 1056
    batch: 3
  volume:
    # one depth frame holds up to ~14 fruit; fit them all at 10 frames per second
    frames_per_second: 10
    crops_per_frame: 14
    points_per_crop: 270
