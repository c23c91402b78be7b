"""Data pipeline: LeRobot-format datasets, feature mapping, transforms, normalization, loader.

See docs/data.md for the formats, the batch dict and the resume semantics.
"""

from driftjax.data.features import LIBERO, FeatureMap, detect_feature_map, open_dataset
from driftjax.data.lerobot import DatasetError, EpisodeInfo, LeRobotDataset, LeRobotWriter, read_info
from driftjax.data.loader import DataLoader
from driftjax.data.normalize import (
    FeatureStats,
    NormStats,
    compute_norm_stats,
    load_norm_stats,
    normalize,
    save_norm_stats,
    unnormalize,
)
from driftjax.data.transforms import MODEL_DIM, chunk_indices, pad_to_dim, prepare_observation, resize_image

__all__ = [
    "LIBERO",
    "MODEL_DIM",
    "DataLoader",
    "DatasetError",
    "EpisodeInfo",
    "FeatureMap",
    "FeatureStats",
    "LeRobotDataset",
    "LeRobotWriter",
    "NormStats",
    "chunk_indices",
    "compute_norm_stats",
    "detect_feature_map",
    "load_norm_stats",
    "normalize",
    "open_dataset",
    "pad_to_dim",
    "prepare_observation",
    "read_info",
    "resize_image",
    "save_norm_stats",
    "unnormalize",
]
