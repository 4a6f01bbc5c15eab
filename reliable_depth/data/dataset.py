"""One dataset for both methods and any nerfstudio dataparser: image + `depth_image` (scene units) +
`reliability_mask` (+ `gt_depth`, `depth_clipped`)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional

import cv2
import numpy as np
import torch
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.datasets.base_dataset import InputDataset

from reliable_depth.data.dataparser import say
from reliable_depth.io import DataError, read_depth, read_mask

_said: set = set()


def _say_once(message: str) -> None:
    # The train and eval datasets (and ns-eval / ns-viewer reloads) would repeat the same line.
    if message not in _said:
        _said.add(message)
        say(message)


def _integer_factor(shape, height: int, width: int, path: Path) -> int:
    """k such that a (h, w) map covers (height, width) pixels in k x k blocks (k = 1: same size)."""
    h, w = shape
    if (h, w) == (height, width):
        return 1
    k = h // height
    if k < 2 or w // width != k or h >= (height + 1) * k or w >= (width + 1) * k:
        raise DataError(f"{path}: map is {w}x{h} but the image is {width}x{height} (not an integer multiple)")
    return k


def fit_depth_to_image(depth: np.ndarray, height: int, width: int, path: Path) -> np.ndarray:
    """Return `depth` at (height, width): as is, or reduced by an integer factor with a valid-pixel mean.

    Priors computed at full resolution may train against images downscaled by an integer factor (the paper's
    Bicycle set-up); any other size mismatch is an error.
    """
    h, w = depth.shape
    try:
        k = _integer_factor((h, w), height, width, path)
    except DataError:
        raise DataError(
            f"{path}: depth map is {w}x{h} but the image is {width}x{height} (not an integer multiple)"
        ) from None
    if k == 1:
        return depth
    block = depth[: height * k, : width * k].reshape(height, k, width, k)
    valid = np.isfinite(block) & (block > 0)
    counts = valid.sum(axis=(1, 3))
    sums = np.where(valid, block, 0).sum(axis=(1, 3))
    return np.where(counts > 0, sums / np.maximum(counts, 1), 0).astype(np.float32)


def fit_clip_mask_to_image(clipped: np.ndarray, height: int, width: int, path: Path) -> np.ndarray:
    """A clip mask at (height, width): as is, or any-of over the k x k blocks of an integer multiple (a pixel whose
    reduced depth includes a clipped value is clipped)."""
    k = _integer_factor(clipped.shape, height, width, path)
    if k == 1:
        return clipped
    return clipped[: height * k, : width * k].reshape(height, k, width, k).any(axis=(1, 3))


def check_depth_values(depth: np.ndarray, path: Path) -> None:
    if not np.isfinite(depth).all():
        raise DataError(f"{path}: depth map contains NaN or inf; mark invalid pixels with 0")
    if (depth < 0).any():
        raise DataError(f"{path}: depth map contains negative values (min {depth.min():.3g})")


def load_depth_target(path: Path, height: int, width: int) -> np.ndarray:
    """Read a metric z-depth map (.npy, metres) and check its values: finite, non-negative (0 = invalid)."""
    depth = read_depth(path)
    check_depth_values(depth, path)
    return fit_depth_to_image(depth, height, width, path)


def load_nerfstudio_depth(path: Path, height: int, width: int, unit_scale: float) -> np.ndarray:
    """A per-frame `depth_file_path` as nerfstudio's DepthDataset reads it (16/32-bit PNG or .npy, times
    `depth_unit_scale_factor` to metres), in metres at (height, width).

    An integer multiple of the image size is reduced with the valid-pixel mean (like the priors); any other size is
    resized nearest-neighbour, as nerfstudio does.
    """
    path = Path(path)
    if path.suffix == ".npy":
        try:
            depth = np.load(path)
        except (ValueError, OSError) as err:
            raise DataError(f"{path}: not a readable .npy depth map ({err})") from err
    else:
        depth = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
        if depth is None:
            raise DataError(f"{path}: depth image missing or not readable")
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise DataError(f"{path}: expected a single-channel depth map, got shape {depth.shape}")
    depth = depth.astype(np.float32) * np.float32(unit_scale)
    check_depth_values(depth, path)
    try:
        return fit_depth_to_image(depth, height, width, path)
    except DataError:
        return cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)


def check_depth_targets(metadata: Dict, depth_lambda: float) -> None:
    """For a model's setup: raise when depth supervision is asked for (depth_lambda > 0) but the dataset has no depth
    target, or the weight is negative or not finite. Call with the model's `metadata` (the train dataset's,
    `self.kwargs["metadata"]`)."""
    if isinstance(depth_lambda, bool) or not np.isfinite(depth_lambda) or depth_lambda < 0:
        raise DataError(f"--pipeline.model.depth-lambda: must be a finite number >= 0, got {depth_lambda!r}")
    if depth_lambda > 0 and not metadata.get("has_depth_targets", False):
        reason = metadata.get("depth_target_missing") or "the dataset has no depth targets"
        raise DataError(
            f"depth_lambda is {depth_lambda:g} but {reason}. Train RGB-only with --pipeline.model.depth-lambda 0, "
            "or give depth: the reliable-depth-data dataparser with --depth-dir DIR (<stem>.npy in metres), or a "
            "per-frame depth_file_path in transforms.json (nerfstudio-data, --depth-unit-scale-factor to metres)"
        )


class ReliableDepthDataset(InputDataset):
    """InputDataset whose items also carry the depth target, the reliability mask and the ground-truth depth.

    Works with any nerfstudio dataparser. Every item has `depth_image` [H, W, 1] float32 in scene units (metres x
    the dataparser's pose scale, 0 = invalid) and `reliability_mask` [H, W, 1] bool; `gt_depth` (same units) and
    `depth_clipped` ([H, W, 1] bool, True where the aligned prior was clipped at max_depth) only when given. The
    depth target is, in this order: reliable-depth-data's `depth_dir` (`depth_target_filenames`, .npy metres),
    nerfstudio's per-frame `depth_file_path` (`depth_filenames` x `depth_unit_scale_factor`, e.g. from
    nerfstudio-data), or none. Reliability masks come only from reliable-depth-data's --mask-name; elsewhere every
    pixel is reliable.

    With no depth target, `depth_image` is all zeros (invalid everywhere, so no pixel is supervised) and the
    metadata has `has_depth_targets` False. RGB-only training (depth-lambda 0) then works on any scene; a model
    with depth-lambda > 0 must refuse to start (`check_depth_targets` at its setup) rather than silently train
    RGB-only: a sweep over lambda would otherwise report RGB-only runs as depth-supervised.

    The metadata (which the pipeline hands to the model) gains `dataparser_scale`, `has_depth_targets`,
    `depth_source` (a description) and `depth_target_missing` (why there is none, or None). The key `mask` is
    never produced here: Splatfacto would mask the RGB loss with it (a dataparser's own `mask_path` masks still
    reach the batch as nerfstudio intends).
    """

    exclude_batch_keys_from_device = InputDataset.exclude_batch_keys_from_device + [
        "depth_image",
        "reliability_mask",
        "gt_depth",
        "depth_clipped",
    ]

    def __init__(self, dataparser_outputs: DataparserOutputs, scale_factor: float = 1.0):
        super().__init__(dataparser_outputs, scale_factor)
        meta = self.metadata
        self.depth_scale = float(meta.get("dataparser_scale", dataparser_outputs.dataparser_scale))
        self.depth_filenames: Optional[List[Path]] = meta.get("depth_target_filenames")
        self.ns_depth_filenames: Optional[List[Path]] = None
        self.depth_unit_scale = float(meta.get("depth_unit_scale_factor") or 1.0)
        self.clipped_filenames: Optional[List[Path]] = meta.get("depth_clipped_filenames")
        self.gt_depth_filenames: Optional[List[Path]] = meta.get("gt_depth_filenames")
        self.mask_filenames: Optional[List[Optional[Path]]] = meta.get("reliability_mask_filenames")
        missing = meta.get("depth_target_missing")
        n = len(dataparser_outputs.image_filenames)
        if self.depth_filenames is not None:
            source = f"{Path(self.depth_filenames[0]).parent} (.npy, metres)" if n else "depth folder (empty split)"
        elif meta.get("depth_filenames") is not None:
            self.ns_depth_filenames = list(meta["depth_filenames"])
            if len(self.ns_depth_filenames) != n:
                raise DataError(f"{len(self.ns_depth_filenames)} depth files for {n} images (depth_file_path)")
            source = f"per-frame depth_file_path (x {self.depth_unit_scale:g} to metres)"
            missing = None
        else:
            source = "none"
            missing = missing or (
                "the dataparser gave no depth (no reliable-depth-data --depth-dir folder, no per-frame depth_file_path)"
            )
        has_depth = source != "none"
        per_pixel = (self.mask_filenames, self.clipped_filenames, self.gt_depth_filenames)
        if has_depth or any(f is not None for f in per_pixel):
            distortion = self.cameras.distortion_params
            if distortion is not None and torch.any(distortion != 0):
                raise DataError(
                    "cameras have lens distortion; depth targets and masks are per-pixel, so undistort the images "
                    "first (e.g. a COLMAP PINHOLE model)"
                )
        self.has_depth_targets = has_depth
        meta.update(
            {
                "dataparser_scale": self.depth_scale,
                "has_depth_targets": has_depth,
                "depth_source": source,
                "depth_target_missing": missing,
            }
        )
        if n:
            _say_once(f"depth targets: {source}" + ("" if has_depth else f" ({missing}; fine for depth-lambda 0)"))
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
        if self.depth_filenames is not None:
            depth = load_depth_target(self.depth_filenames[idx], height, width)
        elif self.ns_depth_filenames is not None:
            depth = load_nerfstudio_depth(self.ns_depth_filenames[idx], height, width, self.depth_unit_scale)
        else:
            depth = np.zeros((height, width), np.float32)
        out = {"depth_image": torch.from_numpy(depth * np.float32(self.depth_scale))[..., None]}
        if self._masks is not None and self._masks[idx] is not None:
            out["reliability_mask"] = torch.from_numpy(self._masks[idx])[..., None]
        else:
            out["reliability_mask"] = torch.ones(height, width, 1, dtype=torch.bool)
        if self.clipped_filenames is not None:
            path = self.clipped_filenames[idx]
            out["depth_clipped"] = torch.from_numpy(fit_clip_mask_to_image(read_mask(path), height, width, path))[
                ..., None
            ]
        if self.gt_depth_filenames is not None:
            gt = load_depth_target(self.gt_depth_filenames[idx], height, width)
            out["gt_depth"] = torch.from_numpy(gt * np.float32(self.depth_scale))[..., None]
        return out
