"""Both methods on stock nerfstudio dataparsers (blender-data, nerfstudio-data with and without per-frame depth), the
way nerfstudio v1.1.5's tests/test_train.py trains every method: two CPU iterations through TrainerConfig. Plus
COLMAP seed points without a terminal."""

from __future__ import annotations

import io
import json
import math
import shutil
import sys

import cv2
import numpy as np
import pytest
import torch
from nerfstudio.data.dataparsers.blender_dataparser import BlenderDataParserConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.data.utils.colmap_parsing_utils import Camera, Point3D, write_model

from reliable_depth.data.dataparser import ReliableDepthDataParserConfig
from reliable_depth.data.dataset import ReliableDepthDataset
from reliable_depth.method_configs import mipnerf360_masked_config, splatfacto_masked_config

W, H = 32, 24
METHODS = {"splatfacto-masked": splatfacto_masked_config, "mipnerf360-masked": mipnerf360_masked_config}


def look_at_origin(angle: float, radius: float = 4.0, height: float = 1.0) -> np.ndarray:
    """An OpenGL camera-to-world (x right, y up, looking down -z) on a circle, looking at the origin."""
    eye = np.array([radius * math.cos(angle), radius * math.sin(angle), height])
    back = eye / np.linalg.norm(eye)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, up, back], 1)
    c2w[:3, 3] = eye
    return c2w


def image(i: int, channels: int = 3) -> np.ndarray:
    """A smooth colour pattern that differs between views (RGB or RGBA uint8)."""
    y, x = np.mgrid[0:H, 0:W] / np.array([H, W])[:, None, None]
    rgb = np.stack([x, y, 0.5 + 0.5 * np.sin(6 * x + i)], -1)
    out = (rgb * 255).astype(np.uint8)
    if channels == 4:
        alpha = np.full((H, W, 1), 255, np.uint8)
        alpha[: H // 4] = 0  # a transparent band: composited onto the white background
        out = np.concatenate([out, alpha], -1)
    return out


def write_png(path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGBA2BGRA if array.shape[-1] == 4 else cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), array)


def depth_metres(i: int) -> np.ndarray:
    """A plausible z-depth in metres (3.5 to 4.5 m) with an invalid (0) corner."""
    y, x = np.mgrid[0:H, 0:W]
    depth = 3.5 + x / W + 0.1 * np.sin(y + i)
    depth[:4, :4] = 0
    return depth.astype(np.float32)


def make_blender_scene(root):
    """Blender layout: transforms_{train,val,test}.json with camera_angle_x and ./split/r_i frames (RGBA PNGs)."""
    n = {"train": 4, "val": 1, "test": 1}
    k = 0
    for split, count in n.items():
        frames = []
        for i in range(count):
            write_png(root / split / f"r_{i}.png", image(k, channels=4))
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": look_at_origin(0.5 * k).tolist()})
            k += 1
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.69, "frames": frames}))
    return root


