"""The three-stage pipeline: resume after a kill between stages and mid-stage; nothing finished is redone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from reliable_depth.io import DataError
from reliable_depth.pipeline import PipelineSettings, run_pipeline

BIN = Path(sys.executable).parent


def start(scene, out, iters=40, save_every=10):
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1", PYTHONUNBUFFERED="1")
    cmd = [
        str(BIN / "reliable-depth"),
        "pipeline",
        "--data",
        str(scene),
        "--output",
        str(out),
        "--iters",
        str(iters),
        "--save-every",
        str(save_every),
        "--device",
        "cpu",
        "--lam",
        "0.05",
    ]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def wait_for(pred, proc, timeout=400):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if pred():
            return
        assert proc.poll() is None, proc.stdout.read().decode()[-3000:]
        time.sleep(0.2)
    raise TimeoutError


def stages(out):
    path = out / "manifest.json"
    return json.loads(path.read_text())["stages"] if path.exists() else {}


def kill(proc):
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def test_resume_after_kills(scene, tmp_path):
    out = tmp_path / "run"
    # 1. Killed between stages: right after the RGB-only model finished.
    proc = start(scene, out)
    wait_for(lambda: "train_rgb" in stages(out), proc)
    kill(proc)
    done_before = stages(out)
    rgb_ckpt = Path(done_before["train_rgb"]["outputs"]["checkpoint"])
    rgb_mtime = rgb_ckpt.stat().st_mtime_ns
    # 2. Killed mid-stage: once the masked model has written a checkpoint but not finished.
    proc = start(scene, out)
    masked_ckpts = out / "masked" / "splatfacto-masked" / "run" / "nerfstudio_models"
    wait_for(lambda: masked_ckpts.is_dir() and any(masked_ckpts.glob("step-*.ckpt")), proc)
    kill(proc)
    assert "train_masked" not in stages(out)
    partial = sorted(masked_ckpts.glob("step-*.ckpt"))[-1]
    assert int(partial.stem[5:]) < 39
    # 3. The rerun finishes and redoes nothing already complete.
    logs = []
    summary = run_pipeline(
        PipelineSettings(data=scene, output=out, iters=40, save_every=10, device="cpu", lam=0.05), log=logs.append
    )
    text = "\n".join(logs)
    for stage in ("prior", "align", "train_rgb", "mask"):
        assert f"[skip] {stage}:" in text
    assert "[run ] train_masked" in text and "[run ] eval_masked" in text
    final = stages(out)
    for stage in ("prior", "align", "train_rgb", "mask"):
        assert final[stage] == done_before.get(stage, final[stage])
    assert rgb_ckpt.stat().st_mtime_ns == rgb_mtime  # the finished model was not retrained
    assert (masked_ckpts / "step-000000039.ckpt").exists()
    assert summary["masked"]["psnr"] > 5 and (out / "validation" / "mask_validation.md").exists()
    # A second rerun does nothing at all.
    logs.clear()
    run_pipeline(
        PipelineSettings(data=scene, output=out, iters=40, save_every=10, device="cpu", lam=0.05), log=logs.append
    )
    assert all(line.startswith("[skip]") for line in logs if line.startswith("["))


def test_changed_settings_rerun_only_what_depends_on_them(scene, tmp_path):
    out = tmp_path / "run"
    run_pipeline(PipelineSettings(data=scene, output=out, iters=20, device="cpu", lam=0.05), log=lambda *_: None)
    logs = []
    run_pipeline(PipelineSettings(data=scene, output=out, iters=20, device="cpu", lam=0.1), log=logs.append)
    text = "\n".join(logs)
    assert "[skip] train_rgb" in text and "[skip] mask" in text and "[run ] train_masked" in text


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("tau", 1.5, "tau: must be in"),
        ("lam", -1.0, "lam: must be"),
        ("iters", 0, "iters: must be"),
        ("method", "nerfacto", "unknown method"),
    ],
)
def test_impossible_settings_stop_before_training(scene, tmp_path, field, value, message):
    settings = PipelineSettings(data=scene, output=tmp_path / "run", iters=20, device="cpu")
    setattr(settings, field, value)
    with pytest.raises(DataError, match=message):
        run_pipeline(settings)
    assert not (tmp_path / "run").exists()


def test_auto_tau_follows_its_criterion_and_is_reported(scene, tmp_path, monkeypatch):
    from nerfstudio.utils import eval_utils

    from reliable_depth.pipeline import evaluate
    from reliable_depth.report import experiment_report

    loads = []
    real_setup = eval_utils.eval_setup

    def counted(config_path, *args, **kwargs):
        loads.append(Path(config_path).parts[-4])  # rgb / masked
        return real_setup(config_path, *args, **kwargs)

    monkeypatch.setattr(eval_utils, "eval_setup", counted)
    out = tmp_path / "auto"
    summary = run_pipeline(
        PipelineSettings(data=scene, output=out, iters=20, device="cpu", tau="auto", lam=0.05), log=lambda *_: None
    )
    # Auto tau, the mask, the RGB-only evaluation and the validation read one load of the RGB-only model; a fresh
    # evaluation of it outside the pipeline gives the same metrics.
    assert sorted(loads) == ["masked", "rgb"]
    rgb_config = out / "rgb" / "splatfacto-masked" / "run" / "config.yml"
    fresh = evaluate(rgb_config, tmp_path / "fresh_eval.json")["results"]
    speed = ("fps", "fps_std", "num_rays_per_sec", "num_rays_per_sec_std")
    quality = {k: v for k, v in fresh.items() if k not in speed}
    assert len(quality) >= 8 and quality == {k: summary["rgb_only"][k] for k in quality} and loads[-1] == "rgb"
    grid = summary["auto_tau"]["grid"]
    eligible = [r for r in grid if r["mask_fraction"] >= 0.9 and r["ratio"] is not None and r["ratio"] > 1]
    expected = max(eligible, key=lambda r: r["ratio"])["tau"] if eligible else 1.0
    assert summary["tau"] == expected == summary["mask"]["tau"]
    tables = experiment_report(out, tmp_path / "report")
    assert f"auto tau = {expected:g}" in tables["auto_tau"] and "<- auto" in tables["auto_tau"]


def test_each_training_logs_only_into_its_own_run(scene, tmp_path):
    import nerfstudio.configs.base_config  # noqa: F401  (before writer: the two import each other)
    from nerfstudio.utils import writer

    from reliable_depth.pipeline import TrainSettings, train

    def settings(lam):
        return TrainSettings(
            method="splatfacto-masked",
            scene=scene,
            iters=12,
            depth_lambda=lam,
            mask_name=None,
            seed=0,
            depth_dir="lidar_depth",
            device="cpu",
            save_every=100,
        )

    before = list(writer.EVENT_WRITERS)  # other tests' trainers may have left theirs
    first = train(settings(0.0), tmp_path / "first").parent
    events = sorted(first.glob("events.out.tfevents.*"))
    assert events and writer.EVENT_WRITERS == before
    size = events[0].stat().st_size
    second = train(settings(0.1), tmp_path / "second").parent
    assert events[0].stat().st_size == size  # the second run wrote nothing into the first run's log
    assert sorted(first.glob("events.out.tfevents.*")) == events and list(second.glob("events.out.tfevents.*"))
    assert json.loads((second / "timing.json").read_text())["iterations"] == 12
