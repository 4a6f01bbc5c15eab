"""Phase depth_term: the depth term alone on a trained masked model's Gaussians at full resolution, through the
model's own get_outputs / get_loss_dict, forward + backward (no optimizer step), the variants interleaved:
lambda0 (RGB render, stock losses), channel_only (lambda > 0 without its loss: the extra channel), channel_and_loss.
The model is the pipeline phase's, else a short training's. Keys: depth_term_cost."""

from __future__ import annotations

import statistics
import time
from types import SimpleNamespace

from benchmarks.common import paired_stats
from benchmarks.gpu_phases.shared import Context, models

WARM_REPS = 10
"""Untimed repetitions of each variant first (smoke: 2)."""


def depth_term_cost(ctx: Context, config_path, reps: int) -> dict:
    import torch

    from reliable_depth.masks import load_pipeline

    _, pipeline, _, _ = load_pipeline(config_path)
    model, dm = pipeline.model, pipeline.datamanager
    model.train()
    # Past the resolution and SH schedules (full resolution, full SH degree); no optimizer steps are taken.
    model.step_cb(SimpleNamespace(optimizers={}), 10**6)
    camera, batch = dm.next_train(0)
    params = list(model.gauss_params.values())
    lam = model.config.depth_lambda

    def step(depth_lambda: float, depth_loss: bool) -> None:
        model.config.depth_lambda = depth_lambda
        outputs = model.get_outputs(camera)
        losses = model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))
        if not depth_loss:
            losses.pop("depth_loss", None)
        torch.autograd.grad(sum(losses.values()), params, allow_unused=True)

    variants = {"lambda0": (0.0, False), "channel_only": (lam, False), "channel_and_loss": (lam, True)}
    times = {k: [] for k in variants}
    warm = ctx.size(WARM_REPS, 2)
    for r in range(reps + warm):
        for name, (value, with_loss) in variants.items():
            ctx.sync()
            t = time.perf_counter()
            step(value, with_loss)
            ctx.sync()
            if r >= warm:
                times[name].append(time.perf_counter() - t)
    model.config.depth_lambda = lam
    res = {k: {"median_ms": 1000 * statistics.median(v)} for k, v in times.items()}
    res["extra_channel"] = paired_stats(times["channel_only"], times["lambda0"])
    res["depth_loss"] = paired_stats(times["channel_and_loss"], times["channel_only"])
    res["whole_term"] = paired_stats(times["channel_and_loss"], times["lambda0"])
    res.update(gaussians=int(model.num_points), size=f"{int(camera.width)}x{int(camera.height)}", reps=reps)
    return res


def run(ctx: Context) -> None:
    trained = models(ctx)
    ctx.record["depth_term_cost"] = {
        **depth_term_cost(ctx, trained["masked_config"], ctx.size(300, 5)),
        "source": trained["source"],
    }
    ctx.save()
