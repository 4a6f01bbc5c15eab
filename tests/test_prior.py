"""Prior backends: PyDNet on the bundled real frames, Depth Anything V2 on a tiny random model, precomputed maps."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from reliable_depth.io import DataError
from reliable_depth.prior import (
    DepthAnythingV2Backend,
    PrecomputedBackend,
    PyDNetBackend,
    resolve_hf_checkpoint,
    run_prior,
    scene_images,
)


def test_pydnet_on_the_bundled_frames_tracks_lidar(scene, tmp_path):
    run = run_prior(scene, PyDNetBackend(), name="pydnet-test")
    assert len(run.computed) == 15 and not run.skipped
    record = json.loads((run.folder / "prior.json").read_text())
    assert record["backend"] == "pydnet" and record["sense"] == "disparity" and record["input_size"] == [192, 640]
    assert record["checkpoint"].endswith("mobile_pydnet_pruned35.tflite") and record["status"] == "complete"
    rs = []
    for path in scene_images(scene):
        m = np.load(run.folder / f"{path.stem}.npy")
        lidar = np.load(scene / "lidar_depth" / f"{path.stem}.npy")
        assert m.shape == lidar.shape and m.dtype == np.float32
        v = lidar > 0
        rs.append(np.corrcoef(m[v], 1.0 / lidar[v])[0, 1])
    # The recorded sense holds: the map rises with inverse depth on every real frame.
    assert min(rs) > 0.2 and np.mean(rs) > 0.3
    again = run_prior(scene, PyDNetBackend(), name="pydnet-test")  # resumable: nothing redone
    assert not again.computed and len(again.skipped) == 15


WILD = Path(__file__).resolve().parents[1] / ".." / "shared" / "models" / "pydnet_wild" / "optimized_pydnet++.tflite"


@pytest.mark.skipif(not WILD.is_file(), reason="PyDNet++ wild weights (research-only, never shipped) not here")
def test_pydnet_wild_checkpoint_is_depth_like_on_the_bundled_frames(scene):
    """`prior --checkpoint` with the wild network: NHWC 448x640 input, a map that rises with LiDAR depth on every
    frame (Spearman, so the sense does not hinge on the map's curvature), recorded as sense depth."""
    from scipy.stats import spearmanr

    run = run_prior(scene, PyDNetBackend(WILD), name="pydnet-wild")
    record = json.loads((run.folder / "prior.json").read_text())
    assert record["sense"] == "depth" and record["input_size"] == [448, 640]
    assert record["model"] == "optimized_pydnet++" and len(record["checkpoint_id"]) == 40
    rs = []
    for path in scene_images(scene):
        m = np.load(run.folder / f"{path.stem}.npy")
        lidar = np.load(scene / "lidar_depth" / f"{path.stem}.npy")
        rs.append(spearmanr(m[lidar > 0], lidar[lidar > 0])[0])
    assert min(rs) > 0.3 and np.mean(rs) > 0.5


def test_a_rerun_with_another_backend_is_refused(scene, tmp_path):
    maps = tmp_path / "maps"
    for path in scene_images(scene):
        maps.mkdir(exist_ok=True)
        np.save(maps / f"{path.stem}.npy", np.ones((93, 310), np.float32))
    run_prior(scene, PrecomputedBackend(maps, "depth"), name="clash")
    with pytest.raises(DataError, match="pass --overwrite"):
        run_prior(scene, PyDNetBackend(), name="clash")


def test_precomputed_npy_and_png(scene, tmp_path):
    maps = tmp_path / "maps"
    maps.mkdir()
    paths = scene_images(scene)
    for i, path in enumerate(paths):
        value = np.full((93, 310), i + 1.0, np.float32)
        if i % 2:
            cv2.imwrite(str(maps / f"{path.stem}.png"), (value * 100).astype(np.uint16))
        else:
            np.save(maps / f"{path.stem}.npy", value)
    run = run_prior(scene, PrecomputedBackend(maps, "depth"), name="pre")
    assert len(run.computed) == len(paths)
    assert np.load(run.folder / f"{paths[1].stem}.npy")[0, 0] == pytest.approx(200.0)
    assert json.loads((run.folder / "prior.json").read_text())["sense"] == "depth"


def test_precomputed_missing_and_missized(scene, tmp_path):
    maps = tmp_path / "maps"
    maps.mkdir()
    paths = scene_images(scene)
    for path in paths[1:]:
        np.save(maps / f"{path.stem}.npy", np.ones((93, 310), np.float32))
    with pytest.raises(DataError, match=f"no map for image {paths[0].stem}"):
        run_prior(scene, PrecomputedBackend(maps, "depth"), name="missing")
    np.save(maps / f"{paths[0].stem}.npy", np.ones((90, 300), np.float32))
    with pytest.raises(DataError, match=rf"{paths[0].stem}.npy: map is \(300, 90\), image is \(310, 93\)"):
        run_prior(scene, PrecomputedBackend(maps, "depth"), name="missized", overwrite=True)


@pytest.fixture(scope="module")
def tiny_depth_anything(tmp_path_factory):
    """A randomly initialised Depth Anything (DINOv2 backbone) saved like a Hub checkpoint. Not a depth model."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    folder = tmp_path_factory.mktemp("tiny-da-v2")
    backbone = Dinov2Config(
        image_size=56,
        patch_size=14,
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[8, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
    )
    DepthAnythingForDepthEstimation(config).save_pretrained(folder)
    DPTImageProcessor(size={"height": 56, "width": 168}, keep_aspect_ratio=True, ensure_multiple_of=14).save_pretrained(
        folder
    )
    return folder


def test_depth_anything_loading_and_postprocessing(scene, tiny_depth_anything):
    backend = DepthAnythingV2Backend(tiny_depth_anything, batch_size=4)
    assert backend.sense == "disparity"  # a relative checkpoint
    run = run_prior(scene, backend, name="tiny-da")
    maps = [np.load(run.folder / f"{p.stem}.npy") for p in scene_images(scene)]
    assert all(m.shape == (93, 310) and np.isfinite(m).all() for m in maps)  # resized back to image size
    assert json.loads((run.folder / "prior.json").read_text())["checkpoint"] == str(tiny_depth_anything)


def test_depth_anything_metric_checkpoint_is_depth_like(tmp_path, tiny_depth_anything):
    import shutil

    folder = tmp_path / "metric"
    shutil.copytree(tiny_depth_anything, folder)
    cfg = json.loads((folder / "config.json").read_text())
    cfg.update(depth_estimation_type="metric", max_depth=80)
    (folder / "config.json").write_text(json.dumps(cfg))
    assert DepthAnythingV2Backend(folder).sense == "depth"


def test_depth_anything_without_weights_says_where_to_put_them(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(DataError, match=r"huggingface-cli download depth-anything/Depth-Anything-V2-Small-hf"):
        resolve_hf_checkpoint(None, "small")
    with pytest.raises(DataError, match="not a Hugging Face checkpoint folder"):
        resolve_hf_checkpoint(tmp_path, "small")


def test_maps_are_keyed_by_image_content(scene, tmp_path):
    """A changed image gets a new map; unchanged ones are reused; prior_key follows the content."""
    import shutil

    from reliable_depth.io import read_image, sha1_file, write_image
    from reliable_depth.prior import network_identity, prior_key, reusable_prior_key

    copy = tmp_path / "scene"
    shutil.copytree(scene, copy, ignore=shutil.ignore_patterns("priors", "masks", "renders", "depth_prior"))
    first = run_prior(copy, PyDNetBackend(threads=1))
    record = json.loads((first.folder / "prior.json").read_text())
    paths = scene_images(copy)
    assert record["inputs"] == {p.stem: sha1_file(p) for p in paths}
    assert record["model"] == "mobile_pydnet_pruned35" and record["checkpoint_id"] == sha1_file_id()
    key = prior_key(copy, "pydnet")
    assert key == prior_key(copy, "pydnet")  # deterministic
    assert reusable_prior_key(copy, "pydnet", network_identity("pydnet")) == key
    assert reusable_prior_key(copy, "pydnet", network_identity("precomputed", maps=tmp_path)) is None
    changed = paths[4]
    write_image(changed, read_image(changed)[:, ::-1].copy())  # mirrored: another image under the same name
    with pytest.raises(DataError, match=f"{changed.stem}.npy: stale map"):
        prior_key(copy, "pydnet")
    assert reusable_prior_key(copy, "pydnet", network_identity("pydnet")) is None
    old_map = np.load(first.folder / f"{changed.stem}.npy")
    again = run_prior(copy, PyDNetBackend(threads=1))
    assert again.computed == [changed.stem] and len(again.skipped) == len(paths) - 1
    new_map = np.load(first.folder / f"{changed.stem}.npy")
    assert not np.allclose(new_map, old_map)
    assert np.allclose(new_map, PyDNetBackend(threads=1).predict([read_image(changed)])[0])
    assert prior_key(copy, "pydnet") != key


def sha1_file_id():
    from reliable_depth.prior import PYDNET_KITTI, checkpoint_identity

    return checkpoint_identity(PYDNET_KITTI)


def test_a_replaced_precomputed_map_is_recomputed(scene, tmp_path):
    maps = tmp_path / "maps"
    maps.mkdir()
    paths = scene_images(scene)
    for path in paths:
        np.save(maps / f"{path.stem}.npy", np.ones((93, 310), np.float32))
    run_prior(scene, PrecomputedBackend(maps, "depth"), name="pre-replaced")
    np.save(maps / f"{paths[2].stem}.npy", np.full((93, 310), 7.0, np.float32))
    again = run_prior(scene, PrecomputedBackend(maps, "depth"), name="pre-replaced")
    assert again.computed == [paths[2].stem]
    assert np.load(again.folder / f"{paths[2].stem}.npy")[0, 0] == 7.0


def test_depth_anything_device_and_checkpoint_identity(scene, tmp_path, tiny_depth_anything):
    import shutil

    import torch
    from transformers import DepthAnythingForDepthEstimation

    backend = DepthAnythingV2Backend(tiny_depth_anything)
    assert backend.device == ("cuda" if torch.cuda.is_available() else "cpu")  # the run's device by default
    assert DepthAnythingV2Backend(tiny_depth_anything, device="cpu").device == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(DataError, match="--device cuda: no CUDA device is visible"):
            DepthAnythingV2Backend(tiny_depth_anything, device="cuda")
    folder = tmp_path / "tiny"
    shutil.copytree(tiny_depth_anything, folder)
    run_prior(scene, DepthAnythingV2Backend(folder, device="cpu"), name="tiny-id")
    # Other weights under the same path and name: not the same prior, so the old maps are not reused.
    torch.manual_seed(1)
    DepthAnythingForDepthEstimation(
        DepthAnythingForDepthEstimation.config_class.from_pretrained(folder)
    ).save_pretrained(folder)
    with pytest.raises(DataError, match=r"differs in checkpoint_id\); pass --overwrite"):
        run_prior(scene, DepthAnythingV2Backend(folder, device="cpu"), name="tiny-id")
    rerun = run_prior(scene, DepthAnythingV2Backend(folder, device="cpu"), name="tiny-id", overwrite=True)
    assert len(rerun.computed) == len(scene_images(scene))