def make_nerfstudio_scene(root, depth=None):
    """nerfstudio-data layout: transforms.json with shared intrinsics, 8 frames; `depth` = 'png' (16-bit mm) or 'npy'
    (metres, with --depth-unit-scale-factor 1) writes a per-frame depth_file_path."""
    frames = []
    for i in range(8):
        write_png(root / "images" / f"frame_{i:05d}.png", image(i))
        frame = {"file_path": f"images/frame_{i:05d}.png", "transform_matrix": look_at_origin(0.4 * i).tolist()}
        if depth == "png":
            write_png(root / "depths" / f"frame_{i:05d}.png", np.round(depth_metres(i) * 1000).astype(np.uint16))
            frame["depth_file_path"] = f"depths/frame_{i:05d}.png"
        elif depth == "npy":
            (root / "depths").mkdir(parents=True, exist_ok=True)
            np.save(root / "depths" / f"frame_{i:05d}.npy", depth_metres(i))
            frame["depth_file_path"] = f"depths/frame_{i:05d}.npy"
        frames.append(frame)
    meta = {"fl_x": 30.0, "fl_y": 30.0, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def nerfstudio_data(scene, depth=None):
    # eval_mode interval: the default 0.9 fraction leaves no eval view among 8 frames
    unit = 1.0 if depth == "npy" else 1e-3
    return NerfstudioDataParserConfig(data=scene, eval_mode="interval", eval_interval=4, depth_unit_scale_factor=unit)


def make_trainer(method, dataparser, tmp_path, depth_lambda):
    """nerfstudio's test_train.py recipe: the method's config, the dataparser swapped, 2 CPU iterations."""
    config = METHODS[method](2)
    config.machine.device_type = "cpu"
    config.mixed_precision = False
    config.vis = "tensorboard"
    config.output_dir = tmp_path / "outputs"
    config.steps_per_eval_image = config.steps_per_eval_batch = config.steps_per_eval_all_images = 10_000
    config.steps_per_save = 10_000
    config.pipeline.datamanager.dataparser = dataparser
    config.pipeline.datamanager.data = dataparser.data
    model = config.pipeline.model
    model.depth_lambda = depth_lambda
    if method == "splatfacto-masked":
        model.num_random = 300  # random init (no seed points): keep the CPU rasterizer fast
    else:
        config.pipeline.datamanager.train_num_rays_per_batch = 64
        config.pipeline.datamanager.eval_num_rays_per_batch = 64
        model.nerf_mlp_width, model.proposal_mlp_width = 32, 16
        model.num_proposal_samples_per_ray, model.num_nerf_samples_per_ray = (16, 16), 8
        model.eval_num_rays_per_chunk = 256
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def train_and_eval(trainer, loss_log):
    losses = loss_log(trainer.pipeline.model)
    trainer.train()
    assert len(losses) == 2 and all(math.isfinite(v) for d in losses for v in d.values())
    metrics, images = trainer.pipeline.get_eval_image_metrics_and_images(step=2)
    assert math.isfinite(metrics["psnr"])
    assert {"depth_prior_vs_render", "reliability_mask"} <= set(images), sorted(images)
    return losses


@pytest.mark.parametrize("method", sorted(METHODS))
def test_blender_data_trains_rgb_only(method, tmp_path, loss_log):
    scene = make_blender_scene(tmp_path / "lego")
    trainer = make_trainer(method, BlenderDataParserConfig(data=scene), tmp_path, depth_lambda=0.0)
    dataset = trainer.pipeline.datamanager.train_dataset
    assert isinstance(dataset, ReliableDepthDataset) and dataset.metadata["has_depth_targets"] is False
    assert trainer.pipeline.model.kwargs["metadata"]["dataparser_scale"] == 1.0
    losses = train_and_eval(trainer, loss_log)
    assert "depth_loss" not in losses[0]


@pytest.mark.parametrize("method", sorted(METHODS))
def test_nerfstudio_data_without_depth_trains_rgb_only(method, tmp_path, loss_log):
    scene = make_nerfstudio_scene(tmp_path / "scene")
    trainer = make_trainer(method, nerfstudio_data(scene), tmp_path, depth_lambda=0.0)
    data = trainer.pipeline.datamanager.train_dataset[0]
    assert not data["depth_image"].any() and data["reliability_mask"].all()
    assert "depth_loss" not in train_and_eval(trainer, loss_log)[0]


@pytest.mark.parametrize("method,depth", [("splatfacto-masked", "png"), ("mipnerf360-masked", "npy")])
def test_nerfstudio_data_per_frame_depth_supervises(method, depth, tmp_path, loss_log):
    scene = make_nerfstudio_scene(tmp_path / "scene", depth=depth)
    trainer = make_trainer(method, nerfstudio_data(scene, depth), tmp_path, depth_lambda=0.1)
    dataset = trainer.pipeline.datamanager.train_dataset
    assert dataset.metadata["has_depth_targets"] is True
    # nerfstudio's units: the file times depth_unit_scale_factor is metres, times the pose scale is scene units.
    scale = dataset.metadata["dataparser_scale"]
    stem = dataset.image_filenames[1].stem
    i = int(stem.split("_")[1])
    expected = torch.from_numpy(np.round(depth_metres(i) * 1000) / 1000 if depth == "png" else depth_metres(i))
    assert torch.allclose(dataset[1]["depth_image"][..., 0], expected.float() * scale, rtol=1e-5, atol=1e-6)
    losses = train_and_eval(trainer, loss_log)
    assert all(d["depth_loss"] > 0 for d in losses)  # valid depth everywhere but a corner: the term is live


@pytest.mark.parametrize("method", sorted(METHODS))
def test_depth_lambda_without_depth_stops_at_setup(method, tmp_path):
    from reliable_depth.io import DataError

    scene = make_nerfstudio_scene(tmp_path / "scene")
    with pytest.raises(DataError, match="depth_lambda is 0.1 but the dataparser gave no depth"):
        make_trainer(method, nerfstudio_data(scene), tmp_path, depth_lambda=0.1)


def test_nerfstudio_depth_matches_nerfstudios_depth_dataset(tmp_path):
    from nerfstudio.data.datasets.depth_dataset import DepthDataset

    scene = make_nerfstudio_scene(tmp_path / "scene", depth="png")
    outputs = nerfstudio_data(scene, "png").setup().get_dataparser_outputs("train")
    ours, stock = ReliableDepthDataset(outputs), DepthDataset(outputs)
    for i in range(len(ours)):
        # equal up to float32 rounding: nerfstudio folds the unit and the pose scale into one factor
        assert torch.allclose(ours[i]["depth_image"], stock[i]["depth_image"], rtol=1e-6, atol=0)


# COLMAP seed points: stock nerfstudio asks on the terminal when transforms.json has no ply_file_path.


def make_colmap_scene(root):
    scene = make_nerfstudio_scene(root)
    model = scene / "colmap" / "sparse" / "0"
    model.mkdir(parents=True)
    rng = np.random.default_rng(0)
    points = {
        i + 1: Point3D(
            i + 1, rng.uniform(-1, 1, 3), rng.integers(0, 256, 3).astype(np.uint8), 0.5, np.array([1]), np.array([0])
        )
        for i in range(50)
    }
    cameras = {1: Camera(1, "PINHOLE", W, H, np.array([30.0, 30.0, W / 2, H / 2]))}
    write_model(cameras, {}, points, str(model), ext=".bin")
    return scene, points


def test_colmap_points_without_a_terminal(tmp_path, monkeypatch, capsys):
    scene, points = make_colmap_scene(tmp_path / "scene")
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))  # closed stdin: input() raises EOFError
    with pytest.raises(EOFError):  # stock nerfstudio asks "Update the colmap dataset automatically?"
        NerfstudioDataParserConfig(data=scene, load_3D_points=True).setup().get_dataparser_outputs("train")

    before = (scene / "transforms.json").read_text()
    config = ReliableDepthDataParserConfig(data=scene, eval_mode="interval", eval_interval=4, max_seed_points=0)
    ours = config.setup().get_dataparser_outputs("train").metadata
    assert "seed points: 50 from" in capsys.readouterr().out
    assert (scene / "transforms.json").read_text() == before and not (scene / "sparse_pc.ply").exists()

    # The same points as stock nerfstudio's "yes" (it writes sparse_pc.ply into the scene and reads it with open3d).
    copy = tmp_path / "copy"
    shutil.copytree(scene, copy)
    monkeypatch.setattr("rich.prompt.Confirm.ask", lambda *a, **k: True)
    stock = NerfstudioDataParserConfig(data=copy, load_3D_points=True).setup().get_dataparser_outputs("train")
    assert torch.allclose(ours["points3D_xyz"], stock.metadata["points3D_xyz"], atol=1e-5)
    assert torch.equal(ours["points3D_rgb"], stock.metadata["points3D_rgb"])
    assert torch.equal(ours["points3D_rgb"], torch.from_numpy(np.stack([p.rgb for p in points.values()])))

    skip = ReliableDepthDataParserConfig(data=scene, eval_mode="interval", eval_interval=4, colmap_points="skip")
    assert "points3D_xyz" not in skip.setup().get_dataparser_outputs("train").metadata
    assert "--colmap-points skip" in capsys.readouterr().out


def test_distorted_cameras_rgb_only_and_with_depth(tmp_path):
    from reliable_depth.data.datamanagers import ReliableDepthFullImageDatamanagerConfig
    from reliable_depth.io import DataError

    def distorted(depth=None):
        scene = make_nerfstudio_scene(tmp_path / f"scene_{depth}", depth=depth)
        meta = json.loads((scene / "transforms.json").read_text())
        meta["k1"] = 0.2
        (scene / "transforms.json").write_text(json.dumps(meta))
        return ReliableDepthFullImageDatamanagerConfig(dataparser=nerfstudio_data(scene, depth))

    dm = distorted().setup(device="cpu")  # nerfstudio undistorts (and crops) the cached images
    for data in dm.cached_train:
        assert data["image"].shape[:2] != (H, W)  # the crop happened
        assert data["depth_image"].shape[:2] == data["image"].shape[:2] == data["reliability_mask"].shape[:2]
        assert not data["depth_image"].any() and data["reliability_mask"].all()
    with pytest.raises(DataError, match="cameras have lens distortion"):  # per-pixel depth would not follow
        distorted("npy").setup(device="cpu")
