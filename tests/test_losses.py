"""The masked depth objective on hand-computed cases, and the resolution-schedule downscaling."""

from __future__ import annotations

import pytest
import torch

from reliable_depth.losses import (
    depth_loss_weights,
    downscale_depth_and_mask,
    expected_depth_squared_error,
    masked_depth_mse,
    valid_depth,
    weighted_squared_error,
)


def test_masked_mse_hand_computed():
    pred = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    target = torch.tensor([[1.5], [0.0], [5.0], [4.0]])
    mask = torch.tensor([[True], [True], [True], [False]])
    m_eff = mask & valid_depth(target)  # the zero target is not supervised
    assert m_eff.squeeze().tolist() == [True, False, True, False]
    assert masked_depth_mse(pred, target, m_eff).item() == (0.25 + 4.0) / 2
    assert masked_depth_mse(pred, target, m_eff, normalization="all").item() == (0.25 + 4.0) / 4


def test_empty_mask_gives_zero_not_nan():
    pred = torch.rand(5, 7, 1, requires_grad=True)
    loss = masked_depth_mse(pred, torch.rand(5, 7, 1), torch.zeros(5, 7, 1, dtype=torch.bool))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(pred.grad, torch.zeros_like(pred))


def test_all_true_mask_is_plain_mse():
    pred, target = torch.rand(6, 4, 1), torch.rand(6, 4, 1) + 0.1
    assert torch.isclose(
        masked_depth_mse(pred, target, torch.ones(6, 4, 1, dtype=torch.bool)), ((pred - target) ** 2).mean()
    )


def test_downscale_never_averages_invalid_zeros():
    depth = torch.tensor([[2.0, 0.0, 7.0, 9.0], [4.0, 0.0, 0.0, 0.0], [1.0, 1.0, 3.0, 3.0]])[..., None]
    mask = depth > 0
    mask[0, 3] = False  # a valid depth that the reliability mask excludes
    d, m = downscale_depth_and_mask(depth, mask, 2)
    assert d.shape == (1, 2, 1) and m.dtype == torch.bool  # cropped to (H // 2, W // 2) like Splatfacto's resize
    assert d[0, 0, 0].item() == 3.0  # mean of 2 and 4, not of 2, 0, 4, 0
    assert d[0, 1, 0].item() == 7.0  # 9 is masked out
    assert m.all()
    empty_d, empty_m = downscale_depth_and_mask(torch.zeros(4, 4, 1), torch.zeros(4, 4, 1, dtype=torch.bool), 2)
    assert not empty_m.any() and torch.equal(empty_d, torch.zeros(2, 2, 1))


def test_weighted_squared_error_gradient_matches_autograd_of_the_formula():
    pred = torch.randn(7, 5, 1, dtype=torch.float64, requires_grad=True)
    target = torch.randn(7, 5, 1, dtype=torch.float64)
    mask = torch.rand(7, 5, 1) > 0.4
    target_z, weights = depth_loss_weights(target, mask, scale=0.3)
    assert torch.autograd.gradcheck(lambda p: weighted_squared_error(p, target_z, weights), (pred,))
    loss = masked_depth_mse(pred, target, mask)
    (grad,) = torch.autograd.grad(loss, pred)
    ref = pred.detach().clone().requires_grad_(True)
    ((ref - target)[mask] ** 2).mean().backward()
    assert torch.allclose(grad, ref.grad) and torch.isclose(loss, ((pred - target)[mask] ** 2).mean())


def test_unsupervised_nan_and_inf_targets_do_not_leak():
    pred = torch.ones(4, 4, 1, requires_grad=True)
    target = torch.full((4, 4, 1), 2.0)
    target[0, 0], target[1, 1] = float("nan"), float("inf")
    mask = valid_depth(target)
    loss = masked_depth_mse(pred, target, mask)
    loss.backward()
    assert loss.item() == 1.0 and torch.isfinite(pred.grad).all() and pred.grad[0, 0].item() == 0.0
    d, m = downscale_depth_and_mask(target, mask, 2)
    assert torch.isfinite(d).all() and d[0, 0, 0].item() == 2.0 and m.all()


def test_shape_mismatch_is_an_error_not_a_broadcast():
    with pytest.raises(ValueError, match="shapes differ"):
        weighted_squared_error(torch.zeros(4, 4, 1), torch.zeros(4, 4), torch.zeros(4, 4, 1))


def test_expected_depth_loss_is_the_masked_mse_of_accumulated_over_alpha():
    g = torch.Generator().manual_seed(0)
    alpha = (torch.rand(6, 5, 1, generator=g, dtype=torch.float64) * 0.98 + 0.02).requires_grad_(True)
    acc = (torch.rand(6, 5, 1, generator=g, dtype=torch.float64) * 20 * alpha.detach()).requires_grad_(True)
    target = torch.rand(6, 5, 1, generator=g, dtype=torch.float64) * 20 + 1
    mask = torch.rand(6, 5, 1, generator=g) > 0.3
    t, w = depth_loss_weights(target, mask, scale=0.1)
    loss = expected_depth_squared_error(acc, alpha, t, w)
    ref = 0.1 * masked_depth_mse(acc / alpha, target, mask)
    assert torch.isclose(loss, ref)
    grads = torch.autograd.grad(loss, (acc, alpha))
    ref_grads = torch.autograd.grad(ref, (acc, alpha))
    assert all(torch.allclose(a, b) for a, b in zip(grads, ref_grads))
    assert torch.autograd.gradcheck(lambda d, a: expected_depth_squared_error(d, a, t, w), (acc, alpha))


def test_expected_depth_loss_at_empty_pixels_matches_gsplats_clamped_division():
    acc = torch.tensor([[0.0], [3.0]], requires_grad=True)
    alpha = torch.tensor([[0.0], [0.5]], requires_grad=True)  # nothing rendered at the first pixel
    t, w = depth_loss_weights(torch.tensor([[4.0], [4.0]]), torch.ones(2, 1, dtype=torch.bool))
    loss = expected_depth_squared_error(acc, alpha, t, w)
    loss.backward()
    assert loss.item() == (16.0 + 4.0) / 2  # ED = 0 where alpha = 0, as gsplat's D / max(alpha, 1e-10)
    assert alpha.grad[0].item() == 0.0 and torch.isfinite(acc.grad).all()


def test_expected_depth_loss_scale_is_a_factor_on_value_and_gradients():
    g = torch.Generator().manual_seed(1)
    alpha = (torch.rand(5, 4, 1, generator=g, dtype=torch.float64) * 0.9 + 0.1).requires_grad_(True)
    acc = (torch.rand(5, 4, 1, generator=g, dtype=torch.float64) * 5 * alpha.detach()).requires_grad_(True)
    t, w = depth_loss_weights(torch.rand(5, 4, 1, generator=g, dtype=torch.float64) + 1, torch.rand(5, 4, 1) > 0.2)
    plain = expected_depth_squared_error(acc, alpha, t, w)
    scaled = expected_depth_squared_error(acc, alpha, t, w, scale=0.3)
    assert torch.isclose(scaled, 0.3 * plain)
    grads = torch.autograd.grad(scaled, (acc, alpha))
    ref = torch.autograd.grad(0.3 * plain, (acc, alpha))
    assert all(torch.allclose(a, b) for a, b in zip(grads, ref))
    assert torch.autograd.gradcheck(lambda d, a: expected_depth_squared_error(d, a, t, w, 0.3), (acc, alpha))
