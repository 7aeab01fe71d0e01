"""The robot's runtime on hand-built ONNX graphs whose outputs are known functions of their inputs.

The exported models of test_runtime.py are trained for one step and barely react to their input, so a runtime
that fed them the wrong pixels or points would still agree with torch. The graphs here (built with onnx.helper in
milliseconds, no training) compute simple, strongly input-dependent functions that the tests recompute by hand:
the colour-channel means of the image, a weighted mean of the points, and for a hybrid every head input in a
different weight, so a swapped mean/std, a wrong channel order, a lost batch or a miswired hybrid input changes
the answer. Fast: no torch model is trained or exported.
"""

import math
import warnings

import numpy as np
import onnx
import onnxruntime
import pytest
from onnx import TensorProto, helper

from greenhouse_vision.export.metadata import encode
from greenhouse_vision.export.runtime import (
    MildewClassifier,
    OnnxModel,
    UnitsWarning,
    VolumeEstimator,
    create_session,
    load,
)
from greenhouse_vision.models.fitter import SoftRansacNumpy
from greenhouse_vision.preprocess import MIN_POINTS, pad_crops
from greenhouse_vision.uncertainty import Calibration

MEAN, STD = [0.1, 0.3, 0.6], [0.5, 0.25, 0.125]  # not ImageNet's: the runtime must read them from the file
CHANNEL_WEIGHTS = [1.5, -0.7, 0.3]  # logit of "mildew" = Σ_c weight_c · mean of normalised channel c
POINT_WEIGHTS = [1.0, 2.0, 4.0]  # volume = 1e-4 · (mean over valid points of x + 2y + 4z)²
FITTER = {
    "num_hypotheses": 64,
    "threshold": 0.002,
    "alpha": 1000.0,
    "beta": None,
    "refit_top": 4,
    "refit_iterations": 5,
    "max_axis_ratio": 2.0,
    "max_axis_factor": 5.0,
    "min_semiaxis": None,
    "max_semiaxis": None,
}
# the hybrid's second pass: volume = 1e-6 · (1 + Σ weight · input summary), one weight per head input
HEAD_WEIGHTS = {
    "head_features": 0.01,  # its mean
    "head_regression_log_volume": 2.0,
    "num_valid": 0.03,
    "fit_volume": 4e4,
    "fit_volume_std": 5e5,
    "fit_semiaxes": 60.0,  # their sum
    "fit_num_inliers": 0.07,
    "fit_found": 8.0,
}


def _const(name, values, dtype=TensorProto.FLOAT):
    array = np.asarray(values, dtype=np.float32 if dtype == TensorProto.FLOAT else np.int64)
    return helper.make_node("Constant", [], [name], value=helper.make_tensor(name, dtype, array.shape, array.ravel()))


