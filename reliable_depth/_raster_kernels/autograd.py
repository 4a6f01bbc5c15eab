"""Autograd Functions over the compiled kernels: projection, SH colours and SSIM, each with its analytic backward.

Each takes and returns what the torch path computes (`reliable_depth.rasterizer.rasterization_torch`'s projection
and SH steps, pytorch_msssim's SSIM), so the two paths are interchangeable and checked against each other in
float64 (tests/test_raster_kernels.py). Gradients per camera are summed over cameras in a fixed order.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor


def _c(t: Tensor, dtype: torch.dtype) -> Tensor:
    return t.detach().to(dtype).contiguous()


class Project(torch.autograd.Function):
    """gsplat's fully_fused_projection (pinhole) from means, quats and (positive) scales; no viewmat gradient."""

    @staticmethod
    def forward(ctx, means, quats, scales, viewmats, Ks, width, height, eps2d, near, far, compensations, module):
        dt = means.dtype
        inputs = [_c(t, dt) for t in (means, quats, scales, viewmats, Ks)]
        radii, means2d, depths, conics, comps = module.project_forward(
            *inputs, width, height, eps2d, near, far, compensations
        )
        ctx.save_for_backward(*inputs)
        ctx.args = (width, height, eps2d, near, far, module)
        ctx.mark_non_differentiable(radii)
        ctx.set_materialize_grads(False)
        return radii, means2d, depths, conics, comps

    @staticmethod
    def backward(ctx, _v_radii, v_m2d, v_d, v_con, v_comp):
        means, quats, scales, viewmats, Ks = ctx.saved_tensors
        width, height, eps2d, near, far, module = ctx.args
        C, N = viewmats.shape[0], means.shape[0]
        dt = means.dtype

        def grad(v, *shape):
            return means.new_zeros(C, N, *shape) if v is None else _c(v, dt)

        v_means, v_quats, v_scales = module.project_backward(
            means, quats, scales, viewmats, Ks, width, height, eps2d, near, far,
            grad(v_m2d, 2), grad(v_d), grad(v_con, 3), None if v_comp is None else _c(v_comp, dt),
        )  # fmt: skip
        return v_means.sum(0), v_quats.sum(0), v_scales.sum(0), *([None] * 9)


class SHColors(torch.autograd.Function):
    """max(SH(coeffs[..., :n_bases, :], normalize(means - campos)) + 0.5, 0) per camera: [C, N, 3]."""

    @staticmethod
    def forward(ctx, n_bases, coeffs, means, campos, module):
        dt = means.dtype
        inputs = [_c(t, dt) for t in (coeffs, means, campos)]
        ctx.save_for_backward(*inputs)
        ctx.args = (n_bases, module)
        return module.sh_forward(n_bases, *inputs)

    @staticmethod
    def backward(ctx, v_colors):
        coeffs, means, campos = ctx.saved_tensors
        n_bases, module = ctx.args
        v_coeffs, v_means = module.sh_backward(n_bases, coeffs, means, campos, _c(v_colors, means.dtype))
        v_coeffs = v_coeffs.sum(0) if coeffs.dim() == 3 else v_coeffs
        return None, v_coeffs, v_means.sum(0), None, None


_WINDOWS = {}


def gaussian_window(dtype: torch.dtype) -> Tensor:
    """pytorch_msssim's 11-tap window (sigma 1.5), built as it builds it (float32, then cast)."""
    if dtype not in _WINDOWS:
        coords = torch.arange(11, dtype=torch.float) - 5
        g = torch.exp(-(coords**2) / (2 * 1.5**2))
        _WINDOWS[dtype] = (g / g.sum()).to(dtype).contiguous()
    return _WINDOWS[dtype]


class SSIM(torch.autograd.Function):
    """pytorch_msssim.ssim(x, y, data_range, size_average=True) of [H, W, C] images; gradient for y only."""

    @staticmethod
    def forward(ctx, x, y, data_range, win, module):
        dt = y.dtype
        x, y, win = _c(x, dt), _c(y, dt), _c(win, dt)
        H, W, C = x.shape
        row_sums, coef = module.ssim_forward(x, y, win, (0.01 * data_range) ** 2, (0.03 * data_range) ** 2)
        ctx.save_for_backward(x, y, win, coef)
        ctx.module = module
        ctx.count = C * (H - 10) * (W - 10)
        return row_sums.sum() / ctx.count

    @staticmethod
    def backward(ctx, v):
        x, y, win, coef = ctx.saved_tensors
        dy = ctx.module.ssim_backward(x, y, win, coef, float(v) / ctx.count)
        return None, dy, None, None, None


def ssim_hwc(
    x: Tensor, y: Tensor, data_range: float = 1.0, module=None, win: Optional[Tensor] = None
) -> Optional[Tensor]:
    """SSIM of [H, W, C] images through the compiled kernel, or None where it does not apply (no kernel, a CUDA
    tensor, an image smaller than the window, a gradient asked for x, another dtype). `win`: the 11 window
    weights (default pytorch_msssim's, sigma 1.5)."""
    if module is None:
        from reliable_depth._raster_kernels import load_composite_kernel

        module = load_composite_kernel()
    ok = (
        module is not None
        and x.device.type == y.device.type == "cpu"
        and x.dim() == y.dim() == 3
        and x.shape == y.shape
        and min(x.shape[:2]) >= 11
        and y.dtype in (torch.float32, torch.float64)
        and not (x.requires_grad and torch.is_grad_enabled())
    )
    if not ok or (win is not None and win.numel() != 11):
        return None
    return SSIM.apply(x, y, float(data_range), gaussian_window(y.dtype) if win is None else win.reshape(-1), module)
