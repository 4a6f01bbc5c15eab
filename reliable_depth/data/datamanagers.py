"""The stock datamanagers, typed to the shared ReliableDepthDataset (nothing else overridden)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.data.datamanagers.parallel_datamanager import ParallelDataManager, ParallelDataManagerConfig

from reliable_depth.data.dataset import ReliableDepthDataset


class ReliableDepthFullImageDatamanager(FullImageDatamanager[ReliableDepthDataset]):
    """Full images (Splatfacto) with depth targets and reliability masks."""


@dataclass
class ReliableDepthFullImageDatamanagerConfig(FullImageDatamanagerConfig):
    _target: Type = field(default_factory=lambda: ReliableDepthFullImageDatamanager)


class ReliableDepthParallelDataManager(ParallelDataManager[ReliableDepthDataset]):
    """Ray batches (NeRF methods) with per-ray depth targets and reliability masks."""


@dataclass
class ReliableDepthParallelDataManagerConfig(ParallelDataManagerConfig):
    _target: Type = field(default_factory=lambda: ReliableDepthParallelDataManager)
