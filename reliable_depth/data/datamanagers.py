"""The stock datamanagers, typed to the shared ReliableDepthDataset (nothing else overridden)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig

from reliable_depth.data.dataset import ReliableDepthDataset


class ReliableDepthFullImageDatamanager(FullImageDatamanager[ReliableDepthDataset]):
    """Full images (Splatfacto) with depth targets and reliability masks."""


@dataclass
class ReliableDepthFullImageDatamanagerConfig(FullImageDatamanagerConfig):
    _target: Type = field(default_factory=lambda: ReliableDepthFullImageDatamanager)


class ReliableDepthRayDataManager(VanillaDataManager[ReliableDepthDataset]):
    """Ray batches (NeRF methods): every per-pixel key becomes per-ray [N, 1] through the pixel sampler."""


@dataclass
class ReliableDepthRayDataManagerConfig(VanillaDataManagerConfig):
    _target: Type = field(default_factory=lambda: ReliableDepthRayDataManager)