def _save(path, nodes, inputs, outputs, metadata) -> str:
    graph = helper.make_graph(nodes, "test", inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    for key, value in encode(metadata).items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


def _common(task, inputs, outputs, preprocessing, **extra) -> dict:
    return {
        "task": task,
        "inputs": inputs,
        "outputs": outputs,
        "preprocessing": preprocessing,
        "units": {"points": "m", "volume": "m^3"},
        "package_version": "test",
        "config_digest": "0",
        **extra,
    }


def _point_nodes(prefix=""):
    """points (B, N, 3), mask (B, N) → {prefix}mean (B,): mean over valid points of x + 2y + 4z; maskf (B, N)."""
    return [
        helper.make_node("Cast", ["mask"], ["maskf"], to=TensorProto.FLOAT),
        _const("pw", POINT_WEIGHTS),
        helper.make_node("Mul", ["points", "pw"], ["weighted"]),
        _const("last", [-1], TensorProto.INT64),
        _const("axis1", [1], TensorProto.INT64),
        helper.make_node("ReduceSum", ["weighted", "last"], ["per_point"], keepdims=0),
        helper.make_node("Mul", ["per_point", "maskf"], ["masked"]),
        helper.make_node("ReduceSum", ["masked", "axis1"], ["total"], keepdims=0),
        helper.make_node("ReduceSum", ["maskf", "axis1"], ["count"], keepdims=0),
        helper.make_node("Div", ["total", "count"], [prefix + "mean"]),
    ]


def _point_inputs():
    return [
        helper.make_tensor_value_info("points", TensorProto.FLOAT, ["B", "N", 3]),
        helper.make_tensor_value_info("mask", TensorProto.BOOL, ["B", "N"]),
    ]


def volume_graph(path, num_points=16, padding="repeat", calibration=None, colors=False, semiaxes=True) -> str:
    """volume = 1e-4 · mean², semiaxes = the largest |coordinate| over valid points per axis."""
    nodes = _point_nodes() + [
        helper.make_node("Mul", ["mean", "mean"], ["square"]),
        _const("scale", [1e-4]),
        helper.make_node("Mul", ["square", "scale"], ["volume"]),
    ]
    outputs = [helper.make_tensor_value_info("volume", TensorProto.FLOAT, ["B"])]
    if semiaxes:
        nodes += [
            helper.make_node("Abs", ["points"], ["absolute"]),
            helper.make_node("Unsqueeze", ["maskf", "last"], ["mask3"]),
            helper.make_node("Mul", ["absolute", "mask3"], ["valid_abs"]),
            helper.make_node("ReduceMax", ["valid_abs", "axis1"], ["semiaxes"], keepdims=0),
        ]
        outputs.append(helper.make_tensor_value_info("semiaxes", TensorProto.FLOAT, ["B", 3]))
    inputs = _point_inputs()
    if colors:
        inputs.append(helper.make_tensor_value_info("colors", TensorProto.FLOAT, ["B", "N", 3]))
        nodes.append(helper.make_node("Identity", ["colors"], ["colors_out"]))
        outputs.append(helper.make_tensor_value_info("colors_out", TensorProto.FLOAT, ["B", "N", 3]))
    extra = {"calibration": calibration.to_dict()} if calibration else {}
    preprocessing = {"num_points": num_points, "padding": padding}
    return _save(path, nodes, inputs, outputs, _common("volume", [], [], preprocessing, **extra))


def expected_volume(points, mask):
    per_point = (points.astype(np.float64) * POINT_WEIGHTS).sum(-1)
    mean = (per_point * mask).sum(1) / mask.sum(1)
    return 1e-4 * mean**2


def hybrid_graph(path, num_points=64, calibration=None) -> str:
    """First pass (head inputs ignored): point_weights = the mask, threshold 2 mm, features = the point mean
    repeated 64 times, regression_log_volume = log(1e6 · the volume of `volume_graph`). Second pass: volume from
    the head inputs with `HEAD_WEIGHTS`."""
    nodes = _point_nodes() + [
        helper.make_node("Identity", ["maskf"], ["point_weights"]),
        helper.make_node("ReduceMax", ["maskf", "axis1"], ["one"], keepdims=0),
        _const("thr", [0.002]),
        helper.make_node("Mul", ["one", "thr"], ["threshold"]),
        _const("ones64", np.ones((1, 64))),
        helper.make_node("Unsqueeze", ["mean", "last"], ["mean_col"]),
        helper.make_node("Mul", ["mean_col", "ones64"], ["features"]),
        helper.make_node("Mul", ["mean", "mean"], ["square"]),
        _const("cm3", [1e-4 * 1e6]),
        helper.make_node("Mul", ["square", "cm3"], ["volume_cm3"]),
        helper.make_node("Log", ["volume_cm3"], ["regression_log_volume"]),
        helper.make_node("Cast", ["fit_found"], ["found_f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["head_features", "last"], ["features_mean"], keepdims=0),
        helper.make_node("ReduceSum", ["fit_semiaxes", "last"], ["semiaxes_sum"], keepdims=0),
    ]
    summaries = {
        "head_features": "features_mean",
        "head_regression_log_volume": "head_regression_log_volume",
        "num_valid": "num_valid",
        "fit_volume": "fit_volume",
        "fit_volume_std": "fit_volume_std",
        "fit_semiaxes": "semiaxes_sum",
        "fit_num_inliers": "fit_num_inliers",
        "fit_found": "found_f",
    }
    total = "one_const"
    nodes.append(_const(total, [1.0]))
    for i, (name, weight) in enumerate(HEAD_WEIGHTS.items()):
        nodes += [
            _const(f"w{i}", [weight]),
            helper.make_node("Mul", [summaries[name], f"w{i}"], [f"term{i}"]),
            helper.make_node("Add", [total, f"term{i}"], [f"sum{i}"]),
        ]
        total = f"sum{i}"
    nodes += [_const("micro", [1e-6]), helper.make_node("Mul", [total, "micro"], ["volume"])]
    shapes = {"head_features": ["B", 64], "fit_semiaxes": ["B", 3]}
    inputs = _point_inputs() + [
        helper.make_tensor_value_info(
            name, TensorProto.BOOL if name == "fit_found" else TensorProto.FLOAT, shapes.get(name, ["B"])
        )
        for name in HEAD_WEIGHTS
    ]
    outputs = [
        helper.make_tensor_value_info("point_weights", TensorProto.FLOAT, ["B", "N"]),
        helper.make_tensor_value_info("threshold", TensorProto.FLOAT, ["B"]),
        helper.make_tensor_value_info("features", TensorProto.FLOAT, ["B", 64]),
        helper.make_tensor_value_info("regression_log_volume", TensorProto.FLOAT, ["B"]),
        helper.make_tensor_value_info("volume", TensorProto.FLOAT, ["B"]),
    ]
    extra = {"hybrid": {"fitter": FITTER}} | ({"calibration": calibration.to_dict()} if calibration else {})
    preprocessing = {"num_points": num_points, "padding": "mask"}
    return _save(path, nodes, inputs, outputs, _common("volume", [], [], preprocessing, **extra))


def classifier_graph(path, image_size=8, threshold=0.6, class_names=("healthy", "mildew"), resize="centre_crop") -> str:
    """probabilities = softmax([0, Σ_c weight_c · mean of channel c]) of the (B, 3, S, S) input."""
    nodes = [
        _const("spatial", [2, 3], TensorProto.INT64),
        _const("channels", [1], TensorProto.INT64),
        helper.make_node("ReduceMean", ["image", "spatial"], ["channel_mean"], keepdims=0),
        _const("cw", CHANNEL_WEIGHTS),
        helper.make_node("Mul", ["channel_mean", "cw"], ["weighted"]),
        helper.make_node("ReduceSum", ["weighted", "channels"], ["logit"], keepdims=1),
        helper.make_node("Sub", ["logit", "logit"], ["zero"]),
        helper.make_node("Concat", ["zero", "logit"], ["logits"], axis=1),
        helper.make_node("Softmax", ["logits"], ["probabilities"], axis=1),
    ]
    inputs = [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["B", 3, image_size, image_size])]
    outputs = [helper.make_tensor_value_info("probabilities", TensorProto.FLOAT, ["B", 2])]
    preprocessing = {"image_size": image_size, "mean": MEAN, "std": STD, "resize": resize, "layout": "NCHW"}
    metadata = _common(
        "mildew", [], [], preprocessing, class_names=list(class_names), decision_threshold=threshold, trained=False
    )
    return _save(path, nodes, inputs, outputs, metadata)


def expected_probability(rgb):
    """P(mildew) of a constant-colour image with channel values ``rgb`` (0–255), by hand."""
    normalised = [(value / 255 - m) / s for value, m, s in zip(rgb, MEAN, STD)]
    logit = sum(w * x for w, x in zip(CHANNEL_WEIGHTS, normalised))
    return 1 / (1 + math.exp(-logit))


def _crops(seed=0, sizes=(9, 12, 16, 40, 25)):
    rng = np.random.default_rng(seed)
    crops = []
    for size in sizes:
        direction = rng.normal(size=(size, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.9)])
        crops.append((centre + direction * [0.03, 0.025, 0.02]).astype(np.float32))
    return crops


def _reference(crops, batch_size, num_points, padding, seed=0):
    """The volumes the runtime must give: the same seeded padding (each crop's subset from its own seed), batch
    by batch, and the graph by hand."""
    out = []
    for start in range(0, len(crops), batch_size):
        points, mask = pad_crops(crops[start : start + batch_size], num_points, seed, padding)
        out.append(expected_volume(points, mask))
    return np.concatenate(out)


# ---------------------------------------------------------------------------------------------------- volume


@pytest.mark.parametrize("padding", ["repeat", "mask"])
def test_volume_is_the_graph_of_the_padded_crops_batch_by_batch(tmp_path, padding):
    path = volume_graph(tmp_path / "v.onnx", num_points=16, padding=padding)
    crops = _crops()
    estimator = VolumeEstimator(path, providers=["cpu"], threads=1, batch_size=2)
    assert (estimator.num_points, estimator.padding, estimator.batch_size) == (16, padding, 2)
    got = estimator.predict(crops)
    assert got.dtype == np.float64 and got.shape == (5,)
    np.testing.assert_allclose(got, _reference(crops, 2, 16, padding), rtol=1e-5)
    # the generator is drawn crop by crop, so the batch size does not change any crop's subset
    whole = VolumeEstimator(path, providers=["cpu"], batch_size=64).predict(crops)
    np.testing.assert_allclose(whole, got, rtol=1e-6)
    # another seed: other subsets of the large crops, the same volumes of the small ones
    other = VolumeEstimator(path, providers=["cpu"], seed=1, batch_size=2).predict(crops)
    np.testing.assert_allclose(other, _reference(crops, 2, 16, padding, seed=1), rtol=1e-5)
    np.testing.assert_allclose(other[:3], got[:3], rtol=1e-5)  # ≤ 16 points: every point is kept either way
    assert not np.allclose(other[3:], got[3:], rtol=1e-4)


def test_volume_mask_padding_ignores_the_padded_rows(tmp_path):
    crops = _crops(sizes=(9, 14))
    estimator = VolumeEstimator(volume_graph(tmp_path / "v.onnx", num_points=None, padding="mask"), providers=["cpu"])
    assert estimator.num_points is None
    feeds = estimator.prepare(crops)
    assert feeds["points"].shape == (2, 14, 3) and feeds["mask"].sum(1).tolist() == [9, 14]
    exact = [1e-4 * ((c.astype(np.float64) * POINT_WEIGHTS).sum(1).mean()) ** 2 for c in crops]
    np.testing.assert_allclose(estimator.predict(crops), exact, rtol=1e-5)


def test_files_without_a_padding_key_pad_with_a_mask(tmp_path):
    estimator = VolumeEstimator(volume_graph(tmp_path / "v.onnx", padding=None), providers=["cpu"])
    assert estimator.padding == "mask"


def test_semiaxes_outputs_and_their_absence(tmp_path):
    crops = _crops(sizes=(9, 12))
    estimator = VolumeEstimator(volume_graph(tmp_path / "v.onnx", num_points=64), providers=["cpu"])
    volume, semiaxes = estimator.predict(crops, return_semiaxes=True)
    np.testing.assert_allclose(semiaxes, [np.abs(c).max(0) for c in crops], rtol=1e-6)
    np.testing.assert_allclose(volume, estimator.predict(crops), rtol=1e-6)
    bare = VolumeEstimator(volume_graph(tmp_path / "bare.onnx", semiaxes=False), providers=["cpu"])
    assert bare.predict(crops).shape == (2,)
    with pytest.raises(ValueError, match="has no semi-axis output"):
        bare.predict(crops, return_semiaxes=True)


def test_colour_models_are_refused(tmp_path):
    estimator = VolumeEstimator(volume_graph(tmp_path / "c.onnx", colors=True), providers=["cpu"])
    with pytest.raises(ValueError, match="takes point colours"):
        estimator.predict(_crops(sizes=(9,)))


def test_every_input_form_gives_the_same_volumes(tmp_path):
    from greenhouse_vision.datasets.crops import Crop, save_crop

    crops = _crops(sizes=(9, 12))
    estimator = VolumeEstimator(volume_graph(tmp_path / "v.onnx", num_points=64, padding="mask"), providers=["cpu"])
    want = estimator.predict(crops)
    paths = []
    for i, crop in enumerate(crops):
        paths.append(tmp_path / f"crop{i}.npz")
        save_crop(paths[-1], Crop(points=crop.astype(np.float64)))
    np.testing.assert_allclose(estimator.predict(paths), want, rtol=1e-6)
    np.testing.assert_allclose(estimator.predict(str(paths[1])), want[1:], rtol=1e-6)
    np.testing.assert_allclose(estimator.predict([{"points": c} for c in crops]), want, rtol=1e-6)
    np.testing.assert_allclose(estimator.predict(crops[1]), want[1:], rtol=1e-6)
    np.testing.assert_allclose(estimator.predict(crops[1].tolist()), want[1:], rtol=1e-6)
    padded = np.zeros((2, 12, 3), np.float32)
    padded[0, :9], padded[1] = crops
    mask = np.zeros((2, 12), bool)
    mask[0, :9] = mask[1] = True
    padded[0, 9:] = 5.0  # far-off rows the mask must drop
    np.testing.assert_allclose(estimator.predict(padded, mask), want, rtol=1e-6)
    np.testing.assert_allclose(estimator.predict(padded[1:]), want[1:], rtol=1e-6)  # (1, N, 3) without a mask
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\) or \(B, N, 3\), got \(2, 3, 20, 3\)"):
        estimator.predict(np.zeros((2, 3, 20, 3), np.float32))
    for bad in (np.zeros(3, np.float32), [0.1, 0.2, 0.3]):  # one point as a flat vector
        with pytest.raises(ValueError, match=r"points must have shape \(N, 3\) or \(B, N, 3\), got \(3,\)"):
            estimator.predict(bad)
    for shape in ((2, 12, 2), (2, 12, 4)):
        with pytest.raises(ValueError, match=rf"got \({shape[0]}, 12, {shape[2]}\)"):
            estimator.predict(np.zeros(shape, np.float32))
    with pytest.raises(ValueError, match="mask applies to a padded"):
        estimator.predict(crops, np.ones((2, 12), bool))
    for shape in ((2, 11), (2, 13), (3, 12), (12, 2)):
        with pytest.raises(
            ValueError, match=rf"mask must have shape \(2, 12\) \(B, N\), got \({shape[0]}, {shape[1]}\)"
        ):
            estimator.predict(padded, np.ones(shape, bool))
    with pytest.raises(ValueError, match=r"crop 1 must have shape"):
        estimator.predict([crops[0], crops[1][:, :2]])
    with pytest.raises(FileNotFoundError, match="crop .*missing.npz does not exist"):
        estimator.predict([tmp_path / "missing.npz"])
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="is not a readable crop .npz"):
        estimator.predict([broken])
    with pytest.raises(ValueError, match="no crops given"):
        estimator.predict([])
    pickled = tmp_path / "pickled.npz"  # an object array would run pickle code on load: refused
    np.savez(pickled, points=np.array([crops[0]], dtype=object))
    with pytest.raises(ValueError, match="pickled.npz is not a readable crop .npz .*Object arrays cannot be loaded"):
        estimator.predict([pickled])


