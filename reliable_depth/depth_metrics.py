"""Depth error statistics (MAE, AbsRel, RMSE in metres): the one place their formulas are written.

The alignment record, the mask validation and ns-eval all take them from here; each caller keeps its own choice of
scored pixels and its own way of saying "no pixel" (NaN or None). Inputs are numpy arrays or torch tensors, and the
arithmetic stays in their type and dtype (float32 on a GPU for ns-eval, float64 in numpy), so each caller's numbers
are the same as when it computed them itself.
"""

from __future__ import annotations

import math
from typing import Dict

import numpy as np


def depth_errors(err, gt) -> Dict[str, float]:
    """MAE, AbsRel and RMSE of the errors `err` = pred - gt at the scored pixels (1-D, same length as `gt`).

    NaN for all three when there is no scored pixel.
    """
    if len(err) == 0:
        return {"mae": math.nan, "abs_rel": math.nan, "rmse": math.nan}
    absolute = abs(err)
    mse = (err**2).mean()
    # numpy reduces to a numpy scalar; a tensor's root is taken in its dtype on its device.
    rmse = np.sqrt(mse) if isinstance(mse, np.generic) else mse.sqrt()
    return {"mae": float(absolute.mean()), "abs_rel": float((absolute / gt).mean()), "rmse": float(rmse)}
