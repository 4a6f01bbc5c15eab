"""`reliable-depth demo` (`make demo`): the whole protocol on the bundled real KITTI frames, then the report.

It runs the recommended recipe of the depth-supervision study (configs/recommended.yaml, docs/study.md) on the bundled
621x187 frames: on a CPU with its 1000 iterations (the CPU study's size); on a GPU with 3000 iterations and three
random-mask seeds (gsplat's CUDA kernels).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from reliable_depth.sweep import SweepConfig

RECOMMENDED = Path(__file__).resolve().parent.parent / "configs" / "recommended.yaml"
"""The recommended recipe (docs/study.md): a sweep config of the bundled scene that the demo runs."""


def demo_config(output: Path, gpu: bool) -> SweepConfig:
    """configs/recommended.yaml with the demo's output folder; on a GPU the bundled frames at 621x187, 60k LiDAR
    seeds, 3000 iterations and three random-mask seeds (gsplat's CUDA kernels)."""
    from reliable_depth.io import DataError
    from reliable_depth.sweep import load_sweep_config

    if not RECOMMENDED.exists():
        raise DataError(f"{RECOMMENDED}: the recommended recipe is not there (run the demo from a repository checkout)")
    from reliable_depth.data.bundled import BUNDLED_ROOT

    cfg = load_sweep_config(RECOMMENDED)
    scene = cfg.scenes[0]  # the recipe names the bundled frames from the repository root; any cwd works here
    scene = dataclasses.replace(scene, kitti=dataclasses.replace(scene.kitti, root=BUNDLED_ROOT))
    cfg = dataclasses.replace(
        cfg,
        name="demo-sfnd",
        output=str(output),
        executor="sequential",
        scenes=[scene],
        train=dataclasses.replace(cfg.train, device="cpu"),
    )
    if gpu:
        kitti = dataclasses.replace(scene.kitti, downscale=1, max_points=60_000)
        cfg = dataclasses.replace(
            cfg,
            scenes=[dataclasses.replace(scene, kitti=kitti)],
            train=dataclasses.replace(cfg.train, iters=3000, device="cuda", random_points=50_000),
            ablation=dataclasses.replace(cfg.ablation, mask_seeds=[0, 1, 2]) if cfg.ablation else None,
        )
    return cfg


def demo_rows(cfg: SweepConfig):
    """(label, fields to match) of the demo's table: RGB-only, the recipe's global and masked runs, the ablation."""
    v = cfg.variants[0].name
    rows = [("RGB-only", {"mask_kind": None})]
    for tau in cfg.taus:
        if tau == "auto":
            rows.append((f"{v}, masked (tau auto)", {"mask_kind": "low", "tau_setting": "auto"}))
        elif float(tau) == 1.0:
            rows.append((f"{v}, global (tau 1)", {"mask_kind": "low", "tau": 1.0, "tau_setting": None}))
        else:
            rows.append((f"{v}, masked (tau {tau:g})", {"mask_kind": "low", "tau": float(tau), "tau_setting": None}))
    if cfg.ablation is not None:
        a = cfg.ablation
        rows.append((f"{v}, masked (tau {a.tau:g})", {"mask_kind": "low", "tau": a.tau, "tau_setting": None}))
        for kind in a.kinds:
            label = f"{v}, high-error (matched)" if kind == "high" else f"{v}, {kind} (matched)"
            rows.append((label, {"mask_kind": kind, "tau": a.tau}))
    unique = []
    for row in rows:  # the ablation's masked run may already be a row of the grid
        if row[0] not in [r[0] for r in unique]:
            unique.append(row)
    return unique


def run_demo(output: Path, device: str = "auto") -> str:
    import torch

    from reliable_depth.alignment import anchor_density
    from reliable_depth.io import read_json, write_json
    from reliable_depth.report import (
        aggregate,
        anchor_density_report,
        collect_results,
        experiment_report,
        mask_validation_tables,
        metric_table,
        prior_report,
    )
    from reliable_depth.sweep import run_sweep_config

    gpu = torch.cuda.is_available() if device == "auto" else device == "cuda"
    t0 = time.perf_counter()
    output = Path(output)
    cfg = demo_config(output, gpu)
    jobs = run_sweep_config(cfg)
    scene = Path(jobs[0].scene_path)
    report = output / "report"
    prior_report(scene, report)
    anchor_density_report(anchor_density(scene), report)
    results = collect_results(output / "runs")
    # The protocol validated each job's mask on the test views; the demo shows the recipe's masked one.
    low = next(
        (j for j in jobs if j.mask_kind == "low" and j.tau != 1.0), next(j for j in jobs if j.kind != "baseline")
    )
    validation = read_json(Path(low.run) / "validation" / "validation.json")
    write_json(report / "validation.json", validation)
    mask_validation_tables(validation, report)
    experiment_report(output / "runs", report)
    rows = []
    for label, match in demo_rows(cfg):
        agg = aggregate(results, **match)
        if agg:
            rows.append({"run": label, **agg})
    table = metric_table(rows, ["run"], ["run"], report / "demo")
    minutes = (time.perf_counter() - t0) / 60
    header = (
        f"reliable-depth demo on the bundled KITTI frames ({'GPU, gsplat CUDA' if gpu else 'CPU, torch rasterizer'}"
        f", {cfg.train.iters} iterations per model, {minutes:.1f} min); test views, depth metrics in metres vs LiDAR\n"
    )
    return header + table
