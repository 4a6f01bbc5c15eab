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
train: {{iters: 12, device: cpu, random_points: 2000, splatfacto: {{num_downscales: 0}}}}  # init random (default)
executor: {executor}
jobs_per_gpu: {jobs}
"""


SWEEP_CONFIGS = [p for p in sorted(CONFIGS.glob("*.yaml")) if p.name not in ("study_depth.yaml", "recommended.yaml")]


@pytest.mark.parametrize("path", SWEEP_CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_parse(path):
    cfg = load_sweep_config(path)
    baselines, masked = plan(cfg)
    assert baselines and masked


@pytest.mark.parametrize(
    "edit,message",
    [
        (("train: {iters: 12", "train: {iterations: 12"), r"train: unknown key 'iterations'"),
        (("    data:", "    dta:"), r"scenes\[0\]: unknown key 'dta'"),
        (("taus: [0.5, 1.0]", "taus: [0.5, 1.5]"), r"taus\[1\]: 1.5 is not a threshold in \(0, 1\]"),
        (("lambdas: [0.05]", "lambdas: [-0.1]"), r"lambdas\[0\]: -0.1 is not a positive depth weight"),
        (
            ("methods: [splatfacto-masked]", "methods: [nerfacto]"),
            r"methods\[0\]: 'nerfacto' is not one of splatfacto-masked",
        ),
        (("iters: 12", "iters: 0"), "train.iters: must be a positive integer, got 0"),
        (("iters: 12", "iters: true"), r"train.iters: True is not an integer"),
        (("jobs_per_gpu: 1", "jobs_per_gpu: 0"), "jobs_per_gpu: 0 is not a positive integer or auto"),
        (("jobs_per_gpu: 1", "jobs_per_gpu: many"), "jobs_per_gpu: 'many' fits none"),
        (("executor: sequential", "executor: tpu"), "executor: 'tpu' is not one of"),
        (
            ("device: cpu", "device: tpu"),
            r"train.device: 'tpu' is not cpu or cuda",
        ),
        (("seeds: [0]", "seeds: [0]\nprior: {backend: foo}"), r"prior.backend: 'foo' is not one of pydnet"),
        (("seeds: [0]", "seeds: [0]\nalign: {max_depth: -5}"), r"align.max_depth: must be a finite number > 0"),
        (("seeds: [0]", "seeds: [0]\nablation: {mask_seeds: [-3]}"), r"ablation.mask_seeds\[0\]: -3 is not a non"),
        (
            ("seeds: [0]", "seeds: [0]\nvariants: [{name: x, model: {depth_loss_typo: l1}}]"),
            r"variants\[0\].model: unknown key 'depth_loss_typo' \(known: depth_loss, ",
        ),
        (
            ("seeds: [0]", "seeds: [0]\nvariants: [{name: x, model: {depth_trim: lots}}]"),
            r"variants\[0\].model.depth_trim: 'lots' is not a finite number",
        ),
        (
            ("seeds: [0]", "seeds: [0]\nvariants: [{name: x, model: {depth_trim: 2}}]"),
            r"variants\[0\].model: --pipeline.model.depth-trim 2.0: must be in \[0, 1\)",
        ),
        (("num_downscales: 0", "num_downscalez: 0"), r"train.splatfacto: unknown key 'num_downscalez'"),
        (("num_downscales: 0", "num_downscales: -1"), r"train.splatfacto.num_downscales: must be a non-negative"),
        (
            (
                "executor: sequential",
                "executor: sequential\noverrides: {splatfacto-masked: {pipeline.model.refine_every: 4}}",
            ),
            r"overrides: dotted settings are typed fields now; write train: \{splatfacto: \{refine_every: 4\}\}",
        ),
        (
            ("methods: [splatfacto-masked]", "methods: [mipnerf360-masked]\ninits: [lidar]"),
            r"inits: lidar applies to splatfacto-masked only \(mipnerf360-masked has no seed points\)",
        ),
    ],
)
def test_bad_configs_stop_before_any_training(tmp_path, scene, edit, message):
    text = GOOD.format(out=tmp_path / "out", scene=scene, executor="sequential", jobs=1).replace(*edit)
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=message):
        run_sweep(path, log=lambda *_: None)
    assert not (tmp_path / "out").exists()


def test_mipnerf360_runs_from_random_init_only(tmp_path, scene):
    """init random is the default (the paper's setting); in a grid of both methods lidar applies to splatfacto-masked
    only: mipnerf360-masked, which has no seed points, gets its random baselines alone."""
    text = GOOD.format(out=tmp_path / "out", scene=scene, executor="sequential", jobs=1)
    path = tmp_path / "default.yaml"
    path.write_text(text)
    assert load_sweep_config(path).inits == ["random"]
    path.write_text(
        text.replace(
            "methods: [splatfacto-masked]", "methods: [splatfacto-masked, mipnerf360-masked]\ninits: [lidar, random]"
        )
    )
    baselines, supervised = plan(load_sweep_config(path))
    expected = [("splatfacto-masked", "lidar"), ("splatfacto-masked", "random"), ("mipnerf360-masked", "random")]
    assert [(b.method, b.init) for b in baselines] == expected
    assert {(j.method, j.init) for j in supervised} == set(expected)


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


def test_report_renders_each_runs_mask_validation_from_its_record(tmp_path):
    """The protocol writes validation.json only; the report renders its tables (an n/a stage has none)."""
    runs = tmp_path / "runs"
    result(runs, "02", 0.18, 0.10, "low", 15.9, 0.47, None, 0.1, 0.1)
    row = {"tau": 0.18, "mae_in": 3.95, "mae_out": 6.59, "abs_rel_in": 0.371, "abs_rel_out": 0.336, "ratio": 1.67}
    row.update(mask_fraction=0.86, n_inside=900, n_outside=150, rmse_in=5.0, rmse_out=8.0, cohens_d=0.4)
    row.update(mann_whitney_p=1e-5, welch_p=2e-5, wilcoxon_p=0.03, paired_t_p=0.04)
    dim = {"mask": "DIM proxy", "threshold": 0.5, "fraction": 0.86, "mae_in": 4.1, "mae_out": 6.0, "ratio": 1.46}
    record = {
        "split": "train",
        "frames": 12,
        "mask": "m0",
        "taus": [row],
        "dim_comparison": [dict(dim, paired_t_p=0.2)],
    }
    write_json(runs / "run-a" / "validation" / "validation.json", record)
    write_json(runs / "run-b" / "validation" / "validation.json", {"status": "n/a", "mask": "m1"})
    tables = experiment_report(runs, tmp_path / "report")
    md = tables["mask_validation:run-a"]
    assert "| 0.18 | 3.95 / 6.59 | 0.371 / 0.336 | 1.67 |" in md and "mask set m0" in md
    assert (tmp_path / "report" / "validation" / "run-a" / "mask_significance.md").exists()
    assert "mask_validation:run-b" not in tables
    assert not list(runs.rglob("*.md"))  # the report writes to its own folder, never into the runs


def manifest_stages(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())["stages"]


def _results(out: Path):
    return sorted((out / "runs").rglob("result.json"))


def test_sweep_with_submitit_local_executor_reuses_the_baseline(tmp_path, scene):
    path = tmp_path / "sweep.yaml"
    path.write_text(GOOD.format(out=tmp_path / "out", scene=scene, executor="submitit-local", jobs=1))
    jobs = run_sweep(path, log=lambda *_: None)
    assert [j.kind for j in jobs] == ["baseline", "supervised", "supervised"]
    results = _results(tmp_path / "out")
    assert len(results) == 3
    # One RGB-only model, trained once, reused by every tau: the supervised jobs' masks come from its checkpoint.
    from reliable_depth.masks import mask_record

    final = next((Path(jobs[0].baseline) / "model").rglob("step-000000011.ckpt"))
    masks = [json.loads(Path(r).read_text())["mask_name"] for r in results if "rgb" not in Path(r).parts]
    assert len(masks) == 2 and all(
        Path(mask_record(scene, m)["checkpoint"]).resolve() == final.resolve() for m in masks
    )
    # the jobs took the masks their baseline built for them (one mask folder each, not one more per job)
    built = {s["outputs"]["name"] for n, s in manifest_stages(Path(jobs[0].baseline)).items() if n.startswith("mask_")}
    assert set(masks) <= built
    table = (tmp_path / "out" / "results.md").read_text()
    assert table.count("\n") == 2 + 3 and "RGB-only" in table
    # every job is the pipeline's protocol: its mask is validated like `pipeline`'s (sweeps used to skip it)
    for job in jobs[1:]:
        assert json.loads((Path(job.run) / "validation" / "validation.json").read_text())["mask"]
    before = {r: r.stat().st_mtime_ns for r in results}
    logs = []
    again = run_sweep(path, log=logs.append)  # a rerun redoes nothing: every stage is skipped
    assert len(again) == 3 and {r: r.stat().st_mtime_ns for r in _results(tmp_path / "out")} == before
    assert not any(line.startswith("[run ]") for line in logs)


def test_changed_sweep_config_reruns_what_it_changes(tmp_path, scene):
    """iters 12 -> 14: every model is retrained (the old sweep skipped finished jobs and kept the 12-step results)."""
    path = tmp_path / "sweep.yaml"
    text = GOOD.format(out=tmp_path / "out", scene=scene, executor="sequential", jobs=1)
    path.write_text(text.replace("taus: [0.5, 1.0]", "taus: [1.0]"))
    run_sweep(path, log=lambda *_: None)
    path.write_text(text.replace("taus: [0.5, 1.0]", "taus: [1.0]").replace("iters: 12", "iters: 14"))
    logs = []
    run_sweep(path, log=logs.append)
    assert sum("[run ] train_" in line for line in logs) == 2
    for r in _results(tmp_path / "out"):
        assert json.loads(r.read_text())["iters"] == 14


def test_local_executor_runs_jobs_side_by_side_on_the_cpu(tmp_path, scene):
    """executor local-gpus with jobs_per_gpu 2 on a CPU-only machine: two worker processes at once, the same
    results as the sequential executor's, the baseline before its supervised jobs."""
    import re

    from reliable_depth.sweep import load_sweep_config, plan, run_local

    out = tmp_path / "par"
    path = tmp_path / "sweep.yaml"
    path.write_text(GOOD.format(out=out, scene=scene, executor="local-gpus", jobs=2))
    cfg = load_sweep_config(path)
    baselines, supervised = plan(cfg)
    logs = []
    stats = run_local(cfg, baselines, supervised, log=logs.append)
    assert stats["slots"] == 2 and len(_results(out)) == 3
    starts = [i for i, line in enumerate(logs) if re.match(r"\[cpu\.\d\]", line)]
    done_base = next(
        i for i, line in enumerate(logs) if line.startswith("[done]") and line.endswith("s") and "/rgb" in line
    )
    assert all(i > done_base for i in starts[1:])  # no supervised job before its baseline finished
    # both supervised jobs were running at once
    assert any("[cpu.1]" in line for line in logs)
    seq = tmp_path / "seq.yaml"
    seq.write_text(GOOD.format(out=tmp_path / "seq", scene=scene, executor="sequential", jobs=1))
    run_sweep(seq, log=lambda *_: None)
    par = {json.loads(r.read_text())["tau"]: json.loads(r.read_text())["metrics"]["psnr"] for r in _results(out)}
    ser = {
        json.loads(r.read_text())["tau"]: json.loads(r.read_text())["metrics"]["psnr"]
        for r in _results(tmp_path / "seq")
    }
    assert par.keys() == ser.keys()
    for k, v in par.items():
        assert abs(v - ser[k]) < 1e-3, (k, v, ser[k])


def test_a_failed_job_does_not_stop_the_others(tmp_path, scene):
    from reliable_depth.sweep import JobFailures

    path = tmp_path / "sweep.yaml"
    text = GOOD.format(out=tmp_path / "out", scene=scene, executor="sequential", jobs=1)
    # a mask kind 'dim' needs the aligned prior: fine; break one job by a tau the mask cannot use
    path.write_text(text)
    from reliable_depth.protocol import run

    real = run.mask_stage

    def flaky(at, stage, cfg, *a, **k):
        if stage == "mask" and cfg.tau == 0.5:
            raise RuntimeError("boom")
        return real(at, stage, cfg, *a, **k)

    run.mask_stage = flaky
    try:
        with pytest.raises(JobFailures, match=r"1 job\(s\) failed:\n.*tau0.5.*boom"):
            run_sweep(path, log=lambda *_: None)
    finally:
        run.mask_stage = real
    assert len(_results(tmp_path / "out")) == 2  # the baseline and the tau 1 job finished


def test_the_demo_runs_the_recommended_recipe():
    """configs/recommended.yaml is a sweep of the bundled scene; the demo's CPU and GPU configs are that sweep."""
    from reliable_depth.demo import RECOMMENDED, demo_config, demo_rows

    recipe = load_sweep_config(RECOMMENDED)
    for gpu in (False, True):
        cfg = demo_config(Path("/tmp/demo_out"), gpu)
        assert cfg.variants == recipe.variants and cfg.taus == recipe.taus and cfg.inits == recipe.inits
        assert (cfg.train.device == "cuda") == gpu and cfg.train.iters == (3000 if gpu else recipe.train.iters)
        assert cfg.scenes[0].kitti.downscale == (1 if gpu else recipe.scenes[0].kitti.downscale)
        baselines, supervised = plan(cfg)
        labels = [label for label, _ in demo_rows(cfg)]
        assert labels[0] == "RGB-only" and len(labels) == len(set(labels)) >= 1 + len(cfg.taus) + len(
            cfg.ablation.kinds
        )
        assert len(baselines) == 1 and supervised
