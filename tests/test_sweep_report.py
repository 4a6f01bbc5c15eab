"""Sweep configs are checked before anything runs; the report reproduces hand-checked tables; submitit runs jobs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from reliable_depth.io import DataError, write_json
from reliable_depth.report import experiment_report
from reliable_depth.sweep import load_sweep_config, plan, run_sweep

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
GOOD = """
name: t
output: {out}
scenes:
  - name: sfnd
    data: {scene}
methods: [splatfacto-masked]
taus: [0.5, 1.0]
lambdas: [0.05]
seeds: [0]
iters: 12
executor: {executor}
device: cpu
overrides:
  splatfacto-masked: {{pipeline.model.num_downscales: 0}}
"""


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_parse(path):
    cfg = load_sweep_config(path)
    baselines, masked = plan(cfg)
    assert baselines and masked


@pytest.mark.parametrize(
    "edit,message",
    [
        (("iters: 12", "iterations: 12"), "unknown key 'iterations'"),
        (("    data:", "    dta:"), r"scenes\[0\]: unknown key 'dta'"),
        (("taus: [0.5, 1.0]", "taus: [0.5, 1.5]"), r"taus\[1\]: 1.5 is not a threshold in \(0, 1\]"),
        (("lambdas: [0.05]", "lambdas: [-0.1]"), r"lambdas\[0\]: -0.1 is not a positive depth weight"),
        (("methods: [splatfacto-masked]", "methods: [nerfacto]"), r"methods\[0\]: unknown method 'nerfacto'"),
        (("iters: 12", "iters: 0"), "iters: 0 is not a positive integer"),
        (("num_downscales: 0", "num_downscalez: 0"), "override 'pipeline.model.num_downscalez'"),
    ],
)
def test_bad_configs_stop_before_any_training(tmp_path, scene, edit, message):
    text = GOOD.format(out=tmp_path / "out", scene=scene, executor="sequential").replace(*edit)
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=message):
        run_sweep(path, log=lambda *_: None)
    assert not (tmp_path / "out").exists()


def result(tmp, scene, tau, lam, kind, psnr, ssim, lpips, absrel, rmse, seed=0, mask_seed=None):
    folder = tmp / f"{scene}-{kind}-{tau}-{lam}-{seed}-{mask_seed}"
    write_json(
        folder / "result.json",
        {
            "scene": scene,
            "scene_path": str(tmp),
            "method": "splatfacto-masked",
            "seed": seed,
            "tau": tau,
            "lambda": lam,
            "mask_kind": kind,
            "mask_seed": mask_seed,
            "iters": 10,
            "mask_fraction": None,
            "mask_name": None,
            "run": str(folder),
            "metrics": {"psnr": psnr, "ssim": ssim, "lpips": lpips, "depth_abs_rel": absrel, "depth_rmse": rmse},
        },
    )


def test_report_reproduces_hand_checked_tables(tmp_path):
    runs = tmp_path / "runs"
    result(runs, "02", None, 0.0, None, 14.903, 0.433, None, 0.2, 0.542)
    result(runs, "02", 0.18, 0.10, "low", 15.932, 0.477, None, 0.1, 0.100)
    result(runs, "02", 0.18, 0.15, "low", 15.588, 0.459, None, 0.1, 0.096)
    result(runs, "02", 0.14, 0.10, "low", 15.463, 0.454, None, 0.1, 0.105)
    result(runs, "02", 1.0, 0.10, "low", 15.494, 0.448, None, 0.1, 0.101)
    result(runs, "02", 0.18, 0.10, "high", 14.932, 0.437, None, 0.1, 0.111)
    for seed, psnr in ((0, 15.0), (1, 15.5), (2, 14.5)):
        result(runs, "02", 0.18, 0.10, "random", psnr, 0.442, None, 0.1, 0.109, mask_seed=seed)
    tables = experiment_report(runs, tmp_path / "report", ablation_tau=0.18, ablation_lambda=0.10)
    assert tables["compact_02_splatfacto-masked"] == (
        "| tau | lambda | PSNR | SSIM | LPIPS | AbsRel | RMSE (m) |\n"
        "|---|---|---|---|---|---|---|\n"
        "| RGB-only | 0.00 | 14.903 | 0.433 | n/a | 0.200 | 0.542 |\n"
        "| 0.14 | 0.10 | 15.463 | 0.454 | n/a | **0.100** | 0.105 |\n"
        "| 0.18 | 0.10 | **15.932** | **0.477** | n/a | **0.100** | **0.100** |\n"
        "| 1.00 (global) | 0.10 | 15.494 | 0.448 | n/a | **0.100** | 0.101 |\n"
    )
    assert tables["ablation_02_splatfacto-masked"] == (
        "| Mask | PSNR | SSIM | LPIPS | AbsRel | RMSE (m) |\n"
        "|---|---|---|---|---|---|\n"
        "| High-error | 14.932 | 0.437 | n/a | **0.100** | 0.111 |\n"
        "| Random | 15.000 ± 0.408 | 0.442 ± 0.000 | n/a | **0.100 ± 0.000** | 0.109 ± 0.000 |\n"
        "| Low-error (ours) | **15.932** | **0.477** | n/a | **0.100** | **0.100** |\n"
    )
    csv = (tmp_path / "report" / "compact_02_splatfacto-masked.csv").read_text().splitlines()
    assert csv[0].startswith("tau,lambda,psnr") and csv[2].startswith("0.14,0.1,15.463")
    assert (tmp_path / "report" / "psnr_vs_lambda_02_splatfacto-masked.png").stat().st_size > 1000
    assert (tmp_path / "report" / "psnr_heatmap_02_splatfacto-masked.png").stat().st_size > 1000


def test_sweep_with_submitit_local_executor_reuses_the_baseline(tmp_path, scene):
    path = tmp_path / "sweep.yaml"
    path.write_text(GOOD.format(out=tmp_path / "out", scene=scene, executor="submitit-local"))
    jobs = run_sweep(path, log=lambda *_: None)
    assert [j.kind for j in jobs] == ["baseline", "masked", "masked"]
    results = sorted((tmp_path / "out" / "runs").rglob("result.json"))
    assert len(results) == 3
    rgb_configs = {
        json.loads((Path(r).parent / "manifest.json").read_text())["stages"]["train_rgb"]["outputs"]["config"]
        for r in results
        if (Path(r).parent / "manifest.json").exists()
        and "train_rgb" in json.loads((Path(r).parent / "manifest.json").read_text())["stages"]
    }
    assert len(rgb_configs) == 1  # one RGB-only model, reused by every tau
    table = (tmp_path / "out" / "results.md").read_text()
    assert table.count("\n") == 2 + 3 and "RGB-only" in table
    again = run_sweep(path, log=lambda *_: None)  # a rerun skips finished runs
    assert len(again) == 3 and len(sorted((tmp_path / "out" / "runs").rglob("result.json"))) == 3