def test_units_warning_names_the_crop(tmp_path):
    from greenhouse_vision.datasets.crops import Crop, save_crop

    estimator = VolumeEstimator(volume_graph(tmp_path / "v.onnx", num_points=64), providers=["cpu"])
    metres = _crops(sizes=(9, 12))
    millimetres = metres[1] * 1000
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        estimator.predict([metres[0], millimetres])
    messages = [str(w.message) for w in caught if issubclass(w.category, UnitsWarning)]
    assert len(messages) == 1 and messages[0].startswith("crop 1: ")
    path = tmp_path / "mm.npz"
    save_crop(path, Crop(points=millimetres.astype(np.float64)))
    for given in ([metres[0], path], path):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            estimator.predict(given)
        messages = [str(w.message) for w in caught if issubclass(w.category, UnitsWarning)]
        assert len(messages) == 1 and messages[0].startswith(f"{path}: ")
    # the warning names the user's line, through predict, prepare and the package's own load
    for call in (estimator.predict, estimator.prepare, lambda c: load(estimator.path).predict(c)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            call([millimetres])
        (warning,) = [w for w in caught if issubclass(w.category, UnitsWarning)]
        assert warning.filename == __file__
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnitsWarning)
        estimator.predict(metres)  # metres: no warning
        with pytest.raises(UnitsWarning):
            estimator.predict(np.stack([millimetres, millimetres]))


