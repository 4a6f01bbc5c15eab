"""Phase parity_checkpoint: gsplat vs the torch rasterizer on a trained RGB-only model's Gaussians, forward on every
test view, then gradients on test view 0 (the same weighted sum of outputs as parity_random). The model is the
pipeline phase's when it ran in this work folder, else one trained here like the pipeline's first stage.
Keys: parity_checkpoint, parity_checkpoint_gradients."""

from __future__ import annotations

from benchmarks.gpu_phases.pipeline import ITERS, SMOKE_ITERS
from benchmarks.gpu_phases.rasterizers import pair
from benchmarks.gpu_phases.shared import Context, bench_train, pipeline_models, settings
from benchmarks.parity import compare_gradients, compare_renders, view_params


def rgb_checkpoint(ctx: Context):
    """(config.yml, where it came from)."""
    models = pipeline_models(ctx)
    if models is not None:
        return models["rgb_config"], models["source"]
    iters = ctx.size(ITERS, SMOKE_ITERS)
    return bench_train(
        ctx, settings(ctx, iters, 0.0), ctx.work / "rgb_for_parity"
    ), f"own training ({iters} iterations)"


def run(ctx: Context) -> None:
    from reliable_depth.masks import load_pipeline

    fn_a, fn_b = pair(ctx.device)
    config_path, source = rgb_checkpoint(ctx)
    _, pipeline, _, _ = load_pipeline(config_path)
    model, cameras = pipeline.model, pipeline.datamanager.eval_dataset.cameras
    views = [compare_renders(*view_params(model, cameras, i), fn_a, fn_b) for i in range(len(cameras))]
    ctx.record["parity_checkpoint"] = {
        "gaussians": int(model.num_points),
        "size": f"{int(cameras.width[0])}x{int(cameras.height[0])}",
        "source": source,
        "views": views,
    }
    ctx.save()
    grads = compare_gradients(*view_params(model, cameras, 0), fn_a, fn_b)
    ctx.record["parity_checkpoint_gradients"] = {"gaussians": int(model.num_points), "view": 0, **grads}
    ctx.save()
