"""COLMAP anchors: a model built from the bundled scene's own LiDAR pixels gives those depths back."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from nerfstudio.data.utils.colmap_parsing_utils import Camera, Image, Point3D, rotmat2qvec, write_model

from reliable_depth.data.colmap import colmap_anchor_maps
from reliable_depth.io import DataError


def test_colmap_anchors_reproduce_lidar_depth(scene, tmp_path):
    work = tmp_path / "scene"
    shutil.copytree(scene, work)
    meta = json.loads((work / "transforms.json").read_text())
    w, h = meta["w"], meta["h"]
    K = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1.0]])
    cameras = {1: Camera(1, "PINHOLE", w, h, np.array([meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]]))}
    images, points, next_id = {}, {}, 1
    for i, frame in enumerate(meta["frames"]):
        c2w = np.array(frame["transform_matrix"]) @ np.diag([1, -1, -1, 1])  # OpenGL -> OpenCV axes
        w2c = np.linalg.inv(c2w)
        stem = frame["file_path"][7:-4]
        lidar = np.load(work / "lidar_depth" / f"{stem}.npy")
        v, u = np.nonzero(lidar)
        z = lidar[v, u]
        pix = np.stack([u + 0.5, v + 0.5], 1)  # COLMAP coordinates of the pixel centres
        cam_pts = np.linalg.solve(K, np.c_[pix, np.ones(len(z))].T).T * z[:, None]
        world = (np.c_[cam_pts, np.ones(len(z))] @ c2w.T)[:, :3]
        ids = np.arange(next_id, next_id + len(z))
        for pid, X in zip(ids, world):
            points[int(pid)] = Point3D(int(pid), X, np.zeros(3, np.uint8), 0.0, np.array([i + 1]), np.array([0]))
        next_id += len(z)
        images[i + 1] = Image(i + 1, rotmat2qvec(w2c[:3, :3]), w2c[:3, 3], 1, f"{stem}.png", pix, ids)
    model = work / "colmap" / "sparse" / "0"
    model.mkdir(parents=True)
    write_model(cameras, images, points, str(model), ext=".bin")
    summary = colmap_anchor_maps(work)
    for frame in meta["frames"]:
        stem = frame["file_path"][7:-4]
        got = np.load(work / "colmap_depth" / f"{stem}.npy")
        lidar = np.load(work / "lidar_depth" / f"{stem}.npy")
        assert got.shape == lidar.shape
        assert np.array_equal(got > 0, lidar > 0)
        assert np.allclose(got[lidar > 0], lidar[lidar > 0], rtol=1e-4)
    assert summary["mean"] > 100


def test_missing_model(scene):
    with pytest.raises(DataError, match="no COLMAP model"):
        colmap_anchor_maps(scene)
