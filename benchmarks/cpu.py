"""CPU benchmark of the torch rasterizer on this machine (numbers in docs/benchmarks.md).

    python -m benchmarks cpu [raster] [train] [grid] --out docs/results     # default: all three

1. raster: one forward+backward of RGB+ED at 310x94 with 2000 random Gaussians (the size where a dense every-pixel x
   every-Gaussian version took 13.4 s here), median of 5, in a fresh process.
2. train: splatfacto-masked training at the demo's size (bundled frames at 310x93, 6000 LiDAR seeds, lambda 0.1):
   median time per iteration after warm-up and the process's peak resident memory, each in a fresh process.
3. grid: seconds per training iteration (rasterization RGB+D with absgrad, SH degree 3, L1 colour loss against the
   frame + squared expected-depth error against its LiDAR, backward, Adam step on the five Gaussian parameters) and
   peak memory, for Gaussians x resolution, the rasterizer of commit c637ee7 (autograd compositing; loaded from
   `git show` into a temp module) against the current one, each cell in a fresh process (old and new alternating,
   so both see the same machine load). The scene is real: the bundled KITTI frames' LiDAR points (prepare-kitti,
   99,721 points; for more Gaussians the points are repeated with 5 cm jitter), initialised as Splatfacto does (scale
   = mean distance to the 3 nearest points, random rotation, opacity 0.1, SH from the point colours), seen from frame
   0's camera. Raw JSON to OUT/cpu_bench_raster.json and a Markdown table on stdout.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import tempfile
import time
import traceback
from pathlib import Path

from benchmarks.common import in_fresh_process
from benchmarks.registry import Phase

OLD_COMMIT = "c637ee7"
GRID_GAUSSIANS = (6_000, 20_000, 67_000, 200_000)
GRID_SIZES = ((155, 46), (310, 93), (621, 187))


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

    from benchmarks.common import run_iteration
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


def grid_scene(work: Path) -> Path:
    """The bundled KITTI frames as a scene at full bundled size (621x187), with all their LiDAR points."""
    from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
    from reliable_depth.data.kitti import SplitSpec, prepare_kitti

    scene = work / "grid_scene"
    prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, SplitSpec(subsample=1, test_every=5), max_points=300_000)
    return scene


def grid_gaussians(scene: Path, n: int, seed: int = 0) -> dict:
    """Splatfacto's initialisation of n LiDAR seeds (repeated with 5 cm jitter beyond the points available)."""
    import numpy as np
    import torch
    from scipy.spatial import cKDTree

    data = (scene / "points3D.ply").read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count = int(next(x for x in data[:end].decode().splitlines() if x.startswith("element vertex")).split()[-1])
    rec = np.frombuffer(data[end:], dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)], count=count)
    xyz, rgb = torch.from_numpy(rec["xyz"].copy()), torch.from_numpy(rec["rgb"].copy()).float() / 255
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(count, generator=g)[: min(n, count)]
    extra = n - len(idx)
    idx = torch.cat([idx, torch.randint(count, (extra,), generator=g)])
    xyz, rgb = xyz[idx].clone(), rgb[idx]
    if extra > 0:
        xyz[-extra:] += torch.randn(extra, 3, generator=g) * 0.05
    dist, _ = cKDTree(xyz.numpy()).query(xyz.numpy(), k=4)
    scales = torch.log(torch.from_numpy(dist[:, 1:].mean(1)).float().clamp(min=1e-4))[:, None].repeat(1, 3)
    sh = torch.zeros(n, 16, 3)
    sh[:, 0] = (rgb - 0.5) / 0.28209479177387814  # nerfstudio's RGB2SH
    return {
        "means": xyz,
        "quats": torch.randn(n, 4, generator=g),
        "scales": scales,
        "opacities": torch.logit(torch.full((n, 1), 0.1)),
        "sh": sh,
    }


