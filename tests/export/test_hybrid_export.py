"""The hybrid on the robot: ONNX graph (run twice) + the numpy fitter, against the torch model."""

import numpy as np
import pytest
import torch

from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.export.metadata import decode
from greenhouse_vision.export.onnx_export import check_parity, export_onnx, from_config
from greenhouse_vision.export.runtime import load
from greenhouse_vision.models.ops import sample_subsets
from tests.export.conftest import ROOT

pytestmark = pytest.mark.slow  # trains, exports or times models

TINY = (
    "model.args={threshold: 0.0005, depth_threshold: 0.002, min_semiaxis: 0.015, max_semiaxis: 0.06, gate: true, "
    "num_hypotheses: 48, stages: [[16, 0.012, 8, [8, 16]], [8, 0.03, 8, [16, 16]]], global_widths: [16, 32], "
    "head_widths: [16]}"
)


@pytest.fixture(scope="module")
def hybrid(tmp_path_factory):
    exportable = from_config(ROOT / "configs" / "volume" / "hybrid_realsense.yaml", [TINY, "data.num_points=128"])
    model = exportable.module.model
    with torch.no_grad():  # untrained heads are constant: give them weights so every input matters
        generator = torch.Generator().manual_seed(0)
        for layer in (model.point_out, model.correction_head[-1], model.gate_head[-1]):
            layer.weight.copy_(0.3 * torch.randn(layer.weight.shape, generator=generator))
    path = export_onnx(exportable, tmp_path_factory.mktemp("hybrid") / "hybrid.onnx").path
    return exportable, path


def test_hybrid_graph_parity_and_metadata(hybrid):
    exportable, path = hybrid
    cases = check_parity(exportable, path)
    assert all(case.passed for case in cases) and len(cases) == 6  # with the 8 realistic crops
    import onnx

    meta = decode({p.key: p.value for p in onnx.load(str(path)).metadata_props})
    assert meta["hybrid"]["fitter"]["num_hypotheses"] == 48 and meta["hybrid"]["fitter"]["min_semiaxis"] == 0.015
    outputs = ["point_weights", "threshold", "features", "regression_log_volume", "volume"]
    assert [o["name"] for o in meta["outputs"]] == outputs and meta["exporter"] == "dynamo"


def test_runtime_matches_the_torch_hybrid_on_the_same_samples(hybrid):
    exportable, path = hybrid
    model = exportable.module.model.eval()
    crops = [generate_crop(named_set(name), 0, i) for name in ("noisy_segment", "realsense_clutter") for i in range(3)]
    estimator = load(path)
    feeds = estimator.prepare([c.points for c in crops])
    mask = torch.from_numpy(feeds["mask"])
    subsets = sample_subsets(mask, 48, 9, torch.Generator().manual_seed(4))
    with torch.no_grad():
        want = model(torch.from_numpy(feeds["points"]), mask, generator=torch.Generator().manual_seed(4))
    got = estimator.infer(feeds, subsets=subsets.numpy())
    assert want["found"].any() and not want["found"].all()  # both branches: fit and regression fallback
    np.testing.assert_allclose(got["volume"] * 1e6, want["volume"].numpy() * 1e6, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(got["point_weights"], want["point_weights"].numpy(), atol=1e-5)
    # the public API: one crop, a list, seeded draws of the minimal samples
    volumes = estimator.predict([c.points for c in crops])
    assert volumes.shape == (6,) and np.isfinite(volumes).all() and (volumes > 0).all()
    assert load(path, seed=1).predict(crops[0].points).shape == (1,)
