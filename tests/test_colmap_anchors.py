"""COLMAP anchors: a model built from the bundled scene's own LiDAR pixels gives those depths back."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import build_colmap_model

from reliable_depth.data.colmap import colmap_anchor_maps
from reliable_depth.io import DataError


def test_colmap_anchors_reproduce_lidar_depth(scene, tmp_path):
    work = tmp_path / "scene"
    shutil.copytree(scene, work)
    build_colmap_model(work)
    meta = json.loads((work / "transforms.json").read_text())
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
