"""Phase timing: per-iteration cost of stock Splatfacto and splatfacto-masked (lambda 0, lambda 0.1 global, lambda
0.1 with the tau 0.18 mask), all four in one process taking one iteration each in turn (order rotating every step),
each step seeded alike; with densification (the issue's setting) and without (identical Gaussian sets), then a
kernel profile of stock and the masked variant. Keys: timing, timing_mask, profile.

Every configuration comes from reliable_depth.protocol.training.trainer_config (30000-iteration schedules, as stock
Splatfacto); stock Splatfacto is that configuration with stock's pipeline and optimizers (the GPU only: it calls
.cuda()). Rasterizer calls are counted with reliable_depth.rasterizer.BACKEND_CALLS, which counts the calls of the
package's dispatcher: the masked variants' calls, not stock Splatfacto's (it calls gsplat directly).
"""

from __future__ import annotations

import collections
import copy
import random
import statistics
import time
from typing import Dict

import numpy as np

from benchmarks.common import paired_stats, run_iteration
from benchmarks.gpu_phases.shared import Context, bench_config, models, settings

SCHEDULE_ITERS = 30000
"""The schedule the variants are configured for (stock Splatfacto's), whatever number of steps is timed."""
PHASES = {"densification_on": ((1000, 200), (8, 2)), "densification_off": ((600, 100), (8, 2))}
"""(steps, warm-up steps) per setting, full and smoke."""
STOCK = "splatfacto (stock)"
MASKED = "splatfacto-masked lambda=0.1 tau=0.18 mask"


def variant_configs(ctx: Context, mask_name: str, densify: bool) -> Dict:
    """name -> TrainerConfig of each variant, writing under WORK/timing/<densify|fixed>/<name>."""
    from reliable_depth.protocol.config import SplatfactoOptions

    options = SplatfactoOptions(warmup_length=None if densify else 10**9)  # fixed: refinement never starts
    masked = {
        "splatfacto-masked lambda=0": (0.0, None),
        "splatfacto-masked lambda=0.1 global": (0.1, None),
        MASKED: (0.1, mask_name),
    }
    folder = ctx.work / "timing" / ("densify" if densify else "fixed")
    configs = {}
    if ctx.device == "cuda":
        configs[STOCK] = stock_config(bench_config(ctx, settings(ctx, SCHEDULE_ITERS, 0.0), folder / "stock"), densify)
    for name, (lam, mask) in masked.items():
        s = settings(ctx, SCHEDULE_ITERS, lam, mask, splatfacto=options)
        configs[name] = bench_config(ctx, s, folder / name.replace(" ", "_").replace("=", ""))
    return configs


def stock_config(config, densify: bool):
    """Our training's trainer settings with stock Splatfacto's pipeline and optimizers. nerfstudio's parser reads
    the PLY with open3d, absent on the GPU image, so the stock pipeline gets our parser (identical outputs, plyfile
    reader; the stock dataset ignores the rest)."""
    from nerfstudio.configs.method_configs import method_configs

    from reliable_depth.data.dataparser import ReliableDepthDataParserConfig

    stock = method_configs["splatfacto"]
    scene = config.pipeline.datamanager.data
    config.pipeline = copy.deepcopy(stock.pipeline)
    config.optimizers = copy.deepcopy(stock.optimizers)
    config.method_name = "splatfacto"
    config.pipeline.datamanager.dataparser = ReliableDepthDataParserConfig(load_3D_points=True)
    config.pipeline.datamanager.data = scene
    if not densify:
        config.pipeline.model.warmup_length = 10**9
    return config


def setup_trainer(ctx: Context, config):
    from nerfstudio.scripts.train import _set_random_seed

    from reliable_depth.models.evaluation import offline_lpips

    _set_random_seed(0)
    trainer = config.setup(local_rank=0, world_size=1)
    with offline_lpips():  # stock splatfacto would download LPIPS's backbone; timing does not need LPIPS
        trainer.setup()
    ctx.sync()
    return trainer


