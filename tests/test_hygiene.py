"""Issue 32's smaller defects: settings checked before the first stage, scene folders that are symbolic links, prior
maps recomputed only for changed images, a wrong-size image named as such, set-aside trainings reused or removed."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import pytest
import torch

from reliable_depth.cli import Clean
from reliable_depth.data.scene import Scene
from reliable_depth.io import DataError, relative, write_json
from reliable_depth.protocol.config import AlignConfig, PipelineConfig, PriorConfig, SupervisionConfig, TrainConfig
from reliable_depth.protocol.graph import Records
from reliable_depth.protocol.run import run_pipeline
from reliable_depth.protocol.stages import At, align_stage, prior_stage
from reliable_depth.protocol.training import _claim, clean


def settings(scene: Path, out: Path, **train) -> PipelineConfig:
    train.setdefault("device", "cpu")
    return PipelineConfig(data=scene, output=out, train=TrainConfig(iters=4, **train), supervision=SupervisionConfig())


@pytest.mark.skipif(torch.cuda.device_count() > 7, reason="this machine has a cuda:7")
def test_a_device_this_machine_lacks_stops_before_any_stage(scene, tmp_path):
    logs = []
    with pytest.raises(DataError, match=r"^train.device: cuda:7 is not available on this machine"):
        run_pipeline(settings(scene, tmp_path / "run", device="cuda:7"), log=logs.append)
    assert logs == [] and not (tmp_path / "run").exists()


def test_a_bad_supervised_model_value_stops_before_any_stage(scene, tmp_path):
    cfg = settings(scene, tmp_path / "run")
    cfg.supervision.depth.depth_trim = 2.0
    logs = []
    with pytest.raises(DataError, match=r"^supervision.depth: --pipeline.model.depth-trim 2.0: must be in \[0, 1\)"):
        run_pipeline(cfg, log=logs.append)
    assert logs == [] and not (tmp_path / "run").exists()


@pytest.fixture()
def scene_copy(scene, tmp_path) -> Path:
    out = tmp_path / "scene"
    shutil.copytree(scene, out, ignore=shutil.ignore_patterns("masks", "renders", "aligned", "depth_prior"))
    return out


def stage_at(scene: Path, out: Path, logs: list) -> At:
    return At(Scene.at(scene), Records(out), logs.append)


def test_a_priors_folder_that_is_a_symbolic_link_works(scene_copy, tmp_path):
    elsewhere = tmp_path / "other_disk" / "priors"
    elsewhere.parent.mkdir()
    if (scene_copy / "priors").exists():
        shutil.move(scene_copy / "priors", elsewhere)
    else:
        elsewhere.mkdir()
    (scene_copy / "priors").symlink_to(elsewhere)
    logs = []
    record = prior_stage(stage_at(scene_copy, tmp_path / "run", logs), PriorConfig(), "cpu")
    files = json.loads((tmp_path / "run" / "manifest.json").read_text())["stages"]["prior"]["files"]
    assert all(label.startswith("scene:priors/pydnet/") for label in files)
    assert record["name"] == "pydnet" and len(list(elsewhere.glob("pydnet/*.npy"))) == len(files)
    logs.clear()
    prior_stage(stage_at(scene_copy, tmp_path / "run", logs), PriorConfig(), "cpu")
    assert logs[0].startswith("[skip] prior")


def test_relative_keeps_symbolic_links_as_spelled_or_follows_them(tmp_path):
    real = tmp_path / "disk" / "priors"
    real.mkdir(parents=True)
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "priors").symlink_to(real)
    f = scene / "priors" / "a.npy"
    assert relative(f, scene) == "priors/a.npy"  # mask.json's way: joined back as text
    assert relative(f, scene, resolve=True) == "../disk/priors/a.npy"  # the records' way: real places
    assert relative(scene / "priors" / ".." / "x", scene) == "x"  # `..` collapsed as text, not through the link
    assert relative(scene / "priors" / ".." / "x", scene, resolve=True) == "../disk/x"


def test_only_the_changed_images_prior_map_is_recomputed(scene_copy, tmp_path):
    logs = []
    prior_stage(stage_at(scene_copy, tmp_path / "run", logs), PriorConfig(), "cpu")
    maps = scene_copy / "priors" / "pydnet"
    before = {p.name: p.stat().st_mtime_ns for p in maps.glob("*.npy")}
    image = Scene.at(scene_copy).images("train")[0]
    cv2.imwrite(str(image), cv2.imread(str(image))[:, ::-1])  # mirrored
    logs.clear()
    prior_stage(stage_at(scene_copy, tmp_path / "run", logs), PriorConfig(), "cpu")
    assert logs[0] == f"[run ] prior (inputs changed: scene:images/{image.name})"
    after = {p.name: p.stat().st_mtime_ns for p in maps.glob("*.npy")}
    assert [n for n in before if after[n] != before[n]] == [f"{image.stem}.npy"]


def test_an_image_of_the_wrong_size_is_named(scene_copy, tmp_path):
    image = Scene.at(scene_copy).images("train")[1]
    pixels = cv2.imread(str(image))
    cv2.imwrite(str(image), cv2.resize(pixels, (pixels.shape[1] // 2, pixels.shape[0] // 2)))
    at = stage_at(scene_copy, tmp_path / "run", [])
    prior = prior_stage(at, PriorConfig(), "cpu")
    with pytest.raises(
        DataError, match=rf"^{re.escape(str(image))}: image is \d+x\d+ but its anchor map .*lidar_depth"
    ):
        align_stage(at, AlignConfig(), prior)


def model_folder(path: Path, key: str) -> Path:
    (path / "nerfstudio_models").mkdir(parents=True)
    (path / "nerfstudio_models" / "step-000000003.ckpt").write_bytes(key.encode())
    write_json(path / "train_key.json", {"key": key})
    return path


def test_a_set_aside_training_comes_back_with_its_key_and_old_ones_are_removed(tmp_path):
    out = model_folder(tmp_path / "model", "a" * 64)
    _claim(out, "b" * 64, print, keep_stale=2)  # another setting: a's folder set aside
    assert (tmp_path / f"model.stale-{'a' * 10}").is_dir() and not (out / "nerfstudio_models").exists()
    model_folder(tmp_path / "tmp_b", "b" * 64)
    shutil.rmtree(out)
    shutil.move(tmp_path / "tmp_b", out)  # b trained there
    _claim(out, "a" * 64, print, keep_stale=2)  # a comes back: its own checkpoints, b set aside
    assert (out / "nerfstudio_models" / "step-000000003.ckpt").read_bytes() == b"a" * 64
    assert (tmp_path / f"model.stale-{'b' * 10}").is_dir() and not (tmp_path / f"model.stale-{'a' * 10}").exists()
    _claim(out, "c" * 64, print, keep_stale=1)  # a set aside; only the newest set-aside kept
    assert [p.name for p in tmp_path.glob("model.stale-*")] == [f"model.stale-{'a' * 10}"]


def test_clean_removes_set_aside_trainings_torn_checkpoints_and_orphans(tmp_path, capsys):
    run = tmp_path / "run"
    model_folder(run / "masked" / "model.stale-0123456789", "x" * 64)
    live = model_folder(run / "masked" / "model" / "splatfacto-masked" / "run", "y" * 64)
    (live / "torn_checkpoints").mkdir()
    (live / "torn_checkpoints" / "step-000000001.ckpt").write_bytes(b"torn")
    (live / ".checkpoint_tmp").mkdir()
    (live / ".checkpoint_tmp" / "step-000000002.abc.tmp").write_bytes(b"orphan")
    Clean(run).main()
    assert "3 set-aside item(s) removed" in capsys.readouterr().out
    assert not (run / "masked" / "model.stale-0123456789").exists()
    assert not (live / "torn_checkpoints").exists() and not list((live / ".checkpoint_tmp").iterdir())
    assert (live / "nerfstudio_models" / "step-000000003.ckpt").is_file()  # the finished model stays
    assert clean(run) == []
