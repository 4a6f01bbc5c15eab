"""prepare-kitti on the bundled real frames: split protocol, poses, intrinsics, LiDAR depth, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
from reliable_depth.data.kitti import SplitSpec, prepare_kitti, split_frames
from reliable_depth.io import DataError


def test_split_follows_the_protocol():
    train, test = split_frames(175, SplitSpec(subsample=2, test_every=10))
    assert len(train) + len(test) == 88 and len(test) == 8  # the paper's fragment 034
    assert all(f % 2 == 0 for f in train + test) and not set(train) & set(test)
    assert test == [18, 38, 58, 78, 98, 118, 138, 158]
    train, test = split_frames(30, SplitSpec(first=4, num_frames=20, subsample=1, test_every=4))
    assert set(train + test) == set(range(4, 24))
    assert test == [7, 11, 15, 19, 23]


def test_scene_split_and_files(scene):
    meta = json.loads((scene / "transforms.json").read_text())
    kept = list(range(0, 30, 2))
    expected_test = [f"images/{f:06d}.png" for i, f in enumerate(kept) if (i + 1) % 5 == 0]
    assert meta["test_filenames"] == expected_test == meta["val_filenames"]
    assert sorted(meta["train_filenames"] + meta["test_filenames"]) == [f"images/{f:06d}.png" for f in kept]
    assert (meta["w"], meta["h"]) == (310, 93)
    for frame in meta["frames"]:
        stem = frame["file_path"][7:-4]
        depth = np.load(scene / "lidar_depth" / f"{stem}.npy")
        assert depth.shape == (93, 310) and depth.dtype == np.float32
        assert (depth > 0).mean() > 0.02 and depth.max() < 120


def test_lidar_depth_agrees_with_independent_projection(scene):
    """Re-project raw scans through the written transforms.json (OpenGL c2w, nerfstudio intrinsics)."""
    meta = json.loads((scene / "transforms.json").read_text())
    calib = {}
    for line in (BUNDLED_ROOT / "sequences" / BUNDLED_SEQUENCE / "calib.txt").read_text().splitlines():
        k, v = line.split(":", 1)
        calib[k] = np.array(v.split(), dtype=float)
    Tr = np.vstack([calib["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    poses = np.loadtxt(BUNDLED_ROOT / "poses" / f"{BUNDLED_SEQUENCE}.txt").reshape(-1, 3, 4)
    K = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1]])
    rng = np.random.default_rng(0)
    checked = 0
    for frame in meta["frames"][::4]:
        f = frame["kitti_frame"]
        stem = f"{f:06d}"
        scan = np.fromfile(BUNDLED_ROOT / "sequences" / BUNDLED_SEQUENCE / "velodyne" / f"{stem}.bin", np.float32)
        X = np.c_[scan.reshape(-1, 4)[:, :3], np.ones(len(scan) // 4)]
        T_w_cam0 = np.vstack([poses[f], [0, 0, 0, 1]])
        world = X @ (T_w_cam0 @ Tr).T
        c2w = np.array(frame["transform_matrix"]) @ np.diag([1, -1, -1, 1])  # back to OpenCV axes
        cam = world @ np.linalg.inv(c2w).T
        z = cam[:, 2]
        uv = cam[:, :3] @ K.T
        front = z > 0.5
        u, v = np.floor(uv[front, 0] / z[front]).astype(int), np.floor(uv[front, 1] / z[front]).astype(int)
        zf = z[front]
        inside = (u >= 0) & (u < meta["w"]) & (v >= 0) & (v < meta["h"])
        depth = np.load(scene / "lidar_depth" / f"{stem}.npy")
        sample = rng.choice(np.nonzero(inside)[0], 300, replace=False)
        for i in sample:
            d = depth[v[i], u[i]]
            assert d > 0 and d <= zf[i] + 1e-3  # a return exists and the nearest one is kept
        # At pixels hit by a single point, the stored depth is that point's z.
        flat = v[inside] * meta["w"] + u[inside]
        ids, counts = np.unique(flat, return_counts=True)
        single = np.isin(flat, ids[counts == 1])
        stored = depth.reshape(-1)[flat[single]]
        assert np.allclose(stored, zf[inside][single], atol=2e-3)
        checked += single.sum()
    assert checked > 1000


def test_seed_points_are_coloured_lidar_in_world_frame(scene):
    header = (scene / "points3D.ply").read_bytes()[:400].decode("ascii", "ignore")
    assert "element vertex 3000" in header and "property uchar red" in header


def test_full_resolution_sequence(tmp_path, kitti_copy):
    meta = prepare_kitti(kitti_copy, BUNDLED_SEQUENCE, tmp_path / "s", SplitSpec(subsample=1, test_every=3))
    assert (meta["w"], meta["h"]) == (621, 187)  # sizes come from the data, never assumed
    assert len(meta["test_filenames"]) == 2 and len(meta["train_filenames"]) == 4


def test_unknown_sequence(tmp_path, kitti_copy):
    with pytest.raises(DataError, match="unknown sequence '99'"):
        prepare_kitti(kitti_copy, "99", tmp_path / "s")


def test_missing_calib(tmp_path, kitti_copy):
    (kitti_copy / "sequences" / BUNDLED_SEQUENCE / "calib.txt").unlink()
    with pytest.raises(DataError, match="calib.txt: calibration file not found"):
        prepare_kitti(kitti_copy, BUNDLED_SEQUENCE, tmp_path / "s")


def test_malformed_calib(tmp_path, kitti_copy):
    path = kitti_copy / "sequences" / BUNDLED_SEQUENCE / "calib.txt"
    path.write_text("\n".join(line for line in path.read_text().splitlines() if not line.startswith("Tr")))
    with pytest.raises(DataError, match="missing or malformed Tr"):
        prepare_kitti(kitti_copy, BUNDLED_SEQUENCE, tmp_path / "s")


def test_missing_poses(tmp_path, kitti_copy):
    (kitti_copy / "poses" / f"{BUNDLED_SEQUENCE}.txt").unlink()
    with pytest.raises(DataError, match="poses file not found"):
        prepare_kitti(kitti_copy, BUNDLED_SEQUENCE, tmp_path / "s")


def test_image_without_scan(tmp_path, kitti_copy):
    (kitti_copy / "sequences" / BUNDLED_SEQUENCE / "velodyne" / "000002.bin").unlink()
    out = tmp_path / "s"
    with pytest.raises(DataError, match=r"000002.bin: LiDAR scan not found for image .*000002.png"):
        prepare_kitti(kitti_copy, BUNDLED_SEQUENCE, out, SplitSpec(subsample=1, test_every=3))
    assert not out.exists()  # checked before anything is written
