"""Phase parity_random: gsplat CUDA vs the torch rasterizer on random scenes (outputs, per-pixel account of every
colour above 1e-3, gradients). Keys: parity_random."""

from __future__ import annotations

from benchmarks.gpu_phases.rasterizers import pair
from benchmarks.gpu_phases.shared import Context
from benchmarks.parity import random_parity

SIZES = ((320, 180, 2000, 0), (1242, 375, 20000, 1))
"""(width, height, Gaussians, seed) of the random scenes."""
SMOKE_SIZES = ((64, 48, 300, 0),)


def run(ctx: Context) -> None:
    fn_a, fn_b = pair(ctx.device)
    ctx.record["parity_random"] = {}
    for w, h, n, seed in ctx.size(SIZES, SMOKE_SIZES):
        ctx.record["parity_random"][f"{w}x{h}_n{n}"] = random_parity(w, h, n, seed, ctx.device, fn_a, fn_b)
        ctx.save()
