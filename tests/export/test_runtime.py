import json
import subprocess
import sys
import warnings

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from greenhouse_vision.datasets.crops import Crop, save_crop
from greenhouse_vision.export.metadata import MetadataError
from greenhouse_vision.export.onnx_export import _example_clouds
from greenhouse_vision.export.runtime import MildewClassifier, VolumeEstimator, create_session, load
from greenhouse_vision.preprocess import PADDINGS, pad_crops
from greenhouse_vision.trainers.evaluation import RegressorMethod, _resample
from greenhouse_vision.trainers.mildew import classify_images
from greenhouse_vision.trainers.tasks import load_model

from .conftest import ROOT

pytestmark = pytest.mark.slow  # trains and exports models (session fixtures)


def _ragged_crops(seed=0):
    clouds = _example_clouds([(1, 9), (1, 130), (1, 830)], seed)
    return [points[0].numpy() for points, _ in clouds]


def test_volume_runtime_matches_torch(volume_onnx, volume_checkpoint, tmp_path):
    _, result = volume_onnx
    crops = _ragged_crops()
    estimator = VolumeEstimator(result.path, providers=["cpu"], threads=2)
    assert estimator.provider == "CPUExecutionProvider" and estimator.num_points == 64
    model = load_model(volume_checkpoint).network
    # every crop is resampled to num_points (64), as in training: the 830-point one to a random subset, the
    # 9-point one to each of its points 7 or 8 times; feed torch the same points
    feeds = estimator.prepare(crops)
    assert feeds["points"].shape == (3, 64, 3) and feeds["mask"].all()
    rows, counts = np.unique(feeds["points"][0], axis=0, return_counts=True)
    assert len(rows) == 9 and set(counts.tolist()) == {7, 8}
    np.testing.assert_array_equal(np.unique(crops[0], axis=0), rows)
    with torch.no_grad():
        expected = model(torch.from_numpy(feeds["points"]), torch.from_numpy(feeds["mask"]))["volume"].numpy()
    got = estimator.run(feeds)["volume"]
    np.testing.assert_allclose(got * 1e6, expected * 1e6, rtol=1e-5, atol=1e-4)  # cm³
    # every accepted input form gives the same volumes for crops no larger than num_points
    small = crops[:1] + [crops[1][:50]]
    volumes = estimator.predict(small)
    assert volumes.dtype == np.float64 and volumes.shape == (2,) and (volumes > 0).all()
    paths = []
    for i, crop in enumerate(small):
        paths.append(tmp_path / f"crop{i}.npz")
        save_crop(paths[-1], Crop(points=crop.astype(np.float64)))
    np.testing.assert_allclose(estimator.predict(paths), volumes, rtol=1e-5)
    np.testing.assert_allclose(estimator.predict([{"points": c} for c in small]), volumes, rtol=1e-5)
    np.testing.assert_allclose(estimator.predict(small[1]), volumes[1:], rtol=1e-5)
    padded = np.zeros((2, 50, 3), np.float32)
    mask = np.zeros((2, 50), bool)
    for i, crop in enumerate(small):
        padded[i, : len(crop)], mask[i, : len(crop)] = crop, True
    np.testing.assert_allclose(estimator.predict(padded, mask), volumes, rtol=1e-5)
    # evaluate.py's torch path gives the network the same points (even repeats up to num_points, not a mask)
    for padding in PADDINGS:
        want_points, want_mask = pad_crops(small, 64, np.random.default_rng(0), padding)
        got_points, got_mask = _resample(torch.from_numpy(padded), torch.from_numpy(mask), 64, padding, None)
        np.testing.assert_array_equal(got_points.numpy(), want_points)
        np.testing.assert_array_equal(got_mask.numpy(), want_mask)
    assert estimator.padding == "repeat"
    assert pad_crops(small, 64, np.random.default_rng(0), "mask")[1].sum(1).tolist() == [9, 50]  # padded, masked
    fit = RegressorMethod(model)(torch.from_numpy(padded).double(), torch.from_numpy(mask))
    np.testing.assert_allclose(fit.volume.numpy(), volumes, rtol=1e-5)
    volume, semiaxes = estimator.predict(small, return_semiaxes=True)
    assert semiaxes.shape == (2, 3)