def interleaved_timing(ctx: Context, configs: Dict, iters: int, warmup: int):
    """Every variant in one process, one iteration each in turn (rotating order), each step seeded alike.

    All variants see the same image at each step (nerfstudio's camera order comes from its own seeded generator)
    and the same random background, and the machine's drift falls on all of them alike; differences are taken
    step by step. Returns (summary, trainers).
    """
    import torch

    from reliable_depth.rasterizer import BACKEND_CALLS

    cuda = ctx.device == "cuda"
    trainers = {name: setup_trainer(ctx, config) for name, config in configs.items()}
    names = list(trainers)
    times = {n: [] for n in names}
    gauss = {n: [] for n in names}
    work_mem = {n: 0.0 for n in names}
    calls = {n: collections.Counter() for n in names}
    for step in range(iters):
        k = step % len(names)
        for name in names[k:] + names[:k]:
            trainer = trainers[name]
            random.seed(step)
            torch.manual_seed(step)
            if cuda:
                torch.cuda.synchronize()
                resident = torch.cuda.memory_allocated()
                torch.cuda.reset_peak_memory_stats()
            before = collections.Counter(BACKEND_CALLS)
            t = time.perf_counter()
            run_iteration(trainer, step)
            if cuda:
                torch.cuda.synchronize()
            times[name].append(time.perf_counter() - t)
            if step >= warmup:
                calls[name].update(BACKEND_CALLS - before)
            if cuda:
                work_mem[name] = max(work_mem[name], (torch.cuda.max_memory_allocated() - resident) / 2**20)
            gauss[name].append(int(trainer.pipeline.model.num_points))
    base = names[0]
    summary = {}
    for name in names:
        post = times[name][warmup:]
        params = sum(p.numel() * p.element_size() for p in trainers[name].pipeline.model.parameters())
        summary[name] = {
            "median_ms": 1000 * statistics.median(post),
            "mean_ms": 1000 * statistics.fmean(post),
            "p10_ms": 1000 * float(np.quantile(post, 0.1)),
            "p90_ms": 1000 * float(np.quantile(post, 0.9)),
            "vs_first": paired_stats(post, times[base][warmup:]) if name != base else None,
            "iteration_working_memory_mib": work_mem[name] if cuda else None,
            "model_parameters_mib": params / 2**20,
            "gaussians_mean": float(np.mean(gauss[name][warmup:])),
            "gaussians_end": gauss[name][-1],
            "iters": iters,
            "warmup": warmup,
        }
    # Dispatcher calls over the timed steps, all variants together and per variant.
    summary["_rasterizer_calls_timed_steps"] = dict(sum(calls.values(), collections.Counter()))
    summary["_rasterizer_calls_timed_steps_per_variant"] = {n: dict(c) for n, c in calls.items()}
    return summary, trainers


def profile_iterations(ctx: Context, trainers: Dict, names, start_step: int, iters: int) -> Dict:
    """torch.profiler over `iters` iterations per variant: wall time, GPU kernel time and launches per iteration."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    out = {}
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if ctx.device == "cuda" else [])
    for name in names:
        trainer = trainers[name]
        for step in range(start_step, start_step + 3):  # warm the profiler's own first-call costs away
            run_iteration(trainer, step)
        ctx.sync()
        with profile(activities=activities) as prof:
            t = time.perf_counter()
            for step in range(start_step + 3, start_step + 3 + iters):
                run_iteration(trainer, step)
            ctx.sync()
            wall = time.perf_counter() - t
        kernels = [e for e in prof.key_averages() if e.device_type == DeviceType.CUDA]
        top = sorted(kernels, key=lambda e: -e.self_device_time_total)[:15]
        out[name] = {
            "wall_ms_per_iter_profiled": 1000 * wall / iters,
            "gpu_kernel_ms_per_iter": sum(e.self_device_time_total for e in kernels) / 1000 / iters,
            "kernel_launches_per_iter": sum(e.count for e in kernels) / iters,
            "top_kernels": [
                {
                    "name": e.key[:90],
                    "ms_per_iter": e.self_device_time_total / 1000 / iters,
                    "per_iter": e.count / iters,
                }
                for e in top
            ],
        }
    return out


def run(ctx: Context) -> None:
    import torch

    mask = models(ctx)
    ctx.record["timing_mask"] = {"name": mask["mask_name"], "source": mask["source"]}
    ctx.record["timing"] = {}
    for key, (full, smoke) in PHASES.items():
        iters, warmup = ctx.size(full, smoke)
        densify = key == "densification_on"
        configs = variant_configs(ctx, mask["mask_name"], densify)
        ctx.record["timing"][key], trainers = interleaved_timing(ctx, configs, iters, warmup)
        ctx.save()
        if not densify:
            names = [n for n in (STOCK, MASKED) if n in trainers]
            try:
                ctx.record["profile"] = profile_iterations(ctx, trainers, names, iters, ctx.size(20, 3))
            except Exception as err:  # noqa: BLE001 - the profiler is a diagnostic; the timings above stand
                ctx.record["profile"] = {"error": repr(err)}
            ctx.save()
        del trainers
        if ctx.device == "cuda":
            torch.cuda.empty_cache()