def _calibration(bias=0.1, sigma=0.2):
    """A calibration without features: log(predicted / true) = bias, σ = sigma, a symmetric 90 % interval."""
    z = 1.6448536269514722
    return Calibration(
        method="graph",
        features=[],
        mean=[],
        scale=[],
        location=[bias],
        log_scale=[math.log(sigma)],
        lower=[-z],
        upper=[z],
        count=100,
    )


def test_intervals_apply_the_files_calibration(tmp_path):
    crops = _crops()
    estimator = VolumeEstimator(volume_graph(tmp_path / "v.onnx", calibration=_calibration()), providers=["cpu"])
    assert estimator.calibration == _calibration()
    out = estimator.intervals(crops)
    volume = _reference(crops, 64, 16, "repeat")
    np.testing.assert_allclose(out["volume"], volume, rtol=1e-5)
    np.testing.assert_allclose(out["calibrated"], volume * math.exp(-0.1), rtol=1e-5)
    np.testing.assert_allclose(out["lower"], volume * math.exp(-0.1 - 1.6448536 * 0.2), rtol=1e-5)
    np.testing.assert_allclose(out["upper"], volume * math.exp(-0.1 + 1.6448536 * 0.2), rtol=1e-5)
    lognormal_std = volume * math.exp(-0.1) * math.sqrt(math.expm1(0.2**2))
    np.testing.assert_allclose(out["std"], lognormal_std, rtol=1e-5)
    bare = VolumeEstimator(volume_graph(tmp_path / "bare.onnx"), providers=["cpu"])
    assert bare.calibration is None
    with pytest.raises(ValueError, match="carries no calibration"):
        bare.intervals(crops)


