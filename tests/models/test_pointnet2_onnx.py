"""The regressor's ops export to ONNX with a dynamic batch and point count (full export CLI: export/)."""

import numpy as np
import pytest
import torch

from models.pointnet2 import PointNet2Volume

onnxruntime = pytest.importorskip("onnxruntime")


class _Volume(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, points):
        return self.model(points)["volume"]


def test_dynamic_batch_and_point_count_export(tmp_path):
    torch.manual_seed(0)
    stages = [(16, 0.012, 8, (8, 16)), (8, 0.03, 8, (16, 16))]
    model = PointNet2Volume(stages=stages, global_widths=(16, 32), head_widths=(16,))
    torch.nn.init.normal_(model.head[-1].weight, std=1.0)
    wrapped = _Volume(model).eval()
    example = torch.rand(2, 64, 3) * 0.05 + torch.tensor([0.0, 0.0, 1.0])
    batch, count = torch.export.Dim("B", min=1, max=64), torch.export.Dim("N", min=9, max=4096)
    path = tmp_path / "pointnet2.onnx"
    torch.onnx.export(
        wrapped, (example,), str(path), dynamo=True, dynamic_shapes=({0: batch, 1: count},), external_data=False
    )
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    for b, n in [(1, 9), (3, 130), (2, 830)]:
        x = torch.rand(b, n, 3) * 0.05 + torch.tensor([0.0, 0.0, 1.0])
        with torch.no_grad():
            expected = wrapped(x).numpy()
        got = session.run(None, {name: x.numpy()})[0]
        np.testing.assert_allclose(got * 1e6, expected * 1e6, rtol=1e-4, atol=1e-4)  # cm³
