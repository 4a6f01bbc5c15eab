"""The peers' depth-loss forms, trimming, the weight schedule and the clip fallback against direct computations."""

from __future__ import annotations

import math

import pytest
import torch

from reliable_depth.depth_options import DepthLossOptions, check_depth_loss_options
from reliable_depth.io import DataError
from reliable_depth.losses import (
    clipped_fallback,
    depth_lambda_at,
    inverse_depth,
    patch_groups,
    pearson_depth_loss,
    pointwise_depth_loss,
    trim_mask,
)

DIRECT = {
    "mse": lambda p, t: (p - t) ** 2,
    "l1": lambda p, t: (p - t).abs(),
    "inverse-l1": lambda p, t: (1 / p - 1 / t).abs(),
    "log-l1": lambda p, t: (torch.log(p) - torch.log(t)).abs(),
}


def sample(h=7, w=9, seed=0, keep=0.6):
    g = torch.Generator().manual_seed(seed)
    pred = (torch.rand(h, w, 1, generator=g, dtype=torch.float64) * 5 + 0.5).requires_grad_(True)
    target = torch.rand(h, w, 1, generator=g, dtype=torch.float64) * 5 + 0.5
    mask = torch.rand(h, w, 1, generator=g) < keep
    target[~mask] = 0.0  # unsupervised pixels carry the invalid marker
    return pred, target, mask


def direct_corr(x, y):
    return torch.corrcoef(torch.stack([x, y]))[0, 1]


@pytest.mark.parametrize("form", list(DIRECT))
@pytest.mark.parametrize("normalization", ["masked", "all"])
def test_pointwise_forms_match_the_direct_formula_and_its_gradient(form, normalization):
    pred, target, mask = sample()
    loss = pointwise_depth_loss(form, pred, target, mask, normalization)
    values = DIRECT[form](pred[mask], target[mask])
    ref = values.sum() / (mask.sum() if normalization == "masked" else mask.numel())
    assert torch.isclose(loss, ref)
    (grad,) = torch.autograd.grad(loss, pred)
    (ref_grad,) = torch.autograd.grad(ref, pred)
    assert torch.allclose(grad, ref_grad) and grad[~mask].abs().max() == 0
    assert torch.autograd.gradcheck(lambda p: pointwise_depth_loss(form, p, target, mask, normalization), (pred,))


@pytest.mark.parametrize("form", list(DIRECT) + ["pearson", "patch-pearson"])
def test_an_empty_mask_gives_zero_and_zero_finite_gradients(form):
    pred, target, _ = sample()
    empty = torch.zeros_like(target, dtype=torch.bool)
    for dtype in (torch.float64, torch.float32):
        p = pred.detach().to(dtype).requires_grad_(True)
        t = target.to(dtype)
        if form in DIRECT:
            loss = pointwise_depth_loss(form, p, t, empty, trim=0.05)
        else:
            groups, n = (
                patch_groups(7, 9, 4) if form == "patch-pearson" else (torch.zeros_like(empty, dtype=torch.long), 1)
            )
            loss = pearson_depth_loss(inverse_depth(p), inverse_depth(t), empty, groups, n, trim=0.05)
        (grad,) = torch.autograd.grad(loss, p)
        assert loss.item() == 0.0 and torch.equal(grad, torch.zeros_like(grad)), (form, dtype)


def test_inverse_and_log_forms_stay_finite_at_empty_pixels():
    pred = torch.tensor([[0.0], [2.0]], dtype=torch.float64, requires_grad=True)  # ED = 0: nothing rendered
    target = torch.tensor([[4.0], [4.0]], dtype=torch.float64)
    mask = torch.ones(2, 1, dtype=torch.bool)
    inv = pointwise_depth_loss("inverse-l1", pred, target, mask)
    assert inv.item() == pytest.approx((0.25 + 0.25) / 2)  # disparity 0 at the empty pixel
    (g,) = torch.autograd.grad(inv, pred)
    assert torch.isfinite(g).all() and g[0].item() == 0.0
    log = pointwise_depth_loss("log-l1", pred, target, mask)
    (g,) = torch.autograd.grad(log, pred)
    assert torch.isfinite(log) and torch.isfinite(g).all() and g[0].item() == 0.0


def test_pearson_is_one_minus_the_correlation_of_disparities():
    pred, target, mask = sample(seed=1)
    groups = torch.zeros_like(mask, dtype=torch.long)
    loss = pearson_depth_loss(inverse_depth(pred), inverse_depth(target), mask, groups, 1)
    ref = 1 - direct_corr(1 / pred[mask], 1 / target[mask])
    assert torch.isclose(loss, ref)
    (grad,) = torch.autograd.grad(loss, pred)
    (ref_grad,) = torch.autograd.grad(ref, pred)
    assert torch.allclose(grad, ref_grad)
    assert torch.autograd.gradcheck(
        lambda p: pearson_depth_loss(inverse_depth(p), inverse_depth(target), mask, groups, 1), (pred,)
    )
    # Scale- and shift-invariant in disparity space: an affine change of the prior's disparity changes nothing.
    affine = torch.where(mask, 1 / (3.0 / target.clamp(min=1e-9) + 0.2), torch.zeros_like(target))
    assert torch.isclose(pearson_depth_loss(inverse_depth(pred), inverse_depth(affine), mask, groups, 1), ref)
    # A render equal to the prior is the optimum; "all" weighs by the supervised share of the image.
    exact = pearson_depth_loss(inverse_depth(target), inverse_depth(target), mask, groups, 1)
    assert abs(exact.item()) < 1e-12
    share = mask.sum() / mask.numel()
    assert torch.isclose(
        pearson_depth_loss(inverse_depth(pred), inverse_depth(target), mask, groups, 1, normalization="all"),
        share * ref,
    )


