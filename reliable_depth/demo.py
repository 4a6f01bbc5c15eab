"""`reliable-depth demo` (`make demo`): the whole protocol on the bundled real KITTI frames, then the report.

On a CPU: 310x93 images, short schedules (about 10 minutes on 2 cores). On a GPU: the bundled 621x187 frames,
longer schedules and three random-mask seeds; gsplat's CUDA kernels are used automatically.
"""

from __future__ import annotations

import time
from pathlib import Path

from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
from reliable_depth.data.kitti import KittiFragment
from reliable_depth.pipeline import PriorConfig, TrainConfig
from reliable_depth.sweep import AblationSpec, SceneSpec, SweepConfig

DEMO_ROWS = (
    ("RGB-only", {"mask_kind": None}),
    ("global (tau 1)", {"mask_kind": "low", "tau": 1.0}),
    ("masked (tau 0.18)", {"mask_kind": "low", "tau": 0.18}),
    ("high-error (matched)", {"mask_kind": "high", "tau": 0.18}),
    ("random (matched)", {"mask_kind": "random", "tau": 0.18}),
)


def demo_config(output: Path, gpu: bool) -> SweepConfig:
    return SweepConfig(
        name="demo-sfnd",
        output=str(output),
        scenes=[
            SceneSpec(
                name="sfnd",
                kitti=KittiFragment(
                    root=BUNDLED_ROOT,
                    sequence=BUNDLED_SEQUENCE,
                    subsample=2,
                    test_every=5,
                    downscale=1 if gpu else 2,
                    max_points=60_000 if gpu else 6000,
                ),
            )
        ],
        methods=["splatfacto-masked"],
        taus=[0.18, 1.0],
        # The paper's lambda = 0.1 is in its scenes' units (175-frame fragments auto-scaled into the unit box); this
        # 30-frame scene is ~17x smaller, so the same squared depth error weighs ~300x more. 0.01 keeps the term
        # from swamping the RGB loss (docs/benchmarks.md shows 0.003 to 0.1).
        lambdas=[0.01],
        seeds=[0],
        prior=PriorConfig(backend="pydnet"),
        train=TrainConfig(iters=3000 if gpu else 300, device="cuda" if gpu else "cpu"),
        ablation=AblationSpec(tau=0.18, lam=0.01, kinds=["high", "random"], mask_seeds=[0, 1, 2] if gpu else [0]),
        executor="sequential",
    )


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
    # The protocol validated each job's mask on the test views; the demo shows the tau 0.18 one.
    low = next(j for j in jobs if j.mask_kind == "low" and j.tau == 0.18)
    validation = read_json(Path(low.run) / "validation" / "validation.json")
    write_json(report / "validation.json", validation)
    mask_validation_tables(validation, report)
    experiment_report(output / "runs", report)
    rows = []
    for label, match in DEMO_ROWS:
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
