"""The protocol: resumes after kills at chosen points (between stages, before / inside / after a checkpoint save),
stage keys that see every setting and input, resumes that continue the same training exactly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from reliable_depth.depth_options import DepthLossOptions
from reliable_depth.io import DataError, code_identity
from reliable_depth.protocol.config import PipelineConfig, SupervisionConfig, TrainConfig
from reliable_depth.protocol.run import run_pipeline
from reliable_depth.protocol.training import train, trainer_config
from reliable_depth.report import validation_tables

BIN = Path(sys.executable).parent


def settings(scene, out, iters=16, lam=0.05, save_every=8, **train_kw):
    """Init random (the default) with as many Gaussians as the scene has seed points: the CPU stays fast."""
    train_kw.setdefault("random_points", 3000)
    return PipelineConfig(
        data=scene,
        output=out,
        train=TrainConfig(iters=iters, save_every=save_every, device="cpu", **train_kw),
        supervision=SupervisionConfig(lam=lam),
    )


def cli(scene, out, *extra, kill_at=None, iters=16, lam=0.05):
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1", PYTHONUNBUFFERED="1")
    env.pop("RELIABLE_DEPTH_KILL_AT", None)
    if kill_at:
        env["RELIABLE_DEPTH_KILL_AT"] = kill_at
    cmd = [str(BIN / "reliable-depth"), "pipeline", "--data", str(scene), "--output", str(out)]
    cmd += [
        "--train.iters",
        str(iters),
        "--train.save-every",
        "8",
        "--train.device",
        "cpu",
        "--train.random-points",
        "3000",
    ]
    cmd += ["--supervision.lam", str(lam), *extra]
    return subprocess.run(cmd, env=env, capture_output=True, text=True)


def stages(out):
    path = out / "manifest.json"
    return json.loads(path.read_text())["stages"] if path.exists() else {}


def quiet(*_):
    pass


def training(scene, out, iters=16, lam=0.0, save_every=8):
    """A TrainerConfig of one training of the bundled scene (supervised by its LiDAR when lam > 0)."""
    cfg = TrainConfig(iters=iters, save_every=save_every, device="cpu", random_points=3000)
    return trainer_config(cfg, scene, out, "cpu", lam if lam > 0 else None, depth_dir="lidar_depth")


def train_in_subprocess(kill_at, *args):
    """`train(training(*args), key "k")` in a child process killed at `kill_at` (RELIABLE_DEPTH_KILL_AT)."""
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1", RELIABLE_DEPTH_KILL_AT=kill_at)
    code = (
        "from pathlib import Path; from reliable_depth.protocol.training import train; "
        "from test_pipeline import training; "
        f"train(training(Path({str(args[0])!r}), Path({str(args[1])!r}), *{args[2:]!r}), 'k')"
    )
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, cwd=Path(__file__).parent)


def test_resume_after_kills_at_chosen_points(scene, tmp_path):
    """SIGKILL inside the RGB-only model's step-8 checkpoint save (the temporary file complete, not renamed): the
    rerun finds no torn checkpoint, resumes from scratch of that stage's folder, and skips every finished stage."""
    out = tmp_path / "run"
    proc = cli(scene, out, kill_at="during:8")
    # nerfstudio saves at multiples of save_every (8) and at the last step (15); the RGB-only model saves first
    assert proc.returncode == -9, proc.stdout[-2000:] + proc.stderr[-2000:]
    ckpts = out / "rgb" / "model" / "splatfacto-masked" / "run" / "nerfstudio_models"
    assert not list(ckpts.glob("*"))  # nothing in nerfstudio_models/, the temporary file beside it
    assert list((ckpts.parent / ".checkpoint_tmp").glob("step-000000008.*.tmp"))
    proc = cli(scene, out, kill_at="after:15")  # now: the RGB-only model finishes its final save, then dies
    assert proc.returncode == -9
    rgb_final = ckpts / "step-000000015.ckpt"
    assert rgb_final.exists() and "train_rgb" not in json.loads((out / "rgb" / "manifest.json").read_text())["stages"]
    mtime = rgb_final.stat().st_mtime_ns
    logs = []
    summary = run_pipeline(settings(scene, out), log=logs.append)
    text = "\n".join(logs)
    assert "[run ] train_rgb" in text and rgb_final.stat().st_mtime_ns == mtime  # recorded, not retrained
    assert "[run ] train_masked" in text and summary["masked"]["psnr"] > 5
    assert not (out / "validation" / "mask_validation.md").exists()  # the protocol writes records; tables: report
    md = validation_tables(out / "validation")
    assert "MAE in / out" in md and (out / "validation" / "mask_validation.md").exists()
    logs.clear()
    run_pipeline(settings(scene, out), log=logs.append)  # a second rerun does nothing
    assert all(line.startswith("[skip]") for line in logs if line.startswith("["))


