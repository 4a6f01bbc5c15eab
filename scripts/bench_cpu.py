"""CPU benchmark of the torch rasterizer on this machine (numbers in docs/benchmarks.md).

    python scripts/bench_cpu.py --out docs/results

1. One forward+backward of RGB+ED at 310x94 with 2000 random Gaussians (the size where a dense every-pixel x
   every-Gaussian version took 13.4 s here), median of 5.
2. splatfacto-masked training at the demo's size (bundled frames at 310x93, 6000 LiDAR seeds, lambda 0.1): median
   time per iteration after warm-up and the process's peak resident memory, each in a fresh process.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def raster_once() -> dict:
    import torch

    from reliable_depth.rasterizer import rasterization_torch

    g = torch.Generator().manual_seed(0)
    n, w, h = 2000, 310, 94
    means = torch.randn(n, 3, generator=g) * torch.tensor([2.0, 1.0, 1.0]) + torch.tensor([0, 0, 6.0])
    args = [
        means,
        torch.randn(n, 4, generator=g),
        torch.rand(n, 3, generator=g) * 0.15 + 0.02,
        torch.rand(n, generator=g) * 0.9 + 0.05,
        torch.randn(n, 16, 3, generator=g) * 0.3,
    ]
    Ks = torch.tensor([[[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]]])
    times = []
    for _ in range(6):
        params = [a.clone().requires_grad_() for a in args]
        t = time.perf_counter()
        c, a, _ = rasterization_torch(
            *params, torch.eye(4)[None], Ks, w, h, sh_degree=3, render_mode="RGB+ED", absgrad=True
        )
        (c.sum() + a.sum()).backward()
        times.append(time.perf_counter() - t)
    return {"fwd_bwd_seconds_median": statistics.median(times[1:]), "gaussians": n, "size": f"{w}x{h}"}


def train_once(iters: int) -> dict:
    import torch
    from bench_common import run_iteration

    from reliable_depth.alignment import align_scene
    from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
    from reliable_depth.data.kitti import SplitSpec, prepare_kitti
    from reliable_depth.method_configs import splatfacto_masked_config
    from reliable_depth.prior import PyDNetBackend, run_prior

    work = Path(tempfile.mkdtemp())
    scene = work / "scene"
    prepare_kitti(
        BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, SplitSpec(subsample=2, test_every=5), downscale=2, max_points=6000
    )
    run_prior(scene, PyDNetBackend())
    align_scene(scene)
    cfg = splatfacto_masked_config(30000)
    cfg.machine.device_type = "cpu"
    cfg.vis = "tensorboard"
    cfg.output_dir = work / "out"
    cfg.pipeline.datamanager.data = scene
    cfg.pipeline.model.num_downscales = 0  # time full demo resolution
    cfg.steps_per_save = cfg.steps_per_eval_image = cfg.steps_per_eval_all_images = 10**9
    trainer = cfg.setup(local_rank=0, world_size=1)
    trainer.setup()
    torch.manual_seed(0)
    times = []
    for step in range(iters):
        t = time.perf_counter()
        run_iteration(trainer, step)
        times.append(time.perf_counter() - t)
    return {
        "median_ms": 1000 * statistics.median(times[10:]),
        "iters": iters,
        "size": "310x93",
        "gaussians": int(trainer.pipeline.model.num_points),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    parser.add_argument("--iters", type=int, default=60)
    parser.add_argument("--child", choices=["raster", "train"], default=None)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(raster_once() if args.child == "raster" else train_once(args.iters)))
        return
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1")
    results = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"}
    for child in ("raster", "train"):
        out = (
            subprocess.run(
                [sys.executable, __file__, "--child", child, "--iters", str(args.iters)],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            .stdout.strip()
            .splitlines()[-1]
        )
        results[child] = json.loads(out)
        print(child, results[child])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "cpu_bench.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
