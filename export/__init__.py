"""Deployment: ONNX export with parity checks (`export.onnx_export`), the torch-free robot runtime
(`export.runtime`, `greenhouse_vision.preprocess`) and the files' metadata (`export.metadata`). The command
``gv-export`` (`greenhouse_vision.export_cli`) and the benchmark harness (`greenhouse_vision.bench`, which times the
Python API's ensemble) sit with the other command-line modules.

Importing this package imports nothing heavy: the runtime must load on the robot without torch.
"""
