"""Data pipeline: LeRobot-format datasets, feature mapping, transforms, normalization, loader."""

from driftjax.data.lerobot import DatasetError, EpisodeInfo, LeRobotDataset, LeRobotWriter

__all__ = ["DatasetError", "EpisodeInfo", "LeRobotDataset", "LeRobotWriter"]