def test_a_large_crop_gets_one_volume_in_any_call_thread_or_tool(volume_onnx, volume_checkpoint):
    """The 830-point crop is subsampled to 64 points from its own seed: ten calls, four threads, the torch
    checkpoint through the API and gv-evaluate's regressor path give it one volume."""
    from concurrent.futures import ThreadPoolExecutor

    from greenhouse_vision.api import load as load_api
    from greenhouse_vision.models.fitter import crop_seed

    _, result = volume_onnx
    crop = _ragged_crops()[2]
    assert len(crop) > 64
    estimator = VolumeEstimator(result.path, providers=["cpu"])
    first = estimator.predict(crop)
    assert all(np.array_equal(estimator.predict(crop), first) for _ in range(9))
    with ThreadPoolExecutor(4) as pool:
        assert all(np.array_equal(v, first) for v in pool.map(lambda _: estimator.predict(crop), range(8)))
    checkpoint = load_api(volume_checkpoint)
    (answer,) = checkpoint.predict(crop)
    assert answer.volume_cm3 == pytest.approx(first[0] * 1e6, rel=1e-4)
    padded = torch.from_numpy(crop.astype(np.float64))[None]
    seeds = torch.tensor([crop_seed(crop, 0)])
    fit = RegressorMethod(load_model(volume_checkpoint).network)(
        padded, torch.ones(1, len(crop), dtype=bool), None, seeds
    )
    assert float(fit.volume[0]) * 1e6 == pytest.approx(first[0] * 1e6, rel=1e-4)


def test_classifier_runtime_matches_training_preprocessing(mildew_onnx, mildew_checkpoint, leaf_folder):
    _, result = mildew_onnx
    classifier = MildewClassifier(result.path, providers=["cpu"])
    expected = classify_images(mildew_checkpoint, leaf_folder, progress=False)
    paths = [item["path"] for item in expected["images"]][:6]
    got = classifier.predict(paths)
    np.testing.assert_allclose(got, [item["p_mildew"] for item in expected["images"]][:6], atol=1e-5)
    probabilities = classifier.predict_proba(paths)
    np.testing.assert_allclose(probabilities.sum(1), 1.0, atol=1e-6)
    assert classifier.classify(paths).tolist() == (got >= classifier.threshold).tolist()
    # a camera frame of any aspect is letterboxed and resized like training images
    frame = np.random.default_rng(0).integers(0, 256, (120, 200, 3), dtype=np.uint8)
    assert classifier.prepare(frame).shape == (1, 3, 64, 64)
    assert classifier.predict([frame, frame]).shape == (2,)