def test_patch_pearson_averages_valid_fixed_patches():
    h, w, p, min_pixels = 10, 13, 4, 5  # partial patches at the right and bottom edges
    pred, target, mask = sample(h, w, seed=2, keep=0.7)
    mask[0:4, 4:8] = False
    mask[0, 4] = mask[1, 5] = True  # a patch with 2 supervised pixels: below min_pixels
    target[4:8, 0:4] = torch.where(mask[4:8, 0:4], 3.0, 0.0)  # constant target: no correlation defined
    groups, n = patch_groups(h, w, p)
    assert n == 3 * 4 and groups[9, 12, 0].item() == 11
    loss = pearson_depth_loss(inverse_depth(pred), inverse_depth(target), mask, groups, n, min_pixels)
    terms = []
    for i in range(0, h, p):
        for j in range(0, w, p):
            m = mask[i : i + p, j : j + p]
            x, y = 1 / pred[i : i + p, j : j + p][m], 1 / target[i : i + p, j : j + p][m].clamp(min=1e-9)
            if m.sum() >= min_pixels and y.std() > 0:
                terms.append(1 - direct_corr(x, y))
    assert 0 < len(terms) < n - 1  # the sparse and the constant patch are left out
    ref = torch.stack(terms).mean()
    assert torch.isclose(loss, ref)
    (grad,) = torch.autograd.grad(loss, pred)
    (ref_grad,) = torch.autograd.grad(ref, pred)
    assert torch.allclose(grad, ref_grad)
    assert torch.autograd.gradcheck(
        lambda q: pearson_depth_loss(inverse_depth(q), inverse_depth(target), mask, groups, n, min_pixels), (pred,)
    )


def test_trim_keeps_the_smallest_errors():
    errors = torch.tensor([5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 4.0, 6.0, 0.5, 100.0])
    mask = torch.ones_like(errors, dtype=torch.bool)
    mask[-1] = False  # an unsupervised pixel is never counted, however large its error
    kept = trim_mask(errors, mask, 0.25)  # n = 10: floor(2.5) = 2 pixels leave, the two largest (9 and 8)
    assert kept.tolist() == [True, True, False, True, True, True, False, True, True, True, False]
    assert torch.equal(trim_mask(errors, mask, 0.0), mask)
    assert not trim_mask(errors, torch.zeros_like(mask), 0.3).any()


@pytest.mark.parametrize("form", list(DIRECT))
def test_trimmed_pointwise_loss_is_the_mean_over_the_kept_pixels(form):
    pred, target, mask = sample(seed=3)
    loss = pointwise_depth_loss(form, pred, target, mask, trim=0.2)
    values = DIRECT[form](pred[mask], target[mask]).detach()
    n = int(mask.sum())
    kept = torch.sort(values).values[: n - math.floor(0.2 * n)]
    assert torch.isclose(loss, kept.mean())


def test_trimmed_pearson_drops_the_largest_standardised_residuals():
    pred, target, mask = sample(seed=4)
    groups = torch.zeros_like(mask, dtype=torch.long)
    loss = pearson_depth_loss(inverse_depth(pred), inverse_depth(target), mask, groups, 1, trim=0.1)
    x, y = (1 / pred[mask]).detach(), 1 / target[mask]
    zx, zy = (x - x.mean()) / x.std(unbiased=False), (y - y.mean()) / y.std(unbiased=False)
    n = x.numel()
    keep = torch.argsort((zx - zy).abs())[: n - math.floor(0.1 * n)]
    assert torch.isclose(loss, 1 - direct_corr(x[keep], y[keep]))


def test_exponential_schedule_is_log_linear_between_its_ends():
    lam = [depth_lambda_at(s, 1.0, "exponential", 0.01, 101) for s in (0, 50, 100, 500)]
    assert lam[0] == pytest.approx(1.0) and lam[2] == pytest.approx(0.01) and lam[3] == pytest.approx(0.01)
    assert lam[1] == pytest.approx(0.1)  # halfway in steps: the geometric mean
    assert depth_lambda_at(50, 0.3, "constant", 0.01, 101) == 0.3
    assert depth_lambda_at(50, 0.0, "exponential", 0.01, 101) == 0.0  # no depth term: nothing to schedule


def test_clip_fallback_finds_the_largest_targets():
    target = torch.tensor([[2.0], [80.0], [80.0 * (1 - 1e-7)], [79.0], [0.0]])
    valid = target > 0
    assert clipped_fallback(target, valid).squeeze().tolist() == [False, True, True, False, False]
    assert not clipped_fallback(torch.zeros(3, 1), torch.zeros(3, 1, dtype=torch.bool)).any()


def test_bad_options_name_their_flag():
    with pytest.raises(DataError, match="--pipeline.model.depth-loss patch-pearson.*ray batches"):
        check_depth_loss_options(DepthLossOptions(depth_loss="patch-pearson"), ray_batches=True)
    check_depth_loss_options(DepthLossOptions(depth_loss="pearson"), ray_batches=True)
    with pytest.raises(DataError, match="--pipeline.model.depth-trim"):
        check_depth_loss_options(DepthLossOptions(depth_trim=1.0), ray_batches=False)
    opts = DepthLossOptions(depth_lambda_schedule="exponential", depth_lambda_final=0.0)
    opts.depth_lambda = 0.1
    with pytest.raises(DataError, match="--pipeline.model.depth-lambda-final"):
        check_depth_loss_options(opts, ray_batches=False)
