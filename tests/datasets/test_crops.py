import numpy as np
import pytest
import torch

from greenhouse_vision.datasets import Crop, CropDataset, CropError, collate_crops, find_crops, load_crop, save_crop


def test_npz_round_trip(tmp_path):
    crop = Crop(
        points=np.random.default_rng(0).normal(size=(30, 3)),
        colors=np.zeros((30, 3), np.uint8),
        volume=1.2e-4,
        center=np.ones(3),
        semiaxes=np.array([0.03, 0.02, 0.01]),
        rotation=np.eye(3),
        inlier=np.ones(30, bool),
        fruit="tomato",
        object_id="T07",
        frame_id="000123",
    )
    path = save_crop(tmp_path / "a" / "crop.npz", crop)
    loaded = load_crop(path)
    np.testing.assert_allclose(loaded.points, crop.points, rtol=1e-6)
    assert loaded.volume == pytest.approx(1.2e-4) and loaded.fruit == "tomato" and loaded.object_id == "T07"
    assert loaded.frame_id == "000123" and loaded.has_ellipsoid and loaded.path == str(path)


def test_point_cloud_files_with_labels(tmp_path):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.random.default_rng(1).normal(size=(40, 3)))
    o3d.io.write_point_cloud(str(tmp_path / "f1.ply"), cloud)
    o3d.io.write_point_cloud(str(tmp_path / "f2.pcd"), cloud)
    (tmp_path / "labels.csv").write_text("file,volume_cm3\nf1.ply,150.5\n")
    dataset = CropDataset(tmp_path)
    assert [p.name for p in dataset.files] == ["f1.ply", "f2.pcd"]
    assert dataset[0].volume == pytest.approx(150.5e-6) and dataset[1].volume is None
    assert dataset[0].points.shape == (40, 3)


def test_unreadable_and_malformed_files_name_the_file(tmp_path):
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(CropError, match="broken.npz"):
        load_crop(tmp_path / "broken.npz")
    np.savez(tmp_path / "nopoints.npz", volume=1.0)
    with pytest.raises(CropError, match="missing required key 'points'"):
        load_crop(tmp_path / "nopoints.npz")
    np.savez(tmp_path / "flat.npz", points=np.zeros((5, 2)))
    with pytest.raises(CropError, match=r"shape \(N, 3\)"):
        load_crop(tmp_path / "flat.npz")
    (tmp_path / "empty.ply").write_text("")
    with pytest.raises(CropError, match="empty.ply"):
        load_crop(tmp_path / "empty.ply")
    with pytest.raises(CropError, match="unsupported crop format"):
        load_crop(tmp_path / "x.txt")
    with pytest.raises(FileNotFoundError):
        find_crops(tmp_path / "missing")


def test_collate_pads_and_masks():
    crops = [Crop(points=np.ones((n, 3)), volume=v) for n, v in ((3, 1e-4), (5, None))]
    batch = collate_crops(crops)
    assert batch["points"].shape == (2, 5, 3)
    assert batch["mask"].tolist() == [[True] * 3 + [False] * 2, [True] * 5]
    assert batch["points"][0, 3:].abs().sum() == 0
    assert batch["volume"][0] == pytest.approx(1e-4) and torch.isnan(batch["volume"][1])
    assert torch.isnan(batch["center"]).all()
