"""Datasets: fruit crops (synthetic and real), and later RGB-D ingestion and leaf images."""

from greenhouse_vision.datasets.crops import (
    Crop,
    CropDataset,
    CropError,
    collate_crops,
    find_crops,
    load_crop,
    save_crop,
)

__all__ = ["Crop", "CropDataset", "CropError", "collate_crops", "find_crops", "load_crop", "load_crops", "save_crop"]
