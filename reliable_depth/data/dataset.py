"""One dataset for both methods: image + `depth_image` (scene units) + `reliability_mask` (+ `gt_depth`)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.datasets.base_dataset import InputDataset

from reliable_depth.io import DataError, read_depth, read_mask


def fit_depth_to_image(depth: np.ndarray, height: int, width: int, path: Path) -> np.ndarray:
    """Return `depth` at (height, width): as is, or reduced by an integer factor with a valid-pixel mean.

    Priors computed at full resolution may train against images downscaled by an integer factor (the paper's
    Bicycle set-up); any other size mismatch is an error.
    """
    h, w = depth.shape
    if (h, w) == (height, width):
        return depth
    k = h // height
    if k < 2 or w // width != k or h >= (height + 1) * k or w >= (width + 1) * k:
        raise DataError(f"{path}: depth map is {w}x{h} but the image is {width}x{height} (not an integer multiple)")
    block = depth[: height * k, : width * k].reshape(height, k, width, k)
    valid = np.isfinite(block) & (block > 0)
    counts = valid.sum(axis=(1, 3))
    sums = np.where(valid, block, 0).sum(axis=(1, 3))
    return np.where(counts > 0, sums / np.maximum(counts, 1), 0).astype(np.float32)


def load_depth_target(path: Path, height: int, width: int) -> np.ndarray:
    """Read a metric z-depth map and check its values: finite, non-negative (0 = invalid)."""
    depth = read_depth(path)
    if not np.isfinite(depth).all():
        raise DataError(f"{path}: depth map contains NaN or inf; mark invalid pixels with 0")
    if (depth < 0).any():
        raise DataError(f"{path}: depth map contains negative values (min {depth.min():.3g})")
    return fit_depth_to_image(depth, height, width, path)


class ReliableDepthDataset(InputDataset):
    """InputDataset whose items also carry the depth target, the reliability mask and the ground-truth depth.

    `depth_image` and `gt_depth` are [H, W, 1] float32 in scene units (metres x the dataparser's pose scale),
    `reliability_mask` is [H, W, 1] bool. The key `mask` is never used: Splatfacto would mask the RGB loss with it.
    """

    exclude_batch_keys_from_device = InputDataset.exclude_batch_keys_from_device + [
        "depth_image",
        "reliability_mask",
        "gt_depth",
    ]

    def __init__(self, dataparser_outputs: DataparserOutputs, scale_factor: float = 1.0):
        super().__init__(dataparser_outputs, scale_factor)
        meta = dataparser_outputs.metadata
        if "depth_target_filenames" not in meta:
            raise ValueError("ReliableDepthDataset needs the reliable-depth-data dataparser")
        self.depth_filenames: List[Path] = meta["depth_target_filenames"]
        self.gt_depth_filenames: Optional[List[Path]] = meta["gt_depth_filenames"]
        self.mask_filenames: Optional[List[Optional[Path]]] = meta["reliability_mask_filenames"]
        self.depth_scale = float(meta["dataparser_scale"])
        self._masks = self._load_masks() if self.mask_filenames is not None else None

    def _load_masks(self) -> List[Optional[np.ndarray]]:
        """Read and check every mask once (they are small): size, binary values, not all empty."""
        masks: List[Optional[np.ndarray]] = []
        assert self.mask_filenames is not None
        for i, path in enumerate(self.mask_filenames):
            if path is None:
                masks.append(None)
                continue
            mask = read_mask(path)
            h, w = int(self.cameras.height[i]), int(self.cameras.width[i])
            if mask.shape != (h, w):
                raise DataError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, its image is {w}x{h}")
            masks.append(mask)
        present = [m for m in masks if m is not None]
        if present and not any(m.any() for m in present):
            raise DataError(f"{self.mask_filenames[0].parent}: every mask is empty, so no pixel would be supervised")
        return masks

    def get_metadata(self, data: Dict) -> Dict:
        idx = data["image_idx"]
        height, width = data["image"].shape[:2]
        depth = load_depth_target(self.depth_filenames[idx], height, width)
        out = {"depth_image": torch.from_numpy(depth * self.depth_scale)[..., None]}
        if self._masks is not None and self._masks[idx] is not None:
            out["reliability_mask"] = torch.from_numpy(self._masks[idx])[..., None]
        else:
            out["reliability_mask"] = torch.ones(height, width, 1, dtype=torch.bool)
        if self.gt_depth_filenames is not None:
            gt = load_depth_target(self.gt_depth_filenames[idx], height, width)
            out["gt_depth"] = torch.from_numpy(gt * self.depth_scale)[..., None]
        return out
