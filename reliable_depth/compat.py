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
