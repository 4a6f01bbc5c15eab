"""The shared depth-prior data path: reliable-depth-data + ReliableDepthDataset on the bundled frames."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from reliable_depth.data.dataparser import ReliableDepthDataParserConfig
from reliable_depth.data.dataset import ReliableDepthDataset
from reliable_depth.io import DataError, write_mask


def parse(scene, split="train", **kwargs):
    config = ReliableDepthDataParserConfig(data=scene, **{"depth_dir": "lidar_depth", **kwargs})
    return config.setup().get_dataparser_outputs(split)


def test_splits_come_from_the_scene(scene):
    meta = json.loads((scene / "transforms.json").read_text())
    train, test = parse(scene, "train"), parse(scene, "test")
    assert [f.name for f in train.image_filenames] == [p[7:] for p in meta["train_filenames"]]
    assert [f.name for f in test.image_filenames] == [p[7:] for p in meta["test_filenames"]]
    assert len(train.image_filenames) == 12 and len(test.image_filenames) == 3


def test_depth_is_scaled_like_the_poses(scene):
    outputs = parse(scene)
    scale = outputs.metadata["dataparser_scale"]
    assert 0 < scale < 1  # auto-scaled into the unit box
    data = ReliableDepthDataset(outputs)[3]
    lidar = np.load(scene / "lidar_depth" / f"{outputs.image_filenames[3].stem}.npy")
    assert data["depth_image"].shape == (93, 310, 1) and data["depth_image"].dtype == torch.float32
    assert torch.allclose(data["depth_image"][..., 0], torch.from_numpy(lidar) * scale)
    assert torch.equal(data["gt_depth"], data["depth_image"])  # LiDAR used as both target and ground truth here
    assert data["reliability_mask"].dtype == torch.bool and data["reliability_mask"].all()  # no mask: tau = 1
    assert "mask" not in data  # Splatfacto would mask its RGB loss with it
    # The camera translation scale matches: the distance between two cameras in metres times the scale.
    c = outputs.cameras.camera_to_worlds[:, :3, 3]
    meta = json.loads((scene / "transforms.json").read_text())
    raw = {f["file_path"][7:]: np.array(f["transform_matrix"])[:3, 3] for f in meta["frames"]}
    names = [f.name for f in outputs.image_filenames]
    metres = np.linalg.norm(raw[names[0]] - raw[names[-1]])
    assert float(torch.linalg.norm(c[0] - c[-1])) == pytest.approx(metres * scale, rel=1e-4)


def make_masks(scene, name, value=True, stems=None):
    folder = scene / "masks" / name
    if folder.exists():
        shutil.rmtree(folder)
    meta = json.loads((scene / "transforms.json").read_text())
    for path in meta["train_filenames"] if stems is None else [f"images/{s}.png" for s in stems]:
        m = np.zeros((93, 310), bool)
        m[:, : 310 // 2] = value
        write_mask(folder / f"{path[7:-4]}.png", m)
    return folder


def test_masks_are_loaded_by_name(scene):
    make_masks(scene, "half")
    data = ReliableDepthDataset(parse(scene, mask_name="half"))[0]
    mask = data["reliability_mask"][..., 0]
    assert mask[:, :155].all() and not mask[:, 155:].any()
    test = ReliableDepthDataset(parse(scene, "test", mask_name="half"))[0]
    assert test["reliability_mask"].all()  # test views carry no mask


def test_missing_mask_set(scene):
    with pytest.raises(DataError, match="no mask set 'nope'"):
        parse(scene, mask_name="nope")


def test_mask_for_an_image_not_in_the_scene(scene):
    folder = make_masks(scene, "stranger")
    write_mask(folder / "999999.png", np.ones((93, 310), bool))
    with pytest.raises(DataError, match=r"masks for images that are not in the scene: \['999999.png'\]"):
        parse(scene, mask_name="stranger")


def test_training_image_without_mask(scene):
    folder = make_masks(scene, "partial")
    (folder / "000004.png").unlink()
    with pytest.raises(DataError, match="no reliability mask for 1 image"):
        parse(scene, mask_name="partial")


def test_mask_of_the_wrong_size(scene):
    folder = make_masks(scene, "small")
    write_mask(folder / "000004.png", np.ones((50, 100), bool))
    with pytest.raises(DataError, match=r"000004.png: mask is 100x50, its image is 310x93"):
        ReliableDepthDataset(parse(scene, mask_name="small"))


def test_empty_masks(scene):
    make_masks(scene, "empty", value=False)
    with pytest.raises(DataError, match="every mask is empty"):
        ReliableDepthDataset(parse(scene, mask_name="empty"))


def test_bad_depth_values_and_sizes(scene, tmp_path):
    bad = tmp_path / "scene"
    shutil.copytree(scene, bad)
    outputs = parse(bad)
    stem = outputs.image_filenames[0].stem
    depth = np.load(bad / "lidar_depth" / f"{stem}.npy")
    depth[0, 0] = np.nan
    np.save(bad / "lidar_depth" / f"{stem}.npy", depth)
    with pytest.raises(DataError, match=rf"{stem}.npy: depth map contains NaN"):
        ReliableDepthDataset(outputs)[0]
    np.save(bad / "lidar_depth" / f"{stem}.npy", np.ones((40, 40), np.float32))
    with pytest.raises(DataError, match=rf"{stem}.npy: depth map is 40x40 but the image is 310x93"):
        ReliableDepthDataset(outputs)[0]
    # A prior at an integer multiple of the image size is reduced with a valid-pixel mean.
    big = np.zeros((186, 620), np.float32)
    big[0::2, 0::2] = 5.0  # one valid pixel of every 2x2 block
    np.save(bad / "lidar_depth" / f"{stem}.npy", big)
    data = ReliableDepthDataset(outputs)[0]
    assert torch.allclose(
        data["depth_image"], torch.full_like(data["depth_image"], 5.0 * outputs.metadata["dataparser_scale"])
    )


def test_missing_depth_folder_names_the_fix(scene):
    with pytest.raises(DataError, match="depth_prior: depth target folder not found. Run `reliable-depth prior`"):
        ReliableDepthDataParserConfig(data=scene).setup().get_dataparser_outputs("train")


def test_seed_points_match_nerfstudios_open3d_loader(scene):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    ours = parse(scene).metadata
    stock = NerfstudioDataParserConfig(data=scene, load_3D_points=True).setup().get_dataparser_outputs("train").metadata
    assert torch.allclose(ours["points3D_xyz"], stock["points3D_xyz"])
    assert torch.equal(ours["points3D_rgb"], stock["points3D_rgb"])