def test_torn_latest_checkpoint_falls_back_to_the_previous_one(scene, tmp_path):
    assert train_in_subprocess("after:12", scene, tmp_path / "m", 16, 0.0, 4).returncode == -9
    ckpts = tmp_path / "m" / "splatfacto-masked" / "run" / "nerfstudio_models"
    assert [p.name for p in sorted(ckpts.glob("step-*.ckpt"))] == ["step-000000008.ckpt", "step-000000012.ckpt"]
    latest = ckpts / "step-000000012.ckpt"
    latest.write_bytes(latest.read_bytes()[: latest.stat().st_size // 2])  # a torn file, as an old save could leave
    logs = []
    train(training(scene, tmp_path / "m", 16, 0.0, 4), "k", log=logs.append)
    assert any("step-000000012.ckpt is torn or unreadable" in line for line in logs)
    assert any("resuming" in line and "from step 8" in line for line in logs)
    assert (ckpts / "step-000000015.ckpt").exists() and (ckpts.parent / "torn_checkpoints" / latest.name).exists()


def _gaussians(run: Path) -> dict:
    ckpt = sorted((run / "splatfacto-masked" / "run" / "nerfstudio_models").glob("step-*.ckpt"))[-1]
    state = torch.load(ckpt, map_location="cpu")["pipeline"]
    return {k.split(".")[-1]: v for k, v in state.items() if "gauss_params" in k}


def test_a_resumed_training_continues_exactly(scene, tmp_path):
    """Killed right after the step-8 save and resumed: the parameters move after the resume and the final model is
    the uninterrupted run's (Splatfacto's load used to leave the optimizers on orphaned tensors: nothing moved)."""
    train(training(scene, tmp_path / "straight", 16, 0.05), "k", log=quiet)
    assert train_in_subprocess("after:8", scene, tmp_path / "resumed", 16, 0.05).returncode == -9
    at_kill = _gaussians(tmp_path / "resumed")
    train(training(scene, tmp_path / "resumed", 16, 0.05), "k", log=quiet)
    final, straight = _gaussians(tmp_path / "resumed"), _gaussians(tmp_path / "straight")
    for name in ("means", "scales", "opacities", "features_dc"):
        assert not torch.equal(final[name], at_kill[name]), f"{name} did not change after the resume"
        np.testing.assert_allclose(final[name].numpy(), straight[name].numpy(), rtol=1e-4, atol=1e-5, err_msg=name)


def test_changed_settings_rerun_only_what_depends_on_them(scene, tmp_path):
    out = tmp_path / "run"
    run_pipeline(settings(scene, out, lam=0.05), log=quiet)
    logs = []
    summary = run_pipeline(settings(scene, out, lam=0.1), log=logs.append)
    text = "\n".join(logs)
    assert "[skip] train_rgb" in text and "[skip] mask" in text and "[run ] train_masked" in text
    # the model of lambda 0.1 is a fresh training in its own folder; the 0.05 one was moved aside, not relabelled
    config = (out / "masked" / "model" / "splatfacto-masked" / "run" / "config.yml").read_text()
    assert "depth_lambda: 0.1" in config
    assert list((out / "masked").glob("model.stale-*"))
    result = json.loads((out / "masked" / "result.json").read_text())
    assert result["lambda"] == 0.1 and result["metrics"] == summary["masked"]
    assert result["code"] == code_identity()  # the code that trained it, so a study never mixes code unseen
    # a new seed retrains both models
    logs.clear()
    run_pipeline(settings(scene, out, lam=0.1, seed=1), log=logs.append)
    text = "\n".join(logs)
    assert "[run ] train_rgb" in text and "[run ] train_masked" in text
    assert "seed: 1" in (out / "rgb" / "model" / "splatfacto-masked" / "run" / "config.yml").read_text()


def test_changed_inputs_rerun_and_alignments_do_not_overwrite_each_other(scene, tmp_path):
    out = tmp_path / "run"
    run_pipeline(settings(scene, out, iters=8), log=quiet)
    rgb = json.loads((out / "rgb" / "manifest.json").read_text())["stages"]
    aligned = scene / rgb["align"]["outputs"]["depth_dir"]
    # A file of the aligned prior changed under the manifest (by hand, another tool): the alignment runs again and
    # restores it (the old manifest only checked that files existed, and trained on whatever was there).
    f = sorted(aligned.glob("*.npy"))[0]
    original = np.load(f)
    np.save(f, original * 0.5)
    logs = []
    run_pipeline(settings(scene, out, iters=8), log=logs.append)
    text = "\n".join(logs)
    assert "[run ] align (outputs changed" in text and "[skip] train_rgb" in text
    np.testing.assert_array_equal(np.load(f), original)
    # The supervised model was trained on exactly this content (same alignment key): kept.
    assert "[skip] train_masked" in text
    # Another alignment setting writes its own folder and retrains the supervised model; the first one is untouched.
    before = {p.name: p.stat().st_mtime_ns for p in aligned.glob("*.npy")}
    cfg = settings(scene, out, iters=8)
    cfg.align.fit = "robust"
    logs.clear()
    run_pipeline(cfg, log=logs.append)
    text = "\n".join(logs)
    assert "[run ] align (settings changed)" in text and "[run ] train_masked" in text
    assert "[skip] train_rgb" in text  # the RGB-only model never reads the prior
    other = json.loads((out / "rgb" / "manifest.json").read_text())["stages"]["align"]
    assert other["outputs"]["depth_dir"] != rgb["align"]["outputs"]["depth_dir"]
    assert {p.name: p.stat().st_mtime_ns for p in aligned.glob("*.npy")} == before
    assert json.loads((out / "summary.json").read_text())["settings"]["align"]["fit"] == "robust"


@pytest.mark.parametrize(
    "edit,message",
    [
        (("mask", "tau", 1.5), "mask.tau: must be in"),
        (("supervision", "lam", -1.0), "supervision.lam: must be"),
        (("train", "iters", 0), "train.iters: must be a positive integer"),
        (("train", "method", "nerfacto"), "unknown method"),
        (("train", "device", "tpu"), "train.device: 'tpu' is not cpu or cuda"),
        (("align", "max_depth", float("nan")), "align.max_depth: must be a finite number > 0"),
        (
            ("supervision", "depth", DepthLossOptions(depth_loss="depth_lozz")),
            r"^supervision.depth: --pipeline.model.depth-loss depth_lozz: not available here",
        ),
    ],
)
def test_impossible_settings_stop_before_training(scene, tmp_path, edit, message):
    cfg = settings(scene, tmp_path / "run")
    group, name, value = edit
    setattr(getattr(cfg, group), name, value)
    with pytest.raises(DataError, match=message):
        run_pipeline(cfg)
    assert not (tmp_path / "run").exists()


def test_mipnerf360_takes_the_random_default_and_refuses_lidar(scene, tmp_path):
    """mipnerf360-masked has no seed points: init random (the default) is what it always does and is accepted (it
    was refused before); an explicit lidar stops in one line naming the setting, before anything is written."""
    cfg = settings(scene, tmp_path / "run", method="mipnerf360-masked")
    assert cfg.train.init == "random" and cfg.resolve().device == "cpu"
    cfg.train.init = "lidar"
    with pytest.raises(DataError, match=r"^train.init: lidar applies to splatfacto-masked only \(mipnerf360-masked"):
        run_pipeline(cfg)
    assert not (tmp_path / "run").exists()


def test_output_that_is_a_file_is_refused(scene, tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(DataError, match="file"):
        run_pipeline(settings(scene, tmp_path / "file" / "run"))


def test_auto_tau_follows_its_criterion_and_is_reported(scene, tmp_path, monkeypatch):
    from nerfstudio.utils import eval_utils

    from reliable_depth.protocol.training import evaluate
    from reliable_depth.report import experiment_report

    loads = []
    real_setup = eval_utils.eval_setup

    def counted(config_path, *args, **kwargs):
        loads.append(Path(config_path).parts[-5])  # rgb / masked
        return real_setup(config_path, *args, **kwargs)

    monkeypatch.setattr(eval_utils, "eval_setup", counted)
    out = tmp_path / "auto"
    cfg = settings(scene, out, iters=12)
    cfg.mask.tau = "auto"
    summary = run_pipeline(cfg, log=quiet)
    # Auto tau, the mask, the RGB-only evaluation and the validation read one load of the RGB-only model; a fresh
    # evaluation of it outside the pipeline gives the same metrics.
    assert sorted(loads) == ["masked", "rgb"]
    rgb_config = out / "rgb" / "model" / "splatfacto-masked" / "run" / "config.yml"
    fresh = evaluate(rgb_config, tmp_path / "fresh_eval.json")["results"]
    speed = ("fps", "fps_std", "num_rays_per_sec", "num_rays_per_sec_std")
    quality = {k: v for k, v in fresh.items() if k not in speed}
    assert len(quality) >= 8 and quality == {k: summary["rgb_only"][k] for k in quality}
    grid = summary["auto_tau"]["grid"]
    assert "training views" in summary["auto_tau"]["criterion"]
    eligible = [r for r in grid if r["mask_fraction"] >= 0.9 and r["ratio"] is not None and r["ratio"] > 1]
    expected = max(eligible, key=lambda r: r["ratio"])["tau"] if eligible else 1.0
    assert summary["tau"] == expected == summary["mask"]["tau"]
    tables = experiment_report(out, tmp_path / "report")
    assert f"auto tau = {expected:g}" in tables["auto_tau"]
    # the chosen grid row is marked; tau 1 (no tau separated) is not a grid row
    assert ("<- auto" in tables["auto_tau"]) == (expected in [r["tau"] for r in grid])


def test_each_training_logs_only_into_its_own_run(scene, tmp_path):
    import nerfstudio.configs.base_config  # noqa: F401  (before writer: the two import each other)
    from nerfstudio.utils import writer

    before = list(writer.EVENT_WRITERS)  # other tests' trainers may have left theirs
    first = train(training(scene, tmp_path / "first", 12, 0.0), "a", log=quiet).parent
    events = sorted(first.glob("events.out.tfevents.*"))
    assert events and writer.EVENT_WRITERS == before
    size = events[0].stat().st_size
    second = train(training(scene, tmp_path / "second", 12, 0.1), "b", log=quiet).parent
    assert events[0].stat().st_size == size  # the second run wrote nothing into the first run's log
    assert sorted(first.glob("events.out.tfevents.*")) == events and list(second.glob("events.out.tfevents.*"))
    assert json.loads((second / "timing.json").read_text())["iterations"] == 12


def test_a_colmap_scene_end_to_end(scene, tmp_path):
    """The paper's Bicycle path on a COLMAP-style scene (transforms.json, images, colmap/sparse/0; no LiDAR, no PLY):
    colmap-anchors -> align --anchors colmap_depth -> pipeline -> report. Validation reports n/a (no dense ground
    truth) instead of failing at `lidar_depth/...: depth map not found`, and nerfstudio asks no question."""
    import shutil

    from conftest import build_colmap_model

    from reliable_depth.data.colmap import colmap_anchor_maps
    from reliable_depth.report import experiment_report

    work = tmp_path / "colmap_scene"
    shutil.copytree(scene, work)
    build_colmap_model(work, stride=7)
    shutil.rmtree(work / "lidar_depth")
    (work / "points3D.ply").unlink()
    meta = json.loads((work / "transforms.json").read_text())
    meta.pop("ply_file_path")
    (work / "transforms.json").write_text(json.dumps(meta))
    colmap_anchor_maps(work)
    cfg = settings(work, tmp_path / "run", iters=6, init="lidar")  # the seed points: the COLMAP model's
    cfg.align.anchors = "colmap_depth"
    logs = []
    summary = run_pipeline(cfg, log=logs.append)
    assert any("validation: n/a" in line for line in logs)
    assert summary["validation"]["status"] == "n/a" and summary["masked"]["psnr"] > 5
    tables = experiment_report(tmp_path / "run", tmp_path / "report")
    assert tables and (tmp_path / "report").is_dir()


def test_the_prior_stage_builds_depth_anything_on_the_runs_device(monkeypatch):
    """Issue 13, defect 1: the pipeline built Depth Anything V2 without a device, so on a GPU machine the paper's
    prior ran on the CPU. PriorConfig.setup passes the run's device."""
    from reliable_depth import prior
    from reliable_depth.protocol.config import PriorConfig

    seen = {}

    class Recorder:
        def __init__(self, checkpoint=None, model="small", batch_size=4, device=None):
            seen.update(checkpoint=checkpoint, model=model, device=device)

    monkeypatch.setattr(prior, "DepthAnythingV2Backend", Recorder)
    PriorConfig(backend="depth-anything-v2", model="base").setup("cuda")
    assert seen == {"checkpoint": None, "model": "base", "device": "cuda"}
