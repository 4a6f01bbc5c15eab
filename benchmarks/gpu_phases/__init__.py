"""The GPU benchmark's phases: one module each, each writing OUT/<phase>.json (see benchmarks/gpu.py).

A phase module has `run(ctx: Context) -> None`: it puts its measurements into `ctx.record` under the top-level keys
that the merged OUT/gpu_bench.json has always had (so runs stay comparable with docs/results/gpu_bench_run*.json)
and calls `ctx.save()` whenever a number worth keeping exists. What phases share (the unpacked scene, its aligned
prior, trainings one phase needs from another) lives in `benchmarks.gpu_phases.shared`.
"""

from __future__ import annotations

PHASES = ("parity_random", "align", "pipeline", "parity_checkpoint", "depth_term", "timing")
"""Every phase, in the order of a full run (`bash benchmarks/device.sh gpu` without phases)."""

DESCRIPTIONS = {
    "parity_random": "gsplat CUDA vs the torch rasterizer on random scenes: outputs, per-pixel account, gradients",
    "align": "unpack the scene and time the alignment of the PyDNet-KITTI prior",
    "pipeline": "the three-stage pipeline end to end, stage times, mask timing, a global-supervision training",
    "parity_checkpoint": "gsplat vs torch on a trained RGB-only model's Gaussians, every test view; gradients",
    "depth_term": "the depth term alone (extra channel, loss) on a trained masked model, forward + backward",
    "timing": "per-iteration cost of stock / masked variants interleaved step by step, and a kernel profile",
}