def test_runtime_imports_and_predicts_without_torch(volume_onnx, mildew_onnx, leaf_folder):
    crops = [c.tolist() for c in _ragged_crops()[:2]]
    root = leaf_folder.parent if leaf_folder.is_file() else leaf_folder  # a labels.csv or a class folder
    image = sorted(p for p in root.rglob("*") if p.suffix.lower() in {".png", ".jpg", ".jpeg"})[0]
    script = f"""
import json, sys
sys.modules["torch"] = None  # any torch import now fails
import numpy as np
from greenhouse_vision.export.runtime import MildewClassifier, VolumeEstimator
crops = [np.array(c, np.float32) for c in json.loads(sys.argv[1])]
volume = VolumeEstimator({str(volume_onnx[1].path)!r}).predict(crops)
p = MildewClassifier({str(mildew_onnx[1].path)!r}).predict([{str(image)!r}])
loaded = sys.modules.get("torch") is not None
print(json.dumps({{"volume": volume.tolist(), "p": p.tolist(), "torch": loaded}}))
"""
    out = subprocess.run(
        [sys.executable, "-c", script, json.dumps(crops)], capture_output=True, text=True, cwd=ROOT, check=True
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["torch"] is False
    expected = VolumeEstimator(volume_onnx[1].path).predict([np.array(c, np.float32) for c in crops])
    np.testing.assert_allclose(result["volume"], expected, rtol=1e-5)
    assert 0.0 <= result["p"][0] <= 1.0


def test_an_export_carries_its_checkpoints_identity(volume_onnx, volume_checkpoint):
    from greenhouse_vision.api import model_identity
    from greenhouse_vision.resources import file_sha256

    _, result = volume_onnx
    assert model_identity(result.path) == model_identity(volume_checkpoint) == file_sha256(volume_checkpoint)


def test_load_picks_the_class(volume_onnx, mildew_onnx):
    assert isinstance(load(volume_onnx[1].path), VolumeEstimator)
    assert isinstance(load(mildew_onnx[1].path), MildewClassifier)
    with pytest.raises(ValueError, match="holds a 'volume' model; use VolumeEstimator"):
        MildewClassifier(volume_onnx[1].path)


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        VolumeEstimator(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"definitely not protobuf")
    with pytest.raises(ValueError, match="not a loadable ONNX model"):
        VolumeEstimator(junk)
    # a valid ONNX graph without our metadata
    node = onnx.helper.make_node("Identity", ["x"], ["y"])
    graph = onnx.helper.make_graph(
        [node],
        "plain",
        [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
        [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])],
    )
    plain = tmp_path / "plain.onnx"
    onnx.save(onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 18)]), str(plain))
    with pytest.raises(MetadataError, match="no greenhouse-vision metadata"):
        load(plain)
    with pytest.raises(ValueError, match="valid providers"):
        create_session(plain, ["tpu"])
    with pytest.raises(ValueError, match="threads must be"):
        create_session(plain, ["cpu"], threads=0)


def test_bad_points(volume_onnx):
    estimator = VolumeEstimator(volume_onnx[1].path, providers=["cpu"])
    good = _ragged_crops()[1]
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        estimator.predict([good[:, :2]])
    with pytest.raises(ValueError, match=r"\(N, 3\) or \(B, N, 3\)"):
        estimator.predict(np.zeros((2, 3, 20, 3)))
    bad = good.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="crop 1 has 1 points with NaN"):
        estimator.predict([good, bad])
    with pytest.raises(ValueError, match="at least 9"):
        estimator.predict(good[:5])
    with pytest.raises(ValueError, match=r"mask must have shape \(2, 130\)"):
        estimator.predict(np.stack([good, good]), np.ones((2, 7), bool))
    with pytest.raises(ValueError, match="no crops"):
        estimator.predict([])


def test_bad_images(mildew_onnx, tmp_path):
    classifier = MildewClassifier(mildew_onnx[1].path, providers=["cpu"])
    with pytest.raises(ValueError, match=r"must be \(H, W, 3\) RGB, got shape \(40, 40\)"):
        classifier.predict([np.zeros((40, 40), np.uint8)])
    with pytest.raises(ValueError, match=r"got shape \(40, 40, 4\)"):
        classifier.predict(np.zeros((40, 40, 4), np.uint8))
    with pytest.raises(ValueError, match="must be uint8"):
        classifier.predict(np.zeros((40, 40, 3), np.float32))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        classifier.predict(tmp_path / "missing.jpg")
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"no jpeg here")
    with pytest.raises(ValueError, match="cannot read image"):
        classifier.predict(broken)
    with pytest.raises(ValueError, match="no images"):
        classifier.predict([])


@pytest.mark.skipif("CUDAExecutionProvider" in onnxruntime.get_available_providers(), reason="CUDA is present")
def test_cuda_asked_for_but_absent_warns_and_runs_on_cpu(volume_onnx):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        estimator = VolumeEstimator(volume_onnx[1].path, providers=["cuda", "cpu"])
    assert any("CUDA was asked for" in str(w.message) for w in caught)
    assert estimator.provider == "CPUExecutionProvider"
    assert estimator.predict(_ragged_crops()[:1]).shape == (1,)


