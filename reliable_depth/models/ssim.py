"""Splatfacto's SSIM (pytorch_msssim) through the compiled CPU kernel where it applies.

Splatfacto calls `self.ssim(gt[None], pred[None])` on [1, C, H, W] views of [H, W, C] images; on a CPU pytorch_msssim
runs ten grouped 1D convolutions forward and their transposes backward, which cost more than the rest of the loss.
`CpuSSIM` wraps the module: a single CPU image pair whose first image needs no gradient goes to
`reliable_depth._raster_kernels.autograd.ssim_hwc` (the same value to 1e-6 in float32, tests/test_raster_kernels.py);
anything else (CUDA tensors, batches, no compiler, `RELIABLE_DEPTH_RASTER_KERNEL=torch`) to pytorch_msssim as before.
"""

from __future__ import annotations

import os

import torch
from torch import Tensor


class CpuSSIM(torch.nn.Module):
    def __init__(self, ssim: torch.nn.Module):
        super().__init__()
        self.inner = ssim

    def forward(self, X: Tensor, Y: Tensor) -> Tensor:
        inner = self.inner
        plain = inner.size_average and tuple(inner.K) == (0.01, 0.03) and not inner.nonnegative_ssim
        if X.device.type == "cpu" and X.dim() == 4 and X.shape[0] == 1 and plain and inner.win.shape[-1] == 11:
            if os.environ.get("RELIABLE_DEPTH_RASTER_KERNEL", "").strip().lower() != "torch":
                from reliable_depth._raster_kernels.autograd import ssim_hwc

                win = inner.win.reshape(-1, 11)[0]
                value = ssim_hwc(X[0].permute(1, 2, 0), Y[0].permute(1, 2, 0), inner.data_range, win=win)
                if value is not None:
                    return value
        return inner(X, Y)
