"""Deployment: ONNX export with parity checks (`export.onnx_export`), the torch-free robot runtime
(`export.runtime`, `greenhouse_vision.preprocess`) and the benchmark harness (`export.bench`); CLI ``gv-export``
(``python -m greenhouse_vision.export``).

Importing this package imports nothing heavy: the runtime must load on the robot without torch.
"""
