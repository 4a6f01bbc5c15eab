"""The masked depth objective and the resolution-schedule downscaling that keeps it exact.

L_depth = mean over M_eff of (d_hat - d)^2 with M_eff = reliability mask AND valid depth (the paper's eq. 6).

Both forms evaluate sum(w * (d_hat - d)^2) with per-pixel weights w = M_eff / |M_eff| (lambda may be folded in) and
a sanitised target (`depth_loss_weights`): `expected_depth_squared_error` for Splatfacto, whose weights are fixed per
image and built once, taking gsplat's accumulated depth and alpha; `masked_depth_mse` / `weighted_squared_error` for
per-ray batches (Mip-NeRF-360), whose depth is already expected depth.
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from reliable_depth.depth_options import POINTWISE_FORMS, Normalization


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
    def forward(ctx, acc_depth: Tensor, alpha: Tensor, target: Tensor, weights: Tensor, scale: float) -> Tensor:
        safe = alpha.clamp(min=ALPHA_EPS)
        ed = acc_depth / safe
        diff = ed - target
        weighted = diff * weights
        ctx.save_for_backward(weighted, safe, ed)
        ctx.scale = scale
        loss = torch.dot(weighted.reshape(-1), diff.reshape(-1))
        return loss if scale == 1.0 else loss.mul_(scale)

    @staticmethod
    def backward(ctx, grad: Tensor):
        weighted, safe, ed = ctx.saved_tensors
        grad_depth = (weighted / safe).mul_(grad * (2 * ctx.scale))
        return grad_depth, (grad_depth * ed).neg_(), None, None, None


def expected_depth_squared_error(
    acc_depth: Tensor, alpha: Tensor, target: Tensor, weights: Tensor, scale: float = 1.0
) -> Tensor:
    """scale * sum(weights * (ED - target)^2) with ED = acc_depth / max(alpha, 1e-10), gsplat's expected depth.

    Takes gsplat's accumulated depth (render mode RGB+D) and alpha, so that the division, the loss and their
    gradients are one autograd node. Gradients reach `acc_depth` and `alpha`. `scale` (a weight schedule's factor on
    cached weights) costs one scalar op in forward and none in backward.
    """
    for name, t in (("alpha", alpha), ("target", target), ("weights", weights)):
        if t.shape != acc_depth.shape:
            raise ValueError(f"shapes differ: acc_depth {tuple(acc_depth.shape)}, {name} {tuple(t.shape)}")
    return _ExpectedDepthSquaredError.apply(acc_depth, alpha, target, weights, float(scale))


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


# ---------------------------------------------------------------------------------------------------------------------
# The peers' loss forms (issue 14). The reliability mask AND depth validity (AND, optionally, "not clipped") select the
# pixels of every form; `mse` above stays the paper's eq. 6 with its fused path.

DEPTH_FLOOR = 1e-6
"""Rendered depth (scene units) below which log-l1 takes the log of this floor instead: ED = 0 at empty pixels."""
PEARSON_EPS = 1e-20
"""Added to variances under the square root of the correlation: keeps 0/0 at constant inputs finite."""
PEARSON_REL = 1e-6
"""A group whose standard deviation is below this fraction of its mean is constant: no correlation is defined."""
CLIP_REL_TOL = 1e-6
"""Fallback clip detection: a target within this relative distance of the image's (batch's) maximum was clipped."""


def inverse_depth(depth: Tensor) -> Tensor:
    """1 / depth, and 0 (disparity of an empty pixel: nothing before infinity) where depth is 0, gradient 0 there."""
    positive = depth > 0
    return torch.where(positive, 1.0 / torch.where(positive, depth, torch.ones_like(depth)), torch.zeros_like(depth))


def pointwise_depth_errors(form: str, pred: Tensor, target: Tensor) -> Tensor:
    """Per-pixel error of a pointwise form; `target` must be positive everywhere (sanitise unsupervised pixels).

    - mse: (d_hat - d)^2 (the paper's eq. 6);
    - l1: |d_hat - d| (DN-Splatter `L1`, maturk/dn-splatter@33b52d4:dn_splatter/losses.py);
    - inverse-l1: |1/d_hat - 1/d|, disparity space (Inria 3DGS depth regularisation, gsplat `depth_l1_loss`
      "L1 loss in disparity (inverse-depth) space", PVG `lambda_lidar`); an empty pixel has disparity 0;
    - log-l1: |log d_hat - log d|, log-depth space, with d_hat floored at DEPTH_FLOOR. Not DN-Splatter's `LogL1`
      (log(1 + |d_hat - d|)), which in nerfstudio's unit-box scene units (|d_hat - d| << 1) is l1 again: the log-space
      form weighs relative error, so far pixels do not dominate, and it does not depend on the depth units at all.
    """
    if form == "mse":
        return (pred - target) ** 2
    if form == "l1":
        return (pred - target).abs()
    if form == "inverse-l1":
        return (inverse_depth(pred) - 1.0 / target).abs()
    if form == "log-l1":
        return (torch.log(pred.clamp(min=DEPTH_FLOOR)) - torch.log(target)).abs()
    raise ValueError(f"not a pointwise depth loss form: {form!r} (one of {POINTWISE_FORMS})")


def trim_mask(errors: Tensor, mask: Tensor, fraction: float) -> Tensor:
    """`mask` without its floor(fraction * n) pixels of largest (detached) error, n = mask.sum() (Street Gaussians'
    trimming: `torch.topk(..., int(0.95 * N), largest=False)`, zju3dv/street_gaussians@0924b0c:train.py L124-132).

    Exactly n - floor(fraction * n) pixels stay (ties broken by position); no host synchronisation.
    """
    if fraction <= 0:
        return mask
    flat = torch.where(mask, errors.detach(), torch.full_like(errors, float("inf"))).reshape(-1)
    order = torch.argsort(flat, stable=True)  # unsupervised pixels (inf) last
    ranks = torch.empty_like(order)
    ranks[order] = torch.arange(order.numel(), device=order.device)
    n = mask.sum().to(torch.float64)
    keep = ranks.reshape(mask.shape) < n - torch.floor(n * fraction)
    return mask & keep


def _masked_reduce(values: Tensor, mask: Tensor, normalization: Normalization) -> Tensor:
    """Sum of `values` over `mask`, divided by the mask's count ("masked") or by all elements ("all"); 0 if empty."""
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    count = mask.sum() if normalization == "masked" else torch.tensor(mask.numel(), device=mask.device)
    return total / count.clamp(min=1).to(values.dtype)


def pointwise_depth_loss(
    form: str,
    pred: Tensor,
    target: Tensor,
    mask: Tensor,
    normalization: Normalization = "masked",
    trim: float = 0.0,
) -> Tensor:
    """Mean over `mask` (after trimming the fraction `trim` of largest errors) of a pointwise form's error; 0, with
    zero gradients, when the mask is empty. Shapes must match; unsupervised targets may be anything (0, NaN)."""
    if pred.shape != target.shape or pred.shape != mask.shape:
        raise ValueError(
            f"shapes differ: pred {tuple(pred.shape)}, target {tuple(target.shape)}, mask {tuple(mask.shape)}"
        )
    safe_target = torch.where(mask, target, torch.ones_like(target))
    errors = pointwise_depth_errors(form, pred, safe_target)
    return _masked_reduce(errors, trim_mask(errors, mask, trim), normalization)


def _group_sum(values: Tensor, groups: Tensor, num_groups: int) -> Tensor:
    if num_groups == 1:  # a plain reduction: index_add_ into one slot serialises on its atomics (45 ms on an H200)
        return values.sum().reshape(1)
    return torch.zeros(num_groups, dtype=values.dtype, device=values.device).index_add_(0, groups, values)


def grouped_pearson(
    x: Tensor, y: Tensor, mask: Tensor, groups: Tensor, num_groups: int, min_pixels: int
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pearson correlation of x and y over the masked elements of each group.

    Returns (r [G], valid [G], count [G], residual [same as x]): a group is valid with at least `min_pixels` masked
    elements (and 2) and non-constant x and y; `residual` = |z_x - z_y| (population-standardised within the group),
    the per-pixel term of 1 - r = mean over the group of (z_x - z_y)^2 / 2, used for trimming. Invalid groups are
    sanitised before every square root, so gradients stay finite (zero) there.
    """
    x, y, m = x.reshape(-1), y.reshape(-1), mask.reshape(-1)
    g = groups.reshape(-1)
    w = m.to(x.dtype)
    n = _group_sum(w, g, num_groups)
    n_safe = n.clamp(min=1)
    mx = _group_sum(w * x, g, num_groups) / n_safe
    my = _group_sum(w * y, g, num_groups) / n_safe
    dx = torch.where(m, x - mx[g], torch.zeros_like(x))
    dy = torch.where(m, y - my[g], torch.zeros_like(y))
    vx = _group_sum(dx * dx, g, num_groups) / n_safe
    vy = _group_sum(dy * dy, g, num_groups) / n_safe
    cov = _group_sum(dx * dy, g, num_groups) / n_safe
    varying_x = vx > (PEARSON_REL * mx) ** 2 + PEARSON_EPS
    varying_y = vy > (PEARSON_REL * my) ** 2 + PEARSON_EPS
    valid = (n >= max(min_pixels, 2)) & varying_x & varying_y
    den = torch.where(valid, vx * vy + PEARSON_EPS, torch.ones_like(vx))
    r = torch.where(valid, cov * torch.rsqrt(den), torch.zeros_like(cov))
    with torch.no_grad():
        sx = torch.rsqrt(torch.where(valid, vx + PEARSON_EPS, torch.ones_like(vx)))
        sy = torch.rsqrt(torch.where(valid, vy + PEARSON_EPS, torch.ones_like(vy)))
        residual = torch.where(valid[g], (dx * sx[g] - dy * sy[g]).abs(), torch.zeros_like(dx)).reshape(mask.shape)
    return r, valid, n, residual


def pearson_depth_loss(
    pred_disparity: Tensor,
    target_disparity: Tensor,
    mask: Tensor,
    groups: Tensor,
    num_groups: int,
    min_pixels: int = 16,
    normalization: Normalization = "masked",
    trim: float = 0.0,
) -> Tensor:
    """1 - corr(1/d_hat, 1/d) per group, over the masked pixels; groups are whole images (`pearson`), fixed patches
    (`patch-pearson`) or the rays of each image in a ray batch.

    "masked": mean of 1 - r over the valid groups (groups with too few pixels or a constant target left out);
    "all": sum over valid groups of n_g (1 - r_g) divided by all pixels, so supervising fewer pixels weakens the
    term as it does for the pointwise forms. 0, with zero gradients, when no group is valid. With `trim` > 0 the
    fraction of largest |z_x - z_y| (over all groups together) is left out and the correlations are recomputed.

    Disparity against disparity: scale- and shift-invariant in disparity space, so for a prior aligned in disparity
    space (1/d = s x + t of the network output x, before clipping) it is the correlation with the raw network output.
    Sources: FSGS (VITA-Group/FSGS train.py: min(1 - corr(-midas, d_hat), 1 - corr(1/(midas + 200), d_hat)), both
    terms rendered *depth* against a disparity-like map, the sign explained in VITA-Group/FSGS#1, #30); SparseGS
    `pearson_depth_loss` / `local_pearson_loss` (ForMyCat/SparseGS@e12bb2a:utils/loss_utils.py) and DN-Splatter's
    `PearsonDepthLoss` / `LocalPearsonDepthLoss` (maturk/dn-splatter@33b52d4). FSGS's min of two forms hedges an
    unknown prior (its second term's +200 shift is tuned to MiDaS); depth against disparity cannot reach r = 1 for a
    correct render over a wide depth range (1/d is not affine in d over 2-80 m), so for our aligned prior both sides
    are taken in disparity space, where d_hat = d is an optimum.
    """
    shape = pred_disparity.shape
    if target_disparity.shape != shape or mask.shape != shape or groups.shape != shape:
        raise ValueError(
            f"shapes differ: pred {tuple(shape)}, target {tuple(target_disparity.shape)}, mask {tuple(mask.shape)}, "
            f"groups {tuple(groups.shape)}"
        )
    target_disparity = torch.where(mask, target_disparity, torch.zeros_like(target_disparity))
    r, valid, n, residual = grouped_pearson(pred_disparity, target_disparity, mask, groups, num_groups, min_pixels)
    if trim > 0:
        mask = trim_mask(residual, mask, trim)
        r, valid, n, _ = grouped_pearson(pred_disparity, target_disparity, mask, groups, num_groups, min_pixels)
    per_group = torch.where(valid, 1 - r, torch.zeros_like(r))
    if normalization == "masked":
        return per_group.sum() / valid.sum().clamp(min=1).to(r.dtype)
    return (per_group * n).sum() / mask.numel()


def patch_groups(height: int, width: int, patch: int, device=None) -> Tuple[Tensor, int]:
    """Patch index of every pixel of an [H, W, 1] image for fixed non-overlapping `patch` x `patch` patches from the
    top-left corner (edge patches are partial), and the number of patches."""
    rows = torch.arange(height, device=device) // patch
    cols = torch.arange(width, device=device) // patch
    per_row = -(-width // patch)
    ids = rows[:, None] * per_row + cols[None, :]
    return ids[..., None], (-(-height // patch)) * per_row


def clipped_fallback(target: Tensor, valid: Tensor) -> Tensor:
    """Pixels whose target equals the maximum valid target (within CLIP_REL_TOL relative): where an aligned prior was
    clipped at max_depth, when the scene has no clip masks. Empty when nothing is valid."""
    top = torch.where(valid, target, torch.zeros_like(target)).max()
    return valid & (target >= top * (1 - CLIP_REL_TOL)) & (top > 0)


def depth_lambda_at(step: int, depth_lambda: float, schedule: str, final: float, steps: int) -> float:
    """The depth weight at `step`: constant, or log-linear ("exponential", Inria 3DGS `depth_l1_weight_init` 1.0 ->
    `_final` 0.01 through `get_expon_lr_func`) from `depth_lambda` at step 0 to `final` at step steps - 1, then
    held."""
    if schedule == "constant" or depth_lambda == 0:
        return depth_lambda
    t = min(max(step / max(steps - 1, 1), 0.0), 1.0)
    return math.exp((1 - t) * math.log(depth_lambda) + t * math.log(final))
