"""Stereo data: file formats, dataset readers, the synthetic scene generator and augmentations."""

from model.data.augment import (
    AugmentConfig,
    Augmenter,
    chromatic_jitter,
    half_resolution,
    random_crop,
    right_occlusion,
)
from model.data.datasets import (
    ETH3DDataset,
    FileListDataset,
    KittiDataset,
    ListFileDataset,
    MiddleburyDataset,
    MotorcycleDataset,
    SceneFlowDataset,
    StereoDataset,
    SyntheticDataset,
    build_dataset,
)
from model.data.io import (
    read_disparity,
    read_image,
    read_kitti_disparity,
    read_pfm,
    sanitize_disparity,
    write_kitti_disparity,
    write_pfm,
)
from model.data.stream import TrainStream, collate_samples, sample_to_tensors
from model.data.synthetic import SyntheticConfig, SyntheticScene, generate_scene
from model.data.types import StereoSample

__all__ = [
    "AugmentConfig",
    "Augmenter",
    "ETH3DDataset",
    "FileListDataset",
    "KittiDataset",
    "ListFileDataset",
    "MiddleburyDataset",
    "MotorcycleDataset",
    "SceneFlowDataset",
    "StereoDataset",
    "StereoSample",
    "SyntheticConfig",
    "SyntheticDataset",
    "SyntheticScene",
    "TrainStream",
    "build_dataset",
    "chromatic_jitter",
    "collate_samples",
    "generate_scene",
    "half_resolution",
    "random_crop",
    "read_disparity",
    "read_image",
    "read_kitti_disparity",
    "read_pfm",
    "right_occlusion",
    "sample_to_tensors",
    "sanitize_disparity",
    "write_kitti_disparity",
    "write_pfm",
]
