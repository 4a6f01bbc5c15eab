"""The depth-loss settings both masked models share, and their checks (no torch: the protocol's settings import it).

`DepthLossOptions` is the supervised model's depth loss (`supervision.depth` in the protocol, a sweep variant's
`model`); `DepthModelOptions` adds what each model config also carries (the weight, the depth metrics' range). The
loss functions that read them are reliable_depth/losses.py.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal, Optional

from reliable_depth.io import DataError
from reliable_depth.paper import MAX_DEPTH

DepthLossForm = Literal["mse", "l1", "inverse-l1", "log-l1", "pearson", "patch-pearson"]
POINTWISE_FORMS = ("mse", "l1", "inverse-l1", "log-l1")
CORRELATION_FORMS = ("pearson", "patch-pearson")
RAY_BATCH_FORMS = ("mse", "l1", "inverse-l1", "log-l1", "pearson")
"""Forms a ray-batch model accepts: patch-pearson needs image structure (patches) that random rays do not have."""

Normalization = Literal["masked", "all"]


@dataclass
class DepthLossOptions:
    """The depth-loss options both methods share (`--pipeline.model.depth-loss` etc.)."""

    depth_loss: DepthLossForm = "mse"
    """Form of the depth term over M_eff (reliability mask AND valid depth [AND not clipped]). mse: (d_hat - d)^2,
    the paper's eq. 6; l1: |d_hat - d|; inverse-l1: |1/d_hat - 1/d| (Inria 3DGS, gsplat, PVG); log-l1:
    |log d_hat - log d|; pearson: 1 - corr(1/d_hat, 1/d) over each image's supervised pixels (FSGS, DN-Splatter;
    on ray batches over each image's rays in the batch); patch-pearson: mean of 1 - corr(1/d_hat, 1/d) over fixed
    depth-patch-size patches (SparseGS; images only). d_hat is the rendered expected depth."""
    depth_lambda_schedule: Literal["constant", "exponential"] = "constant"
    """'constant': depth-lambda throughout; 'exponential': log-linear from depth-lambda at step 0 to
    depth-lambda-final at step depth-schedule-steps - 1 (Inria 3DGS: 1.0 -> 0.01), then held."""
    depth_lambda_final: float = 0.001
    """Depth weight at the last step of the exponential schedule (absolute, not a ratio; > 0)."""
    depth_schedule_steps: int = 30000
    """Run length the schedule spans, in absolute steps; the method configs set it to their iterations. Set it when
    changing max-num-iterations (a resumed run keeps the total, not the remaining count)."""
    depth_trim: float = 0.0
    """Leave out this fraction of the supervised pixels with the largest error, per image (Splatfacto) or per ray
    batch (Street Gaussians: 0.05). For the pearson forms the error is |z_hat - z| of the standardised disparities."""
    supervise_clipped: bool = True
    """Supervise pixels whose aligned prior was clipped at max_depth (the paper). False leaves them out, using the
    scene's clip masks (`depth_clipped`); a scene without them falls back to the pixels whose target equals the
    image's (ray batch's) largest target within 1e-6 relative, with a warning."""
    depth_units: Literal["scene", "metres"] = "scene"
    """Units of d_hat and d inside the loss: 'scene' (the paper: metres x the dataparser's scale) or 'metres' (the
    pose scale undone, so one lambda transfers between scenes of different extent). pearson, patch-pearson and
    log-l1 are scale-invariant: the units do not change them."""
    depth_patch_size: int = 32
    """patch-pearson: side of the fixed non-overlapping patches, in pixels of the image rendered at that step."""
    depth_pearson_min_pixels: int = 16
    """pearson / patch-pearson: groups (image, patch, an image's rays in a batch) with fewer supervised pixels are
    left out of the mean."""
    depth_loss_normalization: Literal["masked", "all"] = "masked"
    """'masked': mean over the supervised pixels (rays) M_eff; 'all': sum over M_eff divided by all pixels (rays).
    Pearson forms: mean of 1 - r over the valid groups, or sum of n_g (1 - r_g) divided by all pixels (rays)."""


@dataclass
class DepthModelOptions(DepthLossOptions):
    """What both masked models add to nerfstudio's model config: the depth loss, its weight and the depth metrics'
    range. The protocol sets the weight from `supervision.lam` and the rest from `supervision.depth`."""

    depth_lambda: float = 0.1
    """Weight of the masked depth loss (the paper's lambda; 0 trains RGB only)."""
    max_eval_depth: float = MAX_DEPTH
    """Ground-truth depths beyond this many metres are left out of the depth metrics (KITTI's 80 m)."""


def check_depth_loss_options(cfg: DepthLossOptions, ray_batches: bool, depth_lambda: Optional[float] = None) -> None:
    """Reject option values the model cannot honour, naming the flag (`DataError`)."""
    allowed = RAY_BATCH_FORMS if ray_batches else POINTWISE_FORMS + CORRELATION_FORMS
    if cfg.depth_loss not in allowed:
        why = " (ray batches have no image patches)" if cfg.depth_loss == "patch-pearson" and ray_batches else ""
        raise DataError(f"--pipeline.model.depth-loss {cfg.depth_loss}: not available here{why}; one of {allowed}")
    if not 0.0 <= cfg.depth_trim < 1.0:
        raise DataError(f"--pipeline.model.depth-trim {cfg.depth_trim}: must be in [0, 1)")
    if cfg.depth_lambda_schedule not in ("constant", "exponential"):
        raise DataError(f"--pipeline.model.depth-lambda-schedule {cfg.depth_lambda_schedule}: constant or exponential")
    lam = getattr(cfg, "depth_lambda", 0) if depth_lambda is None else depth_lambda  # a model config has its own
    if cfg.depth_lambda_schedule == "exponential" and lam > 0:
        if not cfg.depth_lambda_final > 0:
            raise DataError(
                f"--pipeline.model.depth-lambda-final {cfg.depth_lambda_final}: the exponential schedule needs > 0"
            )
    if cfg.depth_schedule_steps < 1:
        raise DataError(f"--pipeline.model.depth-schedule-steps {cfg.depth_schedule_steps}: must be >= 1")
    if cfg.depth_units not in ("scene", "metres"):
        raise DataError(f"--pipeline.model.depth-units {cfg.depth_units}: scene or metres")
    if cfg.depth_patch_size < 2:
        raise DataError(f"--pipeline.model.depth-patch-size {cfg.depth_patch_size}: must be >= 2")
    if cfg.depth_pearson_min_pixels < 2:
        raise DataError(f"--pipeline.model.depth-pearson-min-pixels {cfg.depth_pearson_min_pixels}: must be >= 2")


def warn_schedule_length(cfg: DepthLossOptions, trainer) -> None:
    """Warn when an exponential depth schedule does not end where the training does (depth_schedule_steps not set
    after changing max_num_iterations)."""
    if trainer is None or cfg.depth_lambda_schedule != "exponential" or getattr(cfg, "depth_lambda", 0) == 0:
        return
    end = getattr(trainer, "_start_step", 0) + trainer.config.max_num_iterations
    if end != cfg.depth_schedule_steps:
        warnings.warn(
            f"--pipeline.model.depth-schedule-steps is {cfg.depth_schedule_steps} but training ends at step {end}: "
            "the depth weight will not reach depth-lambda-final at the last step"
        )
