"""The stock datamanagers, typed to the shared ReliableDepthDataset (which works with any nerfstudio dataparser),
plus the viewer's initial camera at a training view."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Literal, Optional, Tuple, Type

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.viewer.viewer_elements import ViewerControl

from reliable_depth.data.dataset import ReliableDepthDataset


def viewer_pose(camera: Cameras) -> Tuple[np.ndarray, np.ndarray, float]:
    """Viser camera position (viewer units), orientation (wxyz, OpenCV axes) and vertical FOV (radians) of one
    nerfstudio camera: how nerfstudio's viewer draws a training camera's frustum, plus its FOV."""
    import viser.transforms as vtf
    from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO

    c2w = camera.camera_to_worlds.reshape(3, 4).double().cpu().numpy()
    wxyz = (vtf.SO3.from_matrix(c2w[:3, :3]) @ vtf.SO3.from_x_radians(np.pi)).wxyz  # OpenGL -> OpenCV axes
    fov = 2 * math.atan(float(camera.height.reshape(-1)[0]) / (2 * float(camera.fy.reshape(-1)[0])))
    return c2w[:3, 3] * VISER_NERFSTUDIO_SCALE_RATIO, np.asarray(wxyz), fov


class TrainViewStart(ViewerControl):
    """Starts every viewer client at one training view with its vertical FOV (viser's default: 75 degrees from an
    arbitrary pose, where a KITTI view, 29 degrees tall, is a thin band). nerfstudio's viewer sets up every
    ViewerControl it finds on the pipeline, which includes the datamanager's attributes."""

    def __init__(self, camera: Cameras) -> None:
        self.camera = camera

    def _setup(self, viewer) -> None:
        super()._setup(viewer)
        self.viser_server.on_client_connect(self.move_client)

    def move_client(self, client) -> None:
        position, wxyz, fov = viewer_pose(self.camera)
        with client.atomic():
            client.camera.fov = fov
            client.camera.position = position
            client.camera.wxyz = wxyz


def add_viewer_start(datamanager, index: Optional[int]) -> None:
    cameras = datamanager.train_dataset.cameras
    if index is not None and len(cameras) > 0:
        datamanager.viewer_start = TrainViewStart(cameras[min(max(index, 0), len(cameras) - 1)].to("cpu"))


class ReliableDepthFullImageDatamanager(FullImageDatamanager[ReliableDepthDataset]):
    """Full images (Splatfacto) with depth targets and reliability masks."""

    config: ReliableDepthFullImageDatamanagerConfig

    def __init__(self, config: ReliableDepthFullImageDatamanagerConfig, *args, **kwargs):
        super().__init__(config, *args, **kwargs)
        add_viewer_start(self, config.viewer_start_view)

    def _load_images(
        self, split: Literal["train", "eval"], cache_images_device: Literal["cpu", "gpu"]
    ) -> List[Dict[str, torch.Tensor]]:
        images = super()._load_images(split, cache_images_device)
        for data in images:
            # Undistortion (a dataparser with distorted cameras) warps and crops the image; nerfstudio only crops
            # `depth_image`. The dataset refuses real depth targets and masks on distorted cameras, so these are the
            # placeholders (no depth, every pixel reliable): remake them at the undistorted size.
            h, w = data["image"].shape[:2]
            if data["reliability_mask"].shape[:2] != (h, w) or data["depth_image"].shape[:2] != (h, w):
                data["depth_image"] = torch.zeros(h, w, 1)
                data["reliability_mask"] = torch.ones(h, w, 1, dtype=torch.bool)
        return images


@dataclass
class ReliableDepthFullImageDatamanagerConfig(FullImageDatamanagerConfig):
    _target: Type = field(default_factory=lambda: ReliableDepthFullImageDatamanager)
    viewer_start_view: Optional[int] = 0
    """Training view at which the viewer's camera starts (its pose and vertical FOV); None keeps viser's default."""


class ReliableDepthRayDataManager(VanillaDataManager[ReliableDepthDataset]):
    """Ray batches (NeRF methods): every per-pixel key becomes per-ray [N, 1] through the pixel sampler."""

    config: ReliableDepthRayDataManagerConfig

    def __init__(self, config: ReliableDepthRayDataManagerConfig, *args, **kwargs):
        super().__init__(config, *args, **kwargs)
        add_viewer_start(self, config.viewer_start_view)


@dataclass
class ReliableDepthRayDataManagerConfig(VanillaDataManagerConfig):
    _target: Type = field(default_factory=lambda: ReliableDepthRayDataManager)
    viewer_start_view: Optional[int] = 0
    """Training view at which the viewer's camera starts (its pose and vertical FOV); None keeps viser's default."""