def test_classifier_runtime_normalises_known_pixels_as_training_did(mildew_onnx):
    from greenhouse_vision.datasets.leaves import IMAGENET_MEAN, IMAGENET_STD

    _, result = mildew_onnx
    classifier = MildewClassifier(result.path)
    assert list(classifier.preprocessing["mean"]) == pytest.approx(IMAGENET_MEAN)
    assert list(classifier.preprocessing["std"]) == pytest.approx(IMAGENET_STD)
    size = classifier.image_size
    image = np.zeros((size, size, 3), np.uint8)
    image[..., 0], image[..., 2] = 255, 128  # red full, blue half: RGB order and mean/std order both show
    got = classifier.prepare(image)[0, :, 0, 0]
    expected = [(1.0 - IMAGENET_MEAN[0]) / IMAGENET_STD[0], -IMAGENET_MEAN[1] / IMAGENET_STD[1]]
    expected.append((128 / 255 - IMAGENET_MEAN[2]) / IMAGENET_STD[2])
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_runtime_parity_with_torch_fails_when_preprocessing_is_perturbed(mildew_checkpoint, leaf_folder, tmp_path):
    """A one-step classifier barely reacts to its input, so "runtime ≈ torch" would hold for any preprocessing:
    sharpen its last layer until P(mildew) spans most of [0, 1] on the leaves, then parity must hold as
    exported and fail with mean/std swapped or BGR order."""
    from greenhouse_vision.datasets.leaves import LeafImages, index_images
    from greenhouse_vision.export.onnx_export import export_onnx, from_checkpoint

    exportable = from_checkpoint(mildew_checkpoint)
    head = [m for m in exportable.module.modules() if isinstance(m, torch.nn.Linear)][-1]
    records = index_images(leaf_folder, {"negative": ["healthy"], "positive": ["powdery_mildew"]})[:8]
    preprocessing = exportable.metadata["preprocessing"]
    loader = LeafImages(records, preprocessing["image_size"], mean=preprocessing["mean"], std=preprocessing["std"])
    batch = torch.stack([loader[i][0] for i in range(len(records))])
    with torch.no_grad():
        features = {}
        hook = head.register_forward_hook(lambda module, args, out: features.setdefault("x", args[0]))
        exportable.module(batch)
        hook.remove()
        # logits = 2 · standardised projection of the features on their first principal direction: spread wide
        x = features["x"] - features["x"].mean(0)
        direction = torch.linalg.svd(x, full_matrices=False).Vh[0]
        scale = 2.0 / (x @ direction).std()
        head.weight.zero_()
        head.weight[1] = direction * scale
        head.bias.zero_()
        head.bias[1] = -float(features["x"].mean(0) @ direction * scale)
        want = exportable.module(batch)[:, 1].numpy()
    assert np.ptp(want) > 0.4  # the output now depends strongly on the input
    path = export_onnx(exportable, tmp_path / "sharp.onnx").path
    classifier = MildewClassifier(path, providers=["cpu"])
    paths = [r.path for r in records]
    # The sharp head amplifies float32 noise, by how much depends on the (not bit-reproducible) training run: the
    # runtime-vs-torch gap was 1e-5 to 2.7e-3 over eight runs, a perturbation's 0.008 to 0.45. So parity within
    # 5e-3, and each perturbation at least that far off and 5× further than this run's own gap.
    tolerance = 5e-3
    gap = np.abs(classifier.predict(paths) - want).max()
    assert gap <= tolerance, gap
    classifier.preprocessing = {**preprocessing, "mean": preprocessing["std"], "std": preprocessing["mean"]}
    swapped = np.abs(classifier.predict(paths) - want).max()
    assert swapped > max(tolerance, 5 * gap), (swapped, gap)  # swapped mean and std: parity fails
    classifier.preprocessing = preprocessing
    from greenhouse_vision.preprocess import read_image

    bgr = [read_image(p)[..., ::-1].copy() for p in paths]
    reordered = np.abs(classifier.predict(bgr) - want).max()
    assert reordered > max(tolerance, 5 * gap), (reordered, gap)  # BGR order: parity fails
    assert classifier.resize == "letterbox" and any(read_image(p).shape[0] != read_image(p).shape[1] for p in paths)
    classifier.resize = "centre_crop"  # non-square photos: another resize than training's breaks parity too
    cropped = np.abs(classifier.predict(paths) - want).max()
    assert cropped > max(tolerance, 5 * gap), (cropped, gap)
