"""Evaluation shared by both methods: offline-safe LPIPS, depth metrics in metres, eval images, null metrics."""

from __future__ import annotations

import contextlib
import math
import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Dict, Iterator, Optional, Type

import torch
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils import colormaps
from torch import Tensor, nn

from reliable_depth.depth_metrics import depth_errors
from reliable_depth.io import file_hash, write_image
from reliable_depth.paper import MAX_DEPTH

ALEXNET_FILE = "alexnet-owt-7be5be79.pth"
ALEXNET_SHA256_PREFIX = "7be5be79"


@lru_cache(maxsize=1)
def real_alexnet_weights() -> Optional[Path]:
    """The torchvision ImageNet AlexNet checkpoint in the local torch hub cache, if present and genuine."""
    path = Path(torch.hub.get_dir()) / "checkpoints" / ALEXNET_FILE
    if not path.is_file():
        return None
    return path if file_hash(path).startswith(ALEXNET_SHA256_PREFIX) else None


class OfflineLPIPS(nn.Module):
    """LPIPS (AlexNet) computed only from the real ImageNet weights in the local torch hub cache.

    Without them the value is NaN (reported as null) after one warning: a random backbone would give a number
    that means nothing. The wrapped metric is kept out of the state dict, so checkpoints do not depend on it.
    """

    _warned = False

    def __init__(self, normalize: bool = True, **_) -> None:
        super().__init__()
        self.normalize = normalize
        self._metric: list = []  # a list keeps the metric out of state_dict()
        if real_alexnet_weights() is not None:
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            self._metric.append(LearnedPerceptualImagePatchSimilarity(normalize=normalize))
        elif not OfflineLPIPS._warned:
            OfflineLPIPS._warned = True
            warnings.warn(
                f"LPIPS unavailable: no genuine {ALEXNET_FILE} in {Path(torch.hub.get_dir()) / 'checkpoints'}; "
                "LPIPS is reported as null. Copy torchvision's ImageNet AlexNet checkpoint there to enable it.",
                stacklevel=2,
            )

    @property
    def available(self) -> bool:
        return bool(self._metric)

    def forward(self, preds: Tensor, target: Tensor) -> Tensor:
        if not self._metric:
            return torch.tensor(float("nan"))
        metric = self._metric[0].to(preds.device)
        return metric(preds, target)


@contextlib.contextmanager
def offline_lpips() -> Iterator[None]:
    """Build nerfstudio models with OfflineLPIPS in place of torchmetrics' LPIPS, which downloads its backbone."""
    import torchmetrics.image.lpip as lpip_module

    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = OfflineLPIPS  # type: ignore[misc]
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original  # type: ignore[misc]


def depth_metrics(pred: Tensor, gt: Optional[Tensor], max_depth: float = MAX_DEPTH) -> Dict[str, float]:
    """AbsRel, RMSE and MAE in metres over pixels with ground truth in (0, max_depth]; NaN when there are none.

    Both inputs are metric depth maps of the same shape. The keys are the same whatever the data.
    """
    if gt is None:
        return {"depth_abs_rel": math.nan, "depth_rmse": math.nan, "depth_mae": math.nan, "depth_gt_pixels": 0.0}
    gt = gt.to(pred.device)
    valid = torch.isfinite(gt) & (gt > 0) & (gt <= max_depth)
    n = int(valid.sum())
    if n == 0:
        return {"depth_abs_rel": math.nan, "depth_rmse": math.nan, "depth_mae": math.nan, "depth_gt_pixels": 0.0}
    g = gt[valid]
    stats = depth_errors(pred[valid] - g, g)
    return {
        "depth_abs_rel": stats["abs_rel"],
        "depth_rmse": stats["rmse"],
        "depth_mae": stats["mae"],
        "depth_gt_pixels": float(n),
    }


def depth_eval_images(pred: Tensor, prior: Tensor, mask: Tensor) -> Dict[str, Tensor]:
    """Colour-mapped depth prior next to rendered depth (one shared range), and the reliability mask."""
    valid = prior > 0
    hi = float(prior[valid].max()) if valid.any() else float(pred.max())
    lo = float(prior[valid].min()) if valid.any() else float(pred.min())
    prior_img = colormaps.apply_depth_colormap(prior, accumulation=valid.float(), near_plane=lo, far_plane=hi)
    pred_img = colormaps.apply_depth_colormap(pred, near_plane=lo, far_plane=hi)
    return {
        "depth_prior_vs_render": torch.cat([prior_img, pred_img], dim=1),
        "reliability_mask": mask.float().expand(*mask.shape[:2], 3),
    }


class ReliableDepthPipeline(VanillaPipeline):
    """VanillaPipeline whose averaged eval metrics report unavailable values (NaN, e.g. LPIPS) as None.

    Only for ns-eval's call (the one with `get_std=True`), whose JSON then says null; the trainer's own call
    feeds tensorboard, which takes NaN but not None.
    """

    def get_average_image_metrics(self, data_loader, image_prefix, step=None, output_path=None, get_std=False):
        if output_path is None:
            metrics = super().get_average_image_metrics(data_loader, image_prefix, step, None, get_std)
        else:
            metrics = self._metrics_then_images(data_loader, image_prefix, step, Path(output_path), get_std)
        if not get_std:
            return metrics
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in metrics.items()}

    def _metrics_then_images(self, data_loader, image_prefix, step, output_path: Path, get_std):
        """nerfstudio's loop without its image writing, then the same PNGs written in parallel.

        nerfstudio encodes each eval image with PIL inside its timed loop (so fps measured PNG encoding) and one
        after another; at 1242x375 that took most of an evaluation. The model's images are collected instead and
        written afterwards, same names and pixels, on a thread pool.
        """
        images = []
        get_images = self.model.get_image_metrics_and_images

        def collect(outputs, batch):
            metrics, image_dict = get_images(outputs, batch)
            images.append(image_dict)
            return metrics, image_dict

        self.model.get_image_metrics_and_images = collect  # an instance attribute over the method, removed below
        try:
            metrics = super().get_average_image_metrics(data_loader, image_prefix, step, None, get_std)
        finally:
            del self.model.get_image_metrics_and_images
        output_path.mkdir(parents=True, exist_ok=True)
        jobs = [
            (output_path / f"{image_prefix}_{key}_{idx:04d}.png", image)
            for idx, image_dict in enumerate(images)
            for key, image in image_dict.items()
        ]
        with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
            list(pool.map(lambda job: write_image(job[0], to_uint8(job[1])), jobs))
        return metrics


def to_uint8(image: Tensor):
    """[H, W, C] float in [0, 1] to uint8 as torchvision's save_image rounds it; one channel becomes grey RGB."""
    array = image.detach().mul(255).add_(0.5).clamp_(0, 255).to("cpu", torch.uint8).numpy()
    return array.repeat(3, axis=-1) if array.shape[-1] == 1 else array


@dataclass
class ReliableDepthPipelineConfig(VanillaPipelineConfig):
    _target: Type = field(default_factory=lambda: ReliableDepthPipeline)
