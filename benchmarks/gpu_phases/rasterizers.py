"""The two rasterizers the parity phases compare, called directly (so `reliable_depth.rasterizer.BACKEND_CALLS`,
which counts the dispatcher's calls during training, does not count them)."""

from __future__ import annotations

from typing import Tuple


def pair(device: str) -> Tuple:
    """(A, B): gsplat's CUDA rasterization and the torch rasterizer. On the CPU (smoke runs) gsplat's CUDA backend
    is absent and the torch path stands in for A, so the code runs (the numbers then say nothing)."""
    from reliable_depth.rasterizer import rasterization_torch

    if device != "cuda":
        return rasterization_torch, rasterization_torch
    from gsplat.rendering import rasterization

    return rasterization, rasterization_torch
