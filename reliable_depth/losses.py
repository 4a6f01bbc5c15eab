"""The masked depth objective and the resolution-schedule downscaling that keeps it exact.

L_depth = mean over M_eff of (d_hat - d)^2 with M_eff = reliability mask AND valid depth (the paper's eq. 6).
"""

from __future__ import annotations

from typing import Literal, Tuple

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor


def valid_depth(depth: Float[Tensor, "*bs 1"]) -> Bool[Tensor, "*bs 1"]:
    """Pixels with a usable depth target: finite and positive (0 marks 'no depth')."""
    return torch.isfinite(depth) & (depth > 0)


def masked_depth_mse(
    pred: Float[Tensor, "*bs 1"],
    target: Float[Tensor, "*bs 1"],
    mask: Bool[Tensor, "*bs 1"],
    normalization: Literal["masked", "all"] = "masked",
) -> Float[Tensor, ""]:
    """Mean squared depth error over the pixels of `mask` (M_eff); 0, not NaN, when the mask is empty.

    Args:
        pred: rendered depth.
        target: depth target; only read where `mask` is set.
        mask: effective supervision mask (reliability AND depth validity).
        normalization: "masked" divides by the number of supervised pixels (mean over M_eff); "all" by the number
            of pixels, so that supervising fewer pixels also weakens the term.
    """
    mask = mask.to(pred.device)
    sq = torch.where(mask, (pred - target.to(pred.device)) ** 2, torch.zeros_like(pred))
    count = mask.sum() if normalization == "masked" else torch.tensor(mask.numel(), device=pred.device)
    return sq.sum() / count.clamp(min=1)


def downscale_depth_and_mask(
    depth: Float[Tensor, "H W 1"], mask: Bool[Tensor, "H W 1"], factor: int
) -> Tuple[Float[Tensor, "h w 1"], Bool[Tensor, "h w 1"]]:
    """Downscale a depth target and its supervision mask like Splatfacto's `resize_image` (crop, d x d blocks).

    A coarse pixel is supervised when any of its fine pixels is, with the mean depth of those pixels: invalid zeros
    are never averaged in and the mask stays binary.
    """
    if factor == 1:
        return depth, mask
    w = mask.to(depth.dtype)
    summed = F.avg_pool2d((depth * w).permute(2, 0, 1), factor) * factor * factor
    counts = F.avg_pool2d(w.permute(2, 0, 1), factor) * factor * factor
    coarse_mask = counts > 0.5
    coarse_depth = torch.where(coarse_mask, summed / counts.clamp(min=1), torch.zeros_like(summed))
    return coarse_depth.permute(1, 2, 0), coarse_mask.permute(1, 2, 0)
