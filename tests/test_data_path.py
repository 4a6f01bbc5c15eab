"""The shared depth-prior data path: reliable-depth-data + ReliableDepthDataset on the bundled frames."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from reliable_depth.data.dataparser import ReliableDepthDataParserConfig
from reliable_depth.data.dataset import ReliableDepthDataset, check_depth_targets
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


def test_missing_depth_folder_is_no_depth_and_names_the_fix(scene, tmp_path):
    # A copy without depth_prior/: the session's scene gets one from any test that aligns it.
    scene = shutil.copytree(scene, tmp_path / "scene", ignore=shutil.ignore_patterns("depth_prior", "renders"))
    outputs = ReliableDepthDataParserConfig(data=scene).setup().get_dataparser_outputs("train")  # no depth_prior/
    dataset = ReliableDepthDataset(outputs)
    assert dataset.metadata["has_depth_targets"] is False
    data = dataset[0]
    assert data["depth_image"].shape == (93, 310, 1) and not data["depth_image"].any()  # invalid everywhere
    assert data["reliability_mask"].all() and "depth_clipped" not in data
    check_depth_targets(dataset.metadata, 0.0)  # RGB-only needs no depth
    with pytest.raises(DataError, match="depth_prior: depth target folder not found. Run `reliable-depth prior`") as e:
        check_depth_targets(dataset.metadata, 0.1)
    assert "--pipeline.model.depth-lambda 0" in str(e.value) and "--depth-dir lidar_depth" in str(e.value)
    with_depth = ReliableDepthDataset(parse(scene))
    assert with_depth.metadata["has_depth_targets"] is True
    check_depth_targets(with_depth.metadata, 0.1)


def test_seed_points_match_nerfstudios_open3d_loader(scene):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    ours = parse(scene).metadata
    stock = NerfstudioDataParserConfig(data=scene, load_3D_points=True).setup().get_dataparser_outputs("train").metadata
    assert torch.allclose(ours["points3D_xyz"], stock["points3D_xyz"])
    assert torch.equal(ours["points3D_rgb"], stock["points3D_rgb"])


def clip_scene(scene, tmp_path, factor=1):
    """A copy of the scene whose depth folder has clipped/<stem>.png for every image (a block pattern, at `factor`
    times the image size together with its depth map), as `reliable-depth align` writes them."""
    work = tmp_path / "scene"
    shutil.copytree(scene, work)
    clips = {}
    for path in sorted((work / "lidar_depth").glob("*.npy")):
        rng = np.random.default_rng(int(path.stem))
        clip = rng.random((93 * factor, 310 * factor)) < 0.05
        write_mask(work / "lidar_depth" / "clipped" / f"{path.stem}.png", clip)
        if factor > 1:
            np.save(path, np.repeat(np.repeat(np.load(path), factor, 0), factor, 1))
        clips[path.stem] = clip
    return work, clips


def test_clip_masks_reach_the_batch(scene, tmp_path):
    work, clips = clip_scene(scene, tmp_path)
    for split in ("train", "test"):
        outputs = parse(work, split)
        files = outputs.metadata["depth_clipped_filenames"]
        assert [f.stem for f in files] == [f.stem for f in outputs.image_filenames]
        dataset = ReliableDepthDataset(outputs)
        data = dataset[1]
        clipped = data["depth_clipped"]
        assert clipped.dtype == torch.bool and clipped.shape == (93, 310, 1)
        assert np.array_equal(clipped[..., 0].numpy(), clips[outputs.image_filenames[1].stem])
    assert "depth_clipped" in ReliableDepthDataset.exclude_batch_keys_from_device  # host side, like depth_image
    assert parse(scene).metadata["depth_clipped_filenames"] is None  # no clipped/ folder: no key
    assert "depth_clipped" not in ReliableDepthDataset(parse(scene))[0]


def test_clip_masks_downscale_with_the_depth_map(scene, tmp_path):
    work, clips = clip_scene(scene, tmp_path, factor=2)
    outputs = parse(work)
    data = ReliableDepthDataset(outputs)[0]
    full = clips[outputs.image_filenames[0].stem]
    expected = full[0::2, 0::2] | full[1::2, 0::2] | full[0::2, 1::2] | full[1::2, 1::2]  # any-of each 2x2 block
    assert np.array_equal(data["depth_clipped"][..., 0].numpy(), expected) and expected.sum() > full.sum() / 4


def test_clip_masks_bad_input(scene, tmp_path):
    work, _ = clip_scene(scene, tmp_path)
    stem = parse(work).image_filenames[0].stem
    write_mask(work / "lidar_depth" / "clipped" / f"{stem}.png", np.ones((50, 100), bool))
    with pytest.raises(DataError, match=rf"{stem}.png: map is 100x50 but the image is 310x93"):
        ReliableDepthDataset(parse(work))[0]
    (work / "lidar_depth" / "clipped" / f"{stem}.png").unlink()
    with pytest.raises(DataError, match="clipped: no clip mask for 1 image"):
        parse(work)


def test_clip_masks_become_per_ray(scene, tmp_path):
    from reliable_depth.data.datamanagers import ReliableDepthRayDataManagerConfig

    work, clips = clip_scene(scene, tmp_path)
    config = ReliableDepthRayDataManagerConfig(
        dataparser=ReliableDepthDataParserConfig(data=work, depth_dir="lidar_depth"), train_num_rays_per_batch=512
    )
    dm = config.setup(device="cpu")
    _, batch = dm.next_train(0)
    assert batch["depth_clipped"].shape == (512, 1) and batch["depth_clipped"].dtype == torch.bool
    stems = [f.stem for f in dm.train_dataset.image_filenames]
    c, y, x = batch["indices"].T
    expected = [clips[stems[i]][v, u] for i, v, u in zip(c.tolist(), y.tolist(), x.tolist())]
    assert batch["depth_clipped"][:, 0].tolist() == expected


def test_seed_point_cap(scene, monkeypatch, capsys):
    from reliable_depth.data import dataparser

    full = parse(scene, max_seed_points=0).metadata["points3D_xyz"]
    assert torch.equal(parse(scene, max_seed_points=None).metadata["points3D_xyz"], full)
    capped = parse(scene, max_seed_points=500).metadata
    assert capped["points3D_xyz"].shape == (500, 3) and capped["points3D_rgb"].shape == (500, 3)
    out = capsys.readouterr().out
    assert f"seed points: {len(full):,} -> 500" in out and "(seed 0; --max-seed-points)" in out
    # a uniform subset of the full set (rows of it, in their original order), the same at every parse
    rows = torch.cdist(capped["points3D_xyz"], full).argmin(1)
    assert torch.equal(full[rows], capped["points3D_xyz"]) and bool((rows.diff() > 0).all())
    assert torch.equal(parse(scene, max_seed_points=0).metadata["points3D_rgb"][rows], capped["points3D_rgb"])
    assert torch.equal(parse(scene, "test", max_seed_points=500).metadata["points3D_xyz"], capped["points3D_xyz"])
    # auto (-1): capped without CUDA only
    monkeypatch.setattr(dataparser, "CPU_SEED_POINTS", 700)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    capsys.readouterr()
    assert parse(scene).metadata["points3D_xyz"].shape[0] == 700
    out = capsys.readouterr().out
    assert f"seed points: {len(full):,} -> 700" in out and "no CUDA device" in out and "--max-seed-points 0" in out
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert torch.equal(parse(scene).metadata["points3D_xyz"], full)
    with pytest.raises(DataError, match="--max-seed-points -5"):
        parse(scene, max_seed_points=-5)


def test_viewer_starts_at_the_first_training_view(scene):
    import contextlib
    import math

    from nerfstudio.viewer.utils import parse_object
    from nerfstudio.viewer.viewer_elements import ViewerControl
    from scipy.spatial.transform import Rotation

    from reliable_depth.data.datamanagers import ReliableDepthFullImageDatamanagerConfig, TrainViewStart

    config = ReliableDepthFullImageDatamanagerConfig(
        dataparser=ReliableDepthDataParserConfig(data=scene, depth_dir="lidar_depth")
    )
    pipeline = torch.nn.Module()  # nerfstudio's viewer sets up the ViewerControls it finds under the pipeline
    pipeline.datamanager = config.setup(device="cpu")
    controls = [c for _, c in parse_object(pipeline, ViewerControl, "Custom Elements")]
    assert len(controls) == 1 and isinstance(controls[0], TrainViewStart)

    class Camera:
        pass

    client = type("Client", (), {"camera": Camera(), "atomic": lambda self: contextlib.nullcontext()})()
    controls[0].move_client(client)
    meta = json.loads((scene / "transforms.json").read_text())
    assert client.camera.fov == pytest.approx(2 * math.atan(meta["h"] / (2 * meta["fl_y"])))  # vertical FOV
    assert math.degrees(client.camera.fov) == pytest.approx(28.6, abs=0.5)  # KITTI's
    c2w = pipeline.datamanager.train_dataset.cameras.camera_to_worlds[0].double().numpy()
    assert np.allclose(client.camera.position, c2w[:3, 3] * 10)  # nerfstudio's viewer draws the scene 10x
    w, x, y, z = client.camera.wxyz
    R_opencv = Rotation.from_quat([x, y, z, w]).as_matrix()
    assert np.allclose(R_opencv @ np.diag([1, -1, -1]), c2w[:3, :3], atol=1e-6)  # viser's OpenCV axes
    config.viewer_start_view = None
    assert not hasattr(config.setup(device="cpu"), "viewer_start")
