"""A study stage on another backbone (a stage's `method` and `train`): configs/study/length.yaml's mip-1000, the
plan's Mip-NeRF-360 section (docs/study_length_plan.md), builds its sweeps apart from the Splatfacto stages'."""

from __future__ import annotations

from pathlib import Path

import pytest

from experiments.study import cli, figures, report, spec
from experiments.study.records import Record
from experiments.study.sweeps import arm_sweeps, stage_arms
from reliable_depth.protocol.config import MipNerf360Options
from reliable_depth.protocol.run import RunResult
from reliable_depth.sweep import plan

ROOT = Path(__file__).resolve().parents[1]
LENGTH = ROOT / "configs" / "study" / "length.yaml"
SEL = {"lambda": {}, "align_option": {}, "recipe": {}}
MIP = MipNerf360Options(
    train_num_rays_per_batch=1024,
    nerf_mlp_width=64,
    proposal_mlp_width=32,
    num_proposal_samples_per_ray=(48, 32),
    num_nerf_samples_per_ray=24,
    eval_num_rays_per_chunk=4096,
)


def _sweeps(study, stage):
    return {
        arm.folder(): (arm, arm_sweeps(study, arm, Path("scene"), Path("/tmp/w"), SEL))
        for arm in stage_arms(study, stage, SEL)
    }


def test_the_mip_stage_is_the_plans_mipnerf360_section():
    study = spec.load_answer(LENGTH)
    sweeps = _sweeps(study, "mip-1000")
    assert sorted(sweeps) == [f"test-1000-fold{k}-mipnerf360-pydnet-kitti" for k in range(5)]
    for folder, (arm, cfgs) in sweeps.items():
        assert arm.method == "mipnerf360-masked" and arm.record()["method"] == "mipnerf360-masked"
        [cfg] = cfgs
        assert cfg.methods == ["mipnerf360-masked"] and cfg.seeds == [0] and cfg.taus == [1.0, 0.18]
        assert cfg.train.iters == 1000 and cfg.train.mipnerf360 == MIP
        assert (cfg.train.random_points, cfg.train.save_every) == (10000, 1000)  # the study's train, merged
        assert [(v.name, v.model["depth_loss"], v.lambdas) for v in cfg.variants] == [("paper-mse", "mse", [0.1])]
        baselines, supervised = plan(cfg)
        assert len(baselines) == 1 and len(supervised) == 2  # RGB-only + the paper's arm at tau 1 and 0.18
        assert {j.method for j in [*baselines, *supervised]} == {"mipnerf360-masked"}
    # the Splatfacto stage of the same length keeps its folders, keys and records as they were
    arm, [cfg, _] = _sweeps(study, "len-1000")["test-1000-fold0-pydnet-kitti"]
    assert cfg.methods == ["splatfacto-masked"] and cfg.train.mipnerf360 == MipNerf360Options()
    assert "method" not in arm.record()


def test_plan_lists_the_mip_stage(capsys):
    cli.main(["plan", "--study", str(LENGTH), "--jobs-per-gpu", "2"])
    out = capsys.readouterr().out
    assert "mip-1000: 10 supervised + 5-5 RGB-only trainings (1000 iterations)" in out


@pytest.mark.parametrize(
    "stage, message",
    [
        ({"method": "nerfacto"}, "stage bad: method 'nerfacto' is none of"),
        ({"train": [1]}, "stage bad: train must be a mapping"),
        ({"train": {"iters": 5}}, "stage bad: train.iters is not a train setting a stage may set"),
        ({"train": {"mipnerf360": 3}}, "stage bad: train.mipnerf360 must be a mapping"),
    ],
)
def test_a_bad_method_or_train_names_the_stage(stage, message):
    study = spec.load_answer(LENGTH)
    study["stages"]["bad"] = {**study["stages"]["mip-1000"], **stage}
    with pytest.raises(SystemExit, match=message):
        for arm in stage_arms(study, "bad", SEL):
            arm_sweeps(study, arm, Path("scene"), Path("/tmp/w"), SEL)


def _record(method, stage, tau, psnr, fold):
    result = RunResult(scene="s", scene_path="s", method=method, seed=0, init="random", tau=tau, lam=0.1 if tau else 0.0,
                       mask_kind=None if tau is None else "reliable", mask_seed=None, iters=1000,
                       metrics={"psnr": psnr, "ssim": 0.5, "lpips": 0.3, "absrel": 0.2},
                       variant=None if tau is None else "paper-mse")  # fmt: skip
    arm = {"stage": stage, "prior": "pydnet-kitti", "option": None, "views": "test"}
    return Record(result, arm={**arm, **({"method": method} if method != "splatfacto-masked" else {})}, fold=fold)


def test_show_keeps_mipnerf360_rows_apart_from_splatfactos(monkeypatch):
    study = spec.load_answer(LENGTH)
    jobs = {}
    for fold in range(3):
        for method, stage, base in (("splatfacto-masked", "len-1000", 20.0), ("mipnerf360-masked", "mip-1000", 15.0)):
            for tau, gain in ((None, 0.0), (1.0, 0.1), (0.18, 0.2)):
                jobs[f"{method}/{fold}/{tau}"] = _record(method, stage, tau, base + gain + 0.01 * fold, fold)
    monkeypatch.setattr(report, "test_records", lambda *a, **k: (jobs, {}))
    rep = report.answer_report(study, Path("/nowhere"))
    assert list(rep) == ["pydnet-kitti", "pydnet-kitti, mipnerf360-masked"]
    assert [rep[n]["method"] for n in rep] == ["splatfacto-masked", "mipnerf360-masked"]
    for name, base in (("pydnet-kitti", 20.0), ("pydnet-kitti, mipnerf360-masked", 15.0)):
        assert rep[name]["rows"]["RGB-only"]["psnr"]["mean"] == pytest.approx(base + 0.01)
    assert set(figures.length_series(rep)) == {"paper", "paper (mipnerf360-masked)"}  # a panel of its own
