"""The masked depth objective and the resolution-schedule downscaling that keeps it exact.

L_depth = mean over M_eff of (d_hat - d)^2 with M_eff = reliability mask AND valid depth (the paper's eq. 6).

Both forms evaluate sum(w * (d_hat - d)^2) with per-pixel weights w = M_eff / |M_eff| (lambda may be folded in) and
a sanitised target (`depth_loss_weights`): `expected_depth_squared_error` for Splatfacto, whose weights are fixed per
image and built once, taking gsplat's accumulated depth and alpha; `masked_depth_mse` / `weighted_squared_error` for
per-ray batches (Mip-NeRF-360), whose depth is already expected depth.
"""

from __future__ import annotations

from typing import Literal, Tuple

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

Normalization = Literal["masked", "all"]


def valid_depth(depth: Float[Tensor, "*bs 1"]) -> Bool[Tensor, "*bs 1"]:
    """Pixels with a usable depth target: finite and positive (0 marks 'no depth')."""
    return torch.isfinite(depth) & (depth > 0)


def depth_loss_weights(
    target: Float[Tensor, "*bs 1"], mask: Bool[Tensor, "*bs 1"], normalization: Normalization = "masked", scale=1.0
) -> Tuple[Float[Tensor, "*bs 1"], Float[Tensor, "*bs 1"]]:
    """Target with unsupervised pixels zeroed (NaN or inf there would leak through a 0 weight) and the weights.

    Args:
        target: depth target; only read where `mask` is set.
        mask: effective supervision mask M_eff (reliability AND depth validity).
        normalization: "masked" divides by the number of supervised pixels (mean over M_eff); "all" by the number
            of pixels, so that supervising fewer pixels also weakens the term.
        scale: folded into the weights (the loss weight lambda).
    """
    count = mask.sum() if normalization == "masked" else torch.tensor(mask.numel(), device=mask.device)
    weights = mask.to(target.dtype) * (scale / count.clamp(min=1).to(target.dtype))
    return torch.where(mask, target, torch.zeros_like(target)), weights


class _WeightedSquaredError(torch.autograd.Function):
    """sum(w * (pred - target)^2) with its gradient 2 w (pred - target) kept from forward: no autograd graph of
    elementwise ops, so the term adds three kernels to forward and two to backward."""

    @staticmethod
    def forward(ctx, pred: Tensor, target: Tensor, weights: Tensor) -> Tensor:
        diff = pred - target
        weighted = diff * weights
        ctx.save_for_backward(weighted)
        return torch.dot(weighted.reshape(-1), diff.reshape(-1))

    @staticmethod
    def backward(ctx, grad: Tensor):
        (weighted,) = ctx.saved_tensors
        return weighted * (2 * grad), None, None


ALPHA_EPS = 1e-10
"""gsplat's floor under alpha when it divides accumulated by expected depth (ED = D / max(alpha, 1e-10))."""


class _ExpectedDepthSquaredError(torch.autograd.Function):
    """sum(w * (D / max(alpha, eps) - target)^2) from accumulated depth D and alpha, in ten kernels forward and
    backward together (gsplat's ED division, slicing and a generic loss take about twice as many; training is bound
    by the host launching kernels, so their number is the cost).

    The gradient to alpha leaves out the clamp's zero-gradient region 0 < alpha < eps: a rendered alpha is 0 or at
    least 1/255 (one Gaussian's smallest contribution), and at alpha = 0, D = 0 makes that gradient 0 anyway.
    """

    @staticmethod
    def forward(ctx, acc_depth: Tensor, alpha: Tensor, target: Tensor, weights: Tensor) -> Tensor:
        safe = alpha.clamp(min=ALPHA_EPS)
        ed = acc_depth / safe
        diff = ed - target
        weighted = diff * weights
        ctx.save_for_backward(weighted, safe, ed)
        return torch.dot(weighted.reshape(-1), diff.reshape(-1))

    @staticmethod
    def backward(ctx, grad: Tensor):
        weighted, safe, ed = ctx.saved_tensors
        grad_depth = (weighted / safe).mul_(2 * grad)
        return grad_depth, (grad_depth * ed).neg_(), None, None


def expected_depth_squared_error(acc_depth: Tensor, alpha: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """sum(weights * (ED - target)^2) with ED = acc_depth / max(alpha, 1e-10), gsplat's expected depth.

    Takes gsplat's accumulated depth (render mode RGB+D) and alpha, so that the division, the loss and their
    gradients are one autograd node. Gradients reach `acc_depth` and `alpha`.
    """
    for name, t in (("alpha", alpha), ("target", target), ("weights", weights)):
        if t.shape != acc_depth.shape:
            raise ValueError(f"shapes differ: acc_depth {tuple(acc_depth.shape)}, {name} {tuple(t.shape)}")
    return _ExpectedDepthSquaredError.apply(acc_depth, alpha, target, weights)


def weighted_squared_error(pred: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """sum(weights * (pred - target)^2); gradients reach `pred` only. Shapes must match."""
    if pred.shape != target.shape or pred.shape != weights.shape:
        raise ValueError(
            f"shapes differ: pred {tuple(pred.shape)}, target {tuple(target.shape)}, weights {tuple(weights.shape)}"
        )
    return _WeightedSquaredError.apply(pred, target, weights)


def masked_depth_mse(
    pred: Float[Tensor, "*bs 1"],
    target: Float[Tensor, "*bs 1"],
    mask: Bool[Tensor, "*bs 1"],
    normalization: Normalization = "masked",
) -> Float[Tensor, ""]:
    """Mean squared depth error over the pixels of `mask` (M_eff); 0, not NaN, when the mask is empty.

    See `depth_loss_weights` for the arguments; this builds the weights on every call (for per-ray batches whose
    pixels change every step).
    """
    target, weights = depth_loss_weights(target.to(pred.device), mask.to(pred.device), normalization)
    return weighted_squared_error(pred, target, weights)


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
    summed = F.avg_pool2d((torch.where(mask, depth, torch.zeros_like(depth))).permute(2, 0, 1), factor) * factor**2
    counts = F.avg_pool2d(w.permute(2, 0, 1), factor) * factor**2
    coarse_mask = counts > 0.5
    coarse_depth = torch.where(coarse_mask, summed / counts.clamp(min=1), torch.zeros_like(summed))
    return coarse_depth.permute(1, 2, 0), coarse_mask.permute(1, 2, 0)