def grid_view(scene: Path, width: int, height: int):
    """Frame 0's camera (OpenCV viewmat, intrinsics scaled to width x height), image and LiDAR depth at that size."""
    import numpy as np
    import torch
    import torch.nn.functional as F

    from reliable_depth.io import read_image

    tf = json.loads((scene / "transforms.json").read_text())
    frame = tf["frames"][0]
    c2w = torch.tensor(frame["transform_matrix"], dtype=torch.float32) @ torch.diag(torch.tensor([1.0, -1, -1, 1]))
    sx, sy = width / tf["w"], height / tf["h"]
    K = torch.tensor([[tf["fl_x"] * sx, 0, tf["cx"] * sx], [0, tf["fl_y"] * sy, tf["cy"] * sy], [0, 0, 1.0]])
    image = torch.from_numpy(read_image(scene / frame["file_path"])[..., :3].astype(np.float32) / 255)
    image = F.interpolate(image.permute(2, 0, 1)[None], size=(height, width), mode="area")[0].permute(1, 2, 0)
    stem = Path(frame["file_path"]).stem
    depth = torch.from_numpy(np.load(scene / "lidar_depth" / f"{stem}.npy").astype(np.float32))
    depth = F.interpolate(depth[None, None], size=(height, width), mode="nearest")[0, 0]
    return torch.linalg.inv(c2w)[None], K[None], image[None], depth[None]


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def grid_cell(impl: str, old_module: Path, scene: Path, n: int, width: int, height: int, repeats: int, budget: float):
    """Seconds per training iteration of one rasterizer at one cell (after one warm-up iteration)."""
    import torch

    if impl == "old":
        spec = importlib.util.spec_from_file_location("rasterizer_" + OLD_COMMIT, old_module)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    else:
        import reliable_depth.rasterizer as module

        kernel = module.composite_kernel()
    params = {k: v.requires_grad_() for k, v in grid_gaussians(scene, n).items()}
    viewmats, Ks, image, depth = grid_view(scene, width, height)
    opt = torch.optim.Adam(
        [{"params": [params[k]], "lr": lr} for k, lr in zip(params, (1.6e-4, 1e-3, 5e-3, 5e-2, 2.5e-3))], eps=1e-15
    )
    valid = depth > 0
    stats = {}

    def iteration():
        colors, alphas, meta = module.rasterization_torch(
            params["means"],
            params["quats"],
            torch.exp(params["scales"]),
            torch.sigmoid(params["opacities"]).squeeze(-1),
            params["sh"],
            viewmats,
            Ks,
            width,
            height,
            sh_degree=3,
            render_mode="RGB+D",
            absgrad=True,
        )
        expected_depth = colors[..., 3] / alphas[..., 0].clamp(min=1e-6)
        loss = (colors[..., :3] - image).abs().mean() + 0.1 * ((expected_depth - depth)[valid] ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        stats["visible"] = int((meta["radii"] > 0).sum())
        stats["mean_absgrad"] = float(meta["means2d"].absgrad.norm(dim=-1).mean())

    rss_before = _rss_mib()
    t = time.perf_counter()
    iteration()
    warmup = time.perf_counter() - t
    times, cpu_times = [], []
    start = time.perf_counter()
    while len(times) < repeats and (not times or time.perf_counter() - start + times[-1] < budget):
        t, c = time.perf_counter(), time.process_time()
        iteration()
        times.append(time.perf_counter() - t)
        cpu_times.append(time.process_time() - c)
    return {
        "impl": impl,
        "kernel": "autograd" if impl == "old" else kernel,
        "gaussians": n,
        "size": f"{width}x{height}",
        "visible": stats["visible"],
        "warmup_seconds": warmup,
        "seconds_per_iter": statistics.median(times),
        "seconds_all": times,
        "cpu_seconds_per_iter": statistics.median(cpu_times),  # all threads: less sensitive to other load
        "load_average_after": os.getloadavg(),
        "rss_before_mib": rss_before,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def run_grid(out: Path, repeats: int, budget: float, gaussians, sizes, update: bool = False) -> dict:
    """Every cell, old then new, each in a fresh process; writes OUT/cpu_bench_raster.json after every cell.

    `update` re-measures the given cells in an existing file (e.g. ones another process's load disturbed): their
    new measurements replace them and the replaced ones are kept under "superseded".
    """
    repo = Path(__file__).resolve().parent.parent
    work = Path(tempfile.mkdtemp())
    old_module = work / f"rasterizer_{OLD_COMMIT}.py"
    try:
        source = subprocess.run(
            ["git", "show", f"{OLD_COMMIT}:reliable_depth/rasterizer.py"], cwd=repo, capture_output=True, text=True
        )
    except FileNotFoundError as err:
        raise SystemExit(f"benchmarks cpu grid: git not found ({err}); the old rasterizer comes from git show") from err
    if source.returncode != 0:
        raise SystemExit(
            f"benchmarks cpu grid: git show {OLD_COMMIT}:reliable_depth/rasterizer.py failed: {source.stderr}"
        )
    old_module.write_text(source.stdout)
    scene = grid_scene(work)
    result = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "load_average_at_start": os.getloadavg(),
        "scene": "bundled KITTI LiDAR points (99,721; repeated with 5 cm jitter above that), Splatfacto init, frame 0",
        "iteration": "rasterization RGB+D, SH 3, absgrad; L1 RGB + 0.1 * depth MSE vs LiDAR; backward; Adam step",
        "old": f"{OLD_COMMIT}:reliable_depth/rasterizer.py (autograd compositing)",
        "repeats": repeats,
        "budget_seconds_per_cell": budget,
        "cells": [],
    }
    out.mkdir(parents=True, exist_ok=True)
    if update and (out / "cpu_bench_raster.json").exists():
        previous = json.loads((out / "cpu_bench_raster.json").read_text())
        redo = {(n, f"{w}x{h}") for n in gaussians for w, h in sizes}
        result["cells"] = [c for c in previous["cells"] if (c["gaussians"], c["size"]) not in redo]
        result["superseded"] = previous.get("superseded", []) + [
            c for c in previous["cells"] if (c["gaussians"], c["size"]) in redo
        ]
        result["load_average_at_start"] = previous["load_average_at_start"]
    try:
        for n in gaussians:
            for width, height in sizes:
                for impl in ("old", "new"):
                    try:
                        cell = in_fresh_process(grid_cell, impl, old_module, scene, n, width, height, repeats, budget)
                    except Exception:  # noqa: BLE001 - the cell's error is its measurement; the grid goes on
                        cell = {"impl": impl, "gaussians": n, "size": f"{width}x{height}"}
                        cell["error"] = traceback.format_exc()[-2000:]
                    cell["remeasured"] = update
                    result["cells"].append(cell)
                    print(json.dumps(cell), flush=True)
                    (out / "cpu_bench_raster.json").write_text(json.dumps(result, indent=2))
    finally:
        shutil.rmtree(work, ignore_errors=True)  # the scene copy and the old module
    result["load_average_at_end"] = os.getloadavg()
    (out / "cpu_bench_raster.json").write_text(json.dumps(result, indent=2))
    return result


def grid_table(result: dict) -> str:
    """Markdown table old vs new per cell."""
    cells = {(c["gaussians"], c["size"], c["impl"]): c for c in result["cells"]}
    rows = [
        "| Gaussians | size | old s/iter (n) | new s/iter (n) | speed-up | old / new CPU s/iter "
        "| old / new peak RSS MiB | load avg (old, new) |",
        "|---:|---|---:|---:|---:|---:|---:|---|",
    ]
    for n, size in sorted(
        {(c["gaussians"], c["size"]) for c in result["cells"]}, key=lambda k: (k[0], len(k[1]), k[1])
    ):
        old, new = cells.get((n, size, "old"), {}), cells.get((n, size, "new"), {})
        if "seconds_per_iter" not in old or "seconds_per_iter" not in new:
            rows.append(f"| {n:,} | {size} | {old.get('seconds_per_iter', 'error')} | "
                        f"{new.get('seconds_per_iter', 'error')} | | | | |")  # fmt: skip
            continue
        o, w = old["seconds_per_iter"], new["seconds_per_iter"]
        rows.append(
            f"| {n:,} | {size} | {o:.3f} ({len(old['seconds_all'])}) | {w:.3f} ({len(new['seconds_all'])}) | "
            f"{o / w:.1f}x | {old['cpu_seconds_per_iter']:.2f} / {new['cpu_seconds_per_iter']:.2f} | "
            f"{old['peak_rss_mib']:.0f} / {new['peak_rss_mib']:.0f} | "
            f"{old['load_average_after'][0]:.1f}, {new['load_average_after'][0]:.1f} |"
        )
    return "\n".join(rows)


def raster_phase(args: argparse.Namespace) -> dict:
    return raster_once()


def train_phase(args: argparse.Namespace) -> dict:
    return train_once(args.iters)


def grid_phase(args: argparse.Namespace) -> dict:
    gaussians = [int(x) for x in args.gaussians.split(",")]
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    grid = run_grid(args.out, args.repeats, args.budget, gaussians, sizes, update=args.update)
    print(grid_table(grid))
    return grid


PHASES = {
    "raster": Phase(raster_phase, "one forward+backward of RGB+ED at 310x94, 2000 random Gaussians"),
    "train": Phase(train_phase, "splatfacto-masked training at the demo's size: ms per iteration, peak memory"),
    "grid": Phase(grid_phase, f"s per iteration, {OLD_COMMIT}'s rasterizer vs today's; each cell in a fresh process",
                  isolated=False),
}  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    parser.add_argument("--iters", type=int, default=60, help="train: iterations")
    parser.add_argument("--repeats", type=int, default=3, help="grid: timed iterations per cell (after a warm-up)")
    parser.add_argument("--budget", type=float, default=40.0, help="grid: no further repeat once a cell's timed "
                        "iterations would exceed this many seconds (at least one always runs)")  # fmt: skip
    parser.add_argument("--gaussians", default=",".join(map(str, GRID_GAUSSIANS)), help="grid: comma-separated")
    parser.add_argument("--sizes", default=",".join(f"{w}x{h}" for w, h in GRID_SIZES), help="grid: WxH,...")
    parser.add_argument("--update", action="store_true", help="grid: re-measure these cells in the existing JSON")


def start(args: argparse.Namespace) -> None:
    os.environ["TORCHDYNAMO_DISABLE"] = "1"  # for the fresh processes: no compile warm-up inside the timings


def finish(args: argparse.Namespace, results: dict) -> int:
    """OUT/cpu_bench.json: the raster and train records of this run."""
    measured = {k: v for k, v in results.items() if k in ("raster", "train")}
    for name, rec in measured.items():
        print(name, rec)
    if measured:
        args.out.mkdir(parents=True, exist_ok=True)
        machine = f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"
        (args.out / "cpu_bench.json").write_text(json.dumps({"machine": machine, **measured}, indent=2))
    return 0
