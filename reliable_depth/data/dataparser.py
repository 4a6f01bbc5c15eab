"""`reliable-depth-data`: nerfstudio's dataparser plus the per-image depth target, LiDAR ground truth and mask files.

Kept in its own module that imports only dataparser code: nerfstudio loads dataparser entry points while
`nerfstudio.configs.method_configs` is still being imported.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Type

import numpy as np
import torch
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio, NerfstudioDataParserConfig
from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from reliable_depth.io import DataError

MASKS_DIR = "masks"


@dataclass
class ReliableDepthDataParserConfig(NerfstudioDataParserConfig):
    """A nerfstudio scene (transforms.json) with a metric depth target and an optional reliability mask per image."""

    _target: Type = field(default_factory=lambda: ReliableDepthDataParser)
    depth_dir: str = "depth_prior"
    """Folder of the scene holding the depth target per image, <image stem>.npy, float32 z-depth in metres,
    0 = invalid. `reliable-depth align` writes depth_prior/; the LiDAR depth of `prepare-kitti` (lidar_depth/)
    works too."""
    gt_depth_dir: Optional[str] = "lidar_depth"
    """Folder of ground-truth z-depth in metres (<stem>.npy, 0 = no return) for the depth metrics of test views.
    Skipped when the folder does not exist."""
    mask_name: Optional[str] = None
    """Reliability mask set to gate the depth loss: masks/<name>/<stem>.png (255 = reliable) of every training
    image. None means every pixel is reliable (global supervision, tau = 1)."""
    load_3D_points: bool = True
    """Seed Splatfacto from the scene's PLY (prepare-kitti writes LiDAR points there)."""


class ReliableDepthDataParser(Nerfstudio):
    """Adds `depth_target_filenames`, `gt_depth_filenames`, `reliability_mask_filenames` and `dataparser_scale` to
    the metadata, matched to images by file stem."""

    config: ReliableDepthDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train") -> DataparserOutputs:
        outputs = super()._generate_dataparser_outputs(split)
        scene = self.config.data if self.config.data.is_dir() else self.config.data.parent
        distortion = outputs.cameras.distortion_params
        if distortion is not None and torch.any(distortion != 0):
            raise DataError(
                f"{scene}: cameras have lens distortion; depth targets and masks are per-pixel, so undistort the "
                "images first (e.g. a COLMAP PINHOLE model)"
            )
        stems = [Path(f).stem for f in outputs.image_filenames]

        depth_dir = scene / self.config.depth_dir
        if not depth_dir.is_dir():
            raise DataError(
                f"{depth_dir}: depth target folder not found. Run `reliable-depth prior` and `reliable-depth align` "
                f"on {scene}, or pass --depth-dir lidar_depth to supervise with LiDAR."
            )
        depth_files = self._files_for(depth_dir, stems, ".npy", "depth target")

        gt_files = None
        if self.config.gt_depth_dir is not None and (scene / self.config.gt_depth_dir).is_dir():
            gt_files = self._files_for(scene / self.config.gt_depth_dir, stems, ".npy", "ground-truth depth")

        mask_files: Optional[List[Optional[Path]]] = None
        if self.config.mask_name is not None:
            mask_dir = scene / MASKS_DIR / self.config.mask_name
            if not mask_dir.is_dir():
                known = sorted(p.name for p in (scene / MASKS_DIR).glob("*") if p.is_dir())
                raise DataError(f"{mask_dir}: no mask set {self.config.mask_name!r} (mask sets: {known or 'none'})")
            all_stems = {Path(f["file_path"]).stem for f in self._load_meta(scene)["frames"]}
            strangers = sorted(p.name for p in mask_dir.glob("*.png") if p.stem not in all_stems)
            if strangers:
                raise DataError(f"{mask_dir}: masks for images that are not in the scene: {strangers[:5]}")
            if split == "train":
                mask_files = list(self._files_for(mask_dir, stems, ".png", "reliability mask"))
            else:  # masks are built from training views; test views keep every pixel (unused by any loss)
                mask_files = [p if p.exists() else None for p in (mask_dir / f"{s}.png" for s in stems)]

        outputs.metadata.update(
            {
                "depth_target_filenames": depth_files,
                "gt_depth_filenames": gt_files,
                "reliability_mask_filenames": mask_files,
                "dataparser_scale": float(outputs.dataparser_scale),
            }
        )
        return outputs

    def _load_3D_points(self, ply_file_path: Path, transform_matrix: torch.Tensor, scale_factor: float):
        """nerfstudio's seed-point loading, read with plyfile instead of open3d (no 900 MB dependency to read a PLY)."""
        from plyfile import PlyData

        vertex = PlyData.read(str(ply_file_path))["vertex"]
        if vertex.count == 0:
            return None
        xyz = torch.from_numpy(np.stack([vertex["x"], vertex["y"], vertex["z"]], -1).astype(np.float32))
        xyz = torch.cat([xyz, torch.ones_like(xyz[..., :1])], -1) @ transform_matrix.T * scale_factor
        names = vertex.data.dtype.names
        if {"red", "green", "blue"} <= set(names):
            rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1).astype(np.uint8)
        else:
            rgb = np.full((vertex.count, 3), 128, np.uint8)
        return {"points3D_xyz": xyz, "points3D_rgb": torch.from_numpy(rgb)}

    @staticmethod
    def _files_for(folder: Path, stems: List[str], suffix: str, what: str) -> List[Path]:
        files = [folder / f"{s}{suffix}" for s in stems]
        missing = [p.name for p in files if not p.exists()]
        if missing:
            raise DataError(f"{folder}: no {what} for {len(missing)} image(s), e.g. {missing[:5]}")
        return files

    def _load_meta(self, scene: Path) -> dict:
        from nerfstudio.utils.io import load_from_json

        path = self.config.data if self.config.data.suffix == ".json" else scene / "transforms.json"
        return load_from_json(path)


reliable_depth_dataparser = DataParserSpecification(
    config=ReliableDepthDataParserConfig(),
    description="nerfstudio scene + metric depth prior and reliability masks (reliable-depth)",
)