# ---------------------------------------------------------------------------------------------------- hybrid


def _flat_crop(size=30, seed=3):
    """A board: no real ellipsoid through it, so the soft fitter finds nothing."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.04, 0.04, (size, 2)), np.full(size, 0.6)]).astype(np.float32)


def _hybrid_reference(crops, seed=0):
    rng = np.random.default_rng(seed)
    points, mask = pad_crops(crops, 64, rng, "mask")
    maskf = mask.astype(np.float32)
    fit = SoftRansacNumpy(FITTER).fit(points, mask, maskf, np.full(len(crops), np.float32(0.002)), rng)
    regression = np.log(expected_volume(points, mask) * 1e6)
    mean = (points.astype(np.float64) * POINT_WEIGHTS).sum(-1)
    mean = (mean * mask).sum(1) / mask.sum(1)
    semiaxes = np.nan_to_num(fit.semiaxes, nan=0.01)
    terms = {
        "head_features": mean,
        "head_regression_log_volume": regression,
        "num_valid": mask.sum(1),
        "fit_volume": fit.volume,
        "fit_volume_std": fit.volume_std,
        "fit_semiaxes": semiaxes.sum(1),
        "fit_num_inliers": fit.num_inliers,
        "fit_found": fit.found.astype(float),
    }
    volume = 1e-6 * (1 + sum(HEAD_WEIGHTS[k] * np.asarray(v, np.float64) for k, v in terms.items()))
    fit_log = np.where(fit.found, np.log(np.maximum(fit.volume, 1e-30) * 1e6), np.nan)
    return volume, fit, regression, fit_log


def test_hybrid_runs_its_graph_twice_around_the_numpy_fitter(tmp_path):
    crops = _crops(sizes=(40, 25, 50)) + [_flat_crop()]
    estimator = VolumeEstimator(hybrid_graph(tmp_path / "h.onnx"), providers=["cpu"])
    assert estimator.fitter is not None and estimator.fitter.settings == FITTER
    want, fit, regression, fit_log = _hybrid_reference(crops)
    assert fit.found[:3].all() and not fit.found[3]  # both branches of the head are exercised
    out = estimator.outputs(crops)
    assert "point_weights" not in out  # per point: batches differ in width
    np.testing.assert_allclose(out["volume"], want, rtol=2e-5)
    np.testing.assert_allclose(out["aux_log_volume"], regression, rtol=1e-5)
    np.testing.assert_allclose(out["fit_log_volume"], fit_log, rtol=1e-6)
    found = fit.found  # the fit's log-volume is of cm³: exp gives the fit's volume × 10⁶ exactly
    np.testing.assert_allclose(np.exp(out["fit_log_volume"][found]), fit.volume[found] * 1e6, rtol=1e-12)
    assert np.isnan(out["fit_log_volume"][3]) and np.isnan(out["semiaxes"][3]).all()
    np.testing.assert_allclose(out["semiaxes"][:3], fit.semiaxes[:3], rtol=1e-6)
    # the placeholder the second pass gets for the network has MIN_POINTS points
    assert MIN_POINTS == 9
    # fixing the minimal samples reproduces a run: the same subsets give the same volumes
    feeds = estimator.prepare(crops[:2])
    subsets = np.stack([np.arange(9) + 3 * h for h in range(64)])[None].repeat(2, 0) % 25
    first = estimator.infer(feeds, subsets)
    second = estimator.infer(feeds, subsets)
    np.testing.assert_array_equal(first["volume"], second["volume"])
    assert first["point_weights"].shape == feeds["mask"].shape


def test_hybrid_batches_of_different_widths(tmp_path):
    crops = _crops(sizes=(40, 25, 50, 12, 30))  # batches of 2: widths 40, 50 and 30 (mask padding)
    estimator = VolumeEstimator(hybrid_graph(tmp_path / "h.onnx"), providers=["cpu"], batch_size=2)
    out = estimator.outputs(crops)
    assert set(out) == {"volume", "semiaxes", "fit_log_volume", "aux_log_volume"}
    assert out["volume"].shape == (5,) and out["semiaxes"].shape == (5, 3)
    rng = np.random.default_rng(0)
    want = []
    for start in range(0, 5, 2):
        batch = crops[start : start + 2]
        points, mask = pad_crops(batch, 64, rng, "mask")
        fit = SoftRansacNumpy(FITTER).fit(
            points, mask, mask.astype(np.float32), np.full(len(batch), np.float32(0.002)), rng
        )
        want.append(fit.volume)
    found = np.isfinite(out["fit_log_volume"])
    np.testing.assert_allclose(np.exp(out["fit_log_volume"][found]) * 1e-6, np.concatenate(want)[found], rtol=1e-5)


def test_hybrid_intervals_read_its_own_features(tmp_path):
    calibration = _calibration(bias=-0.05, sigma=0.3)
    calibration.features, calibration.mean, calibration.scale = ["disagreement"], [0.0], [1.0]
    calibration.location = [-0.05, 0.0]
    calibration.log_scale = [math.log(0.3), 0.0, 0.0]
    crops = _crops(sizes=(40, 25)) + [_flat_crop()]
    estimator = VolumeEstimator(hybrid_graph(tmp_path / "h.onnx", calibration=calibration), providers=["cpu"])
    out = estimator.intervals(crops)
    want = _hybrid_reference(crops)[0]
    np.testing.assert_allclose(out["calibrated"], want * math.exp(0.05), rtol=2e-5)
    plain = VolumeEstimator(volume_graph(tmp_path / "v.onnx", calibration=calibration), providers=["cpu"])
    with pytest.raises(ValueError, match=r"needs features \['disagreement'\]"):
        plain.intervals(crops)  # a plain regressor has no fit/regression disagreement


# ---------------------------------------------------------------------------------------------------- mildew


COLOURS = [(255, 0, 128), (0, 255, 0), (30, 200, 90), (250, 250, 250), (0, 0, 255)]


def _image(rgb, height=20, width=12):
    image = np.empty((height, width, 3), np.uint8)
    image[...] = rgb
    return image


def test_classifier_normalises_with_the_files_mean_and_std_in_rgb_order(tmp_path):
    classifier = MildewClassifier(classifier_graph(tmp_path / "m.onnx"), providers=["cpu"], batch_size=2)
    assert classifier.image_size == 8 and classifier.class_names == ["healthy", "mildew"]
    assert classifier.threshold == 0.6 and not classifier.trained
    images = [_image(c) for c in COLOURS]
    got = classifier.predict(images)
    np.testing.assert_allclose(got, [expected_probability(c) for c in COLOURS], rtol=1e-5)
    proba = classifier.predict_proba(images)
    assert proba.shape == (5, 2)
    np.testing.assert_allclose(proba.sum(1), 1, rtol=1e-6)
    np.testing.assert_allclose(proba[:, 1], got, rtol=1e-6)
    prepared = classifier.prepare(images[0])
    assert prepared.shape == (1, 3, 8, 8) and prepared.dtype == np.float32
    want = [(v / 255 - m) / s for v, m, s in zip(COLOURS[0], MEAN, STD)]
    np.testing.assert_allclose(prepared[0, :, 3, 3], want, rtol=1e-6)
    np.testing.assert_allclose(classifier.predict(np.stack(images)), got, rtol=1e-6)  # (B, H, W, 3)


def test_classifier_reads_image_files_as_rgb(tmp_path):
    import cv2

    classifier = MildewClassifier(classifier_graph(tmp_path / "m.onnx"), providers=["cpu"])
    path = tmp_path / "leaf.png"
    cv2.imwrite(str(path), _image(COLOURS[0])[..., ::-1])  # OpenCV writes BGR
    np.testing.assert_allclose(classifier.predict(path), [expected_probability(COLOURS[0])], rtol=1e-5)
    np.testing.assert_allclose(
        classifier.predict([str(path), _image(COLOURS[1])]),
        [expected_probability(COLOURS[0]), expected_probability(COLOURS[1])],
        rtol=1e-5,
    )


def test_classify_uses_the_files_threshold_inclusively(tmp_path):
    images = [_image(c) for c in COLOURS]
    p = MildewClassifier(classifier_graph(tmp_path / "m.onnx"), providers=["cpu"]).predict(images)
    at = float(p[2])  # a threshold exactly at one image's probability: that image is mildew
    classifier = MildewClassifier(classifier_graph(tmp_path / "t.onnx", threshold=at), providers=["cpu"])
    assert classifier.threshold == at
    np.testing.assert_array_equal(classifier.classify(images), p >= at)
    assert classifier.classify(images[2])[0]
    assert 0 < classifier.classify(images).sum() < len(images)
    # a file without a decision threshold falls back to 0.5
    path = classifier_graph(tmp_path / "d.onnx")
    model = onnx.load(path)
    kept = [(p.key, p.value) for p in model.metadata_props if p.key != "decision_threshold"]
    del model.metadata_props[:]
    for key, value in kept:
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, path)
    assert MildewClassifier(path, providers=["cpu"]).threshold == 0.5


def test_bad_images_say_what_is_wrong(tmp_path):
    classifier = MildewClassifier(classifier_graph(tmp_path / "m.onnx"), providers=["cpu"])
    with pytest.raises(ValueError, match=r"image 1 must be \(H, W, 3\) RGB, got shape \(4, 4\)"):
        classifier.predict([_image(COLOURS[0]), np.zeros((4, 4), np.uint8)])
    with pytest.raises(ValueError, match=r"image 0 must be \(H, W, 3\) RGB, got shape \(4, 4\); convert grey"):
        classifier.predict(np.zeros((4, 4), np.uint8))  # one grey image, named as one
    for shape in ((4, 4, 2), (4, 4, 4), (4, 4, 3, 1)):  # two channels, RGBA, a stray axis
        with pytest.raises(
            ValueError, match=rf"image 1 must be \(H, W, 3\) RGB, got shape \({', '.join(map(str, shape))}\)"
        ):
            classifier.predict([_image(COLOURS[0]), np.zeros(shape, np.uint8)])
    for dtype in (np.float32, np.int8, np.uint16, np.int64):
        with pytest.raises(ValueError, match=rf"image 0 must be uint8 RGB \(0–255\), got {np.dtype(dtype).name}"):
            classifier.predict(np.zeros((4, 4, 3), dtype))
    with pytest.raises(FileNotFoundError, match="image .*nope.jpg does not exist"):
        classifier.predict(str(tmp_path / "nope.jpg"))
    with pytest.raises(ValueError, match="no images given"):
        classifier.predict_proba([])


# ---------------------------------------------------------------------------------------------------- files


def test_load_picks_the_class_and_refuses_the_wrong_one(tmp_path):
    volume, mildew = volume_graph(tmp_path / "v.onnx"), classifier_graph(tmp_path / "m.onnx")
    assert type(load(volume)) is VolumeEstimator and type(load(mildew)) is MildewClassifier
    assert load(volume, batch_size=3).batch_size == 3
    with pytest.raises(ValueError, match="holds a 'volume' model; use VolumeEstimator for it"):
        MildewClassifier(volume)
    with pytest.raises(ValueError, match="holds a 'mildew' model; use MildewClassifier for it"):
        VolumeEstimator(mildew)
    model = OnnxModel(mildew, providers=["cpu"])  # the base class takes any task
    assert model.input_names == ["image"] and model.output_names == ["probabilities"]
    assert model.provider == "CPUExecutionProvider" and model.threads is None and not model.trained
    assert repr(model) == f"OnnxModel({mildew!r}, provider='CPUExecutionProvider')"
    assert VolumeEstimator(volume).trained  # files without the key were trained


@pytest.mark.skipif("CUDAExecutionProvider" in onnxruntime.get_available_providers(), reason="CUDA is present")
def test_cuda_asked_for_but_absent_warns_at_the_users_line(tmp_path):
    path = volume_graph(tmp_path / "v.onnx")
    for make in (lambda: VolumeEstimator(path, providers=["cuda", "cpu"]), lambda: create_session(path, ["cuda"])):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            made = make()
        (warning,) = [w for w in caught if "CUDA was asked for" in str(w.message)]
        assert warning.category is RuntimeWarning and warning.filename == __file__
        assert (made.provider if isinstance(made, OnnxModel) else made.get_providers()[0]) == "CPUExecutionProvider"


def test_sessions(tmp_path):
    path = volume_graph(tmp_path / "v.onnx")
    session = create_session(path, ["cpu"], threads=1)
    assert session.get_providers() == ["CPUExecutionProvider"]
    assert VolumeEstimator(path, threads=1).threads == 1
    assert create_session(path).get_providers()[-1] == "CPUExecutionProvider"  # CPU always last
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        create_session(path)  # the default providers never warn, CUDA or not
    with pytest.raises(ValueError, match=r"unknown providers \['tpu'\]; valid providers: \['cuda', 'cpu'\]"):
        create_session(path, ["cpu", "tpu"])
    for threads in (1, 2):
        options = create_session(path, ["cpu"], threads=threads).get_session_options()
        assert (options.intra_op_num_threads, options.inter_op_num_threads) == (threads, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        create_session(path, ["cpu"])  # CPU asked for: no warning about CUDA
    with pytest.raises(ValueError, match="threads must be ≥ 1, got 0"):
        create_session(path, ["cpu"], threads=0)
    with pytest.raises(FileNotFoundError, match="ONNX model .*missing.onnx does not exist"):
        create_session(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00\x01 not protobuf")
    with pytest.raises(ValueError, match="junk.onnx is not a loadable ONNX model"):
        create_session(junk)


def _frame_with_a_stripe(height=1080, width=1920, stripe=200):
    """A robot-sized frame of one colour with a stripe of another along its right edge (beyond a centre crop)."""
    frame = _image(COLOURS[1], height, width)
    frame[:, width - stripe :] = COLOURS[0]
    return frame


def test_tiles_cover_the_whole_frame_and_the_frame_takes_their_maximum(tmp_path):
    from greenhouse_vision import load

    frame = _frame_with_a_stripe()
    cropped = load(classifier_graph(tmp_path / "c.onnx", resize="centre_crop"))
    # the thesis's centre crop never sees the right-edge stripe: the frame reads as its background colour
    assert cropped.predict(frame)[0].p_mildew == pytest.approx(expected_probability(COLOURS[1]), rel=1e-5)
    whole = load(classifier_graph(tmp_path / "l.onnx", resize="letterbox"))
    [result] = whole.predict(frame)
    assert result.resize == "letterbox" and result.p_mildew > expected_probability(COLOURS[1]) + 0.01
    tiles = whole.predict(frame, tiles=2)
    assert [t.box for t in tiles] == [[0, 0, 1080, 1080], [840, 0, 1920, 1080]]
    assert all(t.frame == "image 0" for t in tiles) and tiles[1].source == "image 0#tile1"
    assert tiles[0].p_mildew == pytest.approx(expected_probability(COLOURS[1]), rel=1e-5)  # background only
    assert tiles[1].p_mildew > tiles[0].p_mildew and tiles[0].resize is None  # square tiles: no resize choice
    from greenhouse_vision.predict import frame_maxima

    [row] = frame_maxima(tiles)
    assert row["p_mildew_max"] == tiles[1].p_mildew and row["box"] == "840 0 1920 1080" and row["tiles"] == 2
    with pytest.raises(ValueError, match="tiles must be ≥ 1"):
        whole.predict(frame, tiles=0)
    empty = whole.predict([np.zeros((0, 0, 3), np.uint8), frame])  # an empty image loses only itself
    assert empty[0].p_mildew is None and "empty (0×0 pixels)" in empty[0].reason and empty[1].p_mildew is not None


def test_gv_predict_tiles_writes_a_row_per_tile_and_the_frames_maximum(tmp_path, capsys):
    import csv
    import json

    import cv2

    from greenhouse_vision.predict import main

    model = classifier_graph(tmp_path / "l.onnx", resize="letterbox")
    photo = tmp_path / "frame.png"
    cv2.imwrite(str(photo), _frame_with_a_stripe()[..., ::-1])
    assert main(["--model", model, str(photo), "--tiles", "3", "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    rows = list(csv.DictReader((tmp_path / "out" / "predictions.csv").open()))
    assert len(rows) == 6 and {r["frame"] for r in rows} == {str(photo)}
    frames = json.loads((tmp_path / "out" / "frames.json").read_text())
    assert frames[0]["tiles"] == 6 and frames[0]["p_mildew_max"] == max(float(r["p_mildew"]) for r in rows)
    assert frames[0]["box"].split()[2] == "1920"  # a tile on the right edge, where the stripe is
    assert "max P(mildew)" in capsys.readouterr().out
    assert main(["--model", model, str(photo), "--out", str(tmp_path / "whole"), "--no-progress"]) == 0
    assert "1 of 1 photos are not square: each was classified whole, letterbox" in capsys.readouterr().out
    assert main(["--model", model, str(photo), "--tiles", "0", "--out", str(tmp_path / "bad")]) == 2
    assert "--tiles must be ≥ 1" in capsys.readouterr().err
