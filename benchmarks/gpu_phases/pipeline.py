"""Phase pipeline: the three-stage pipeline (reliable_depth.protocol.run.run_pipeline) at full resolution, tau 0.18,
lambda 0.1, 3000 iterations per stage, after a warm-up training; then the mask rebuilt from cached renders and one
global-supervision training (tau 1) for the end-to-end ratios. Keys: warmup_seconds, pipeline."""

from __future__ import annotations

import shutil
import time

from benchmarks.common import read_optional
from benchmarks.gpu_phases.shared import Context, aligned_scene, bench_train, pipeline_models, settings

ITERS, SMOKE_ITERS = 3000, 10


def run(ctx: Context) -> None:
    from reliable_depth.io import read_json
    from reliable_depth.masks import build_mask
    from reliable_depth.protocol.config import MaskConfig, PipelineConfig, SupervisionConfig, TrainConfig
    from reliable_depth.protocol.run import run_pipeline
    from reliable_depth.protocol.training import evaluate

    scene = aligned_scene(ctx)
    run_dir, global_dir = ctx.work / "pipeline", ctx.work / "global"
    for folder in (run_dir, global_dir, ctx.work / "warmup"):
        shutil.rmtree(folder, ignore_errors=True)  # a resumed pipeline would skip its stages
    iters = ctx.size(ITERS, SMOKE_ITERS)

    # Kernels loaded and the allocator grown, so that the pipeline's first stage does not pay for it.
    t = time.perf_counter()
    bench_train(ctx, settings(ctx, ctx.size(100, 10), 0.1), ctx.work / "warmup")
    ctx.record["warmup_seconds"] = time.perf_counter() - t

    config = PipelineConfig(
        data=scene,
        output=run_dir,
        train=TrainConfig(iters=iters, device=ctx.device, save_every=10**9, init="lidar"),  # what the timings ran
        mask=MaskConfig(tau=0.18),
        supervision=SupervisionConfig(lam=0.1),
    )
    t0 = time.perf_counter()
    summary = run_pipeline(config, log=ctx.log)
    pipe = {"end_to_end_seconds": time.perf_counter() - t0}
    base, top = read_json(run_dir / "rgb" / "manifest.json"), read_json(run_dir / "manifest.json")
    pipe["stage_seconds"] = {k: v["seconds"] for m in (base, top) for k, v in m["stages"].items()}
    models = pipeline_models(ctx)
    for stage, manifest, folder in (("rgb", base, run_dir / "rgb"), ("masked", top, run_dir)):
        config_path = models[f"{stage}_config"]
        pipe[f"train_{stage}_breakdown"] = read_optional(config_path.parent / "timing.json")
        eval_json = folder / manifest["stages"][f"eval_{stage}"]["outputs"]["eval"]
        pipe[f"eval_{stage}_breakdown"] = read_json(eval_json)["seconds"]
    pipe["rgb_only"] = summary["rgb_only"]
    pipe["masked_tau0.18"] = summary["masked"]
    pipe["end_to_end_over_rgb_training"] = pipe["end_to_end_seconds"] / pipe["stage_seconds"]["train_rgb"]
    t = time.perf_counter()
    meta = build_mask(models["rgb_config"], 0.18, "bench_mask_timing", prior_dir=models["depth_dir"])
    pipe["mask_seconds_per_view_cached_renders"] = (time.perf_counter() - t) / len(meta["frames"])
    pipe["mask_fraction"] = summary["mask"]["fraction"]
    validation = read_json(run_dir / "validation" / "validation.json")
    pipe["validation"] = [
        {k: r[k] for k in ("tau", "mae_in", "mae_out", "ratio", "mask_fraction")} for r in validation.get("taus", [])
    ]
    ctx.record["pipeline"] = pipe
    ctx.save()

    # Global supervision (tau = 1, lambda 0.1, the pipeline's aligned prior): the other reference of the ratio.
    t = time.perf_counter()
    glob = bench_train(ctx, settings(ctx, iters, 0.1, depth_dir=models["depth_dir"]), global_dir / "model")
    pipe["global_train_seconds"] = time.perf_counter() - t
    pipe["train_global_breakdown"] = read_optional(glob.parent / "timing.json")
    pipe["global_tau1"] = evaluate(glob, global_dir / "eval.json")["results"]
    pipe["end_to_end_over_global_training"] = pipe["end_to_end_seconds"] / pipe["global_train_seconds"]
    ctx.save()
