"""Make nerfstudio 1.1.5 checkpoints load under torch >= 2.6 without TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD.

`torch.load` defaults to weights_only=True since torch 2.6, and nerfstudio's ExponentialDecayScheduler leaves
numpy float64 learning rates in the optimizer and scheduler state. Allowing exactly the numpy scalar and dtype
reconstructors keeps weights-only loading (no arbitrary pickles) and lets those checkpoints load.
"""

from __future__ import annotations

import numpy as np
import torch


def allow_numpy_scalars_in_checkpoints() -> None:
    if not hasattr(torch.serialization, "add_safe_globals"):
        return
    dtypes = [type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_)]
    torch.serialization.add_safe_globals([np.core.multiarray.scalar, np.dtype, *dtypes])


# --- gsplat internals -------------------------------------------------------------------------------------------
# The one place this package reaches into gsplat's private modules. gsplat 1.4.0's `gsplat/cuda/_torch_impl.py` is
# its own pure-torch reference of the CUDA kernels; the CPU rasterizer (reliable_depth/rasterizer.py) and its tests
# take projection, SH and tile intersection from it. Imported on first use: this module is imported with the package
# and must not pull in gsplat.

GSPLAT_TORCH_IMPL_FUNCTIONS = (
    "_quat_scale_to_covar_preci",
    "_fully_fused_projection",
    "_spherical_harmonics",
    "_isect_tiles",
)
"""The private functions of gsplat 1.4.0's gsplat/cuda/_torch_impl.py used here (through `gsplat_torch_impl`)."""


def gsplat_torch_impl(name: str):
    """`gsplat.cuda._torch_impl.<name>` for a name in GSPLAT_TORCH_IMPL_FUNCTIONS (fails loudly on any other)."""
    if name not in GSPLAT_TORCH_IMPL_FUNCTIONS:
        raise AttributeError(f"gsplat_torch_impl: {name!r} is not one of {GSPLAT_TORCH_IMPL_FUNCTIONS}")
    from gsplat.cuda import _torch_impl

    return getattr(_torch_impl, name)


# --- a prebuilt gsplat CUDA extension ---------------------------------------------------------------------------
PREBUILT_GSPLAT_ENV = "RD_GSPLAT_SO"
"""Path of a prebuilt gsplat 1.4.0 CUDA extension (.so) matching this torch/CUDA; skips gsplat's JIT build."""


def register_prebuilt_gsplat() -> bool:
    """Register $RD_GSPLAT_SO as `gsplat.csrc` (what gsplat's _backend imports before it would build the kernels).

    Called by every process that trains (pipeline, sweep workers), so jobs started as subprocesses use it too.
    Returns whether a kernel was registered. gsplat 1.4.0 `gsplat/cuda/_backend.py` tries `from gsplat import csrc`
    first; the module must be registered before gsplat's CUDA backend is first used.
    """
    import importlib.machinery
    import importlib.util
    import os
    import sys

    path = os.environ.get(PREBUILT_GSPLAT_ENV)
    if not path or "gsplat.csrc" in sys.modules:
        return "gsplat.csrc" in sys.modules
    if not os.path.exists(path):
        raise FileNotFoundError(f"{PREBUILT_GSPLAT_ENV}={path}: file not found")
    import gsplat

    loader = importlib.machinery.ExtensionFileLoader("gsplat_cuda", path)
    spec = importlib.util.spec_from_file_location("gsplat_cuda", path, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    sys.modules["gsplat.csrc"] = module
    gsplat.csrc = module
    return True
