"""Shared fixtures: scenes prepared from the bundled real KITTI frames, built once per session in a temp folder."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# get_viewmat is torch.compile'd in Splatfacto; compiling it costs seconds per process on a CPU.
os.environ.setdefault("TORCHDYNAMO_DISABLE", "1")

from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE  # noqa: E402
from reliable_depth.data.kitti import SplitSpec, prepare_kitti  # noqa: E402

DEMO_SPLIT = SplitSpec(subsample=2, test_every=5)


@pytest.fixture(scope="session")
def scene(tmp_path_factory) -> Path:
    """The bundled frames at 310x93 (downscale 2 of the bundled half resolution), 12 train / 3 test views."""
    out = tmp_path_factory.mktemp("scene") / "sfnd"
    prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, out, DEMO_SPLIT, downscale=2, max_points=3000)
    return out


@pytest.fixture()
def kitti_copy(tmp_path) -> Path:
    """A writable copy of the bundled KITTI layout (first 6 frames), for breaking on purpose."""
    import shutil

    root = tmp_path / "kitti"
    src = BUNDLED_ROOT / "sequences" / BUNDLED_SEQUENCE
    dst = root / "sequences" / BUNDLED_SEQUENCE
    for sub in ("image_2", "velodyne"):
        (dst / sub).mkdir(parents=True)
        for f in sorted((src / sub).iterdir())[:6]:
            shutil.copy(f, dst / sub / f.name)
    shutil.copy(src / "calib.txt", dst / "calib.txt")
    (dst / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(6)))
    (root / "poses").mkdir()
    lines = (BUNDLED_ROOT / "poses" / f"{BUNDLED_SEQUENCE}.txt").read_text().splitlines()[:6]
    (root / "poses" / f"{BUNDLED_SEQUENCE}.txt").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture()
def loss_log():
    """`loss_log(model)` makes the model record each step's loss dict (as floats) into the list it returns."""

    def attach(model) -> list:
        seen = []
        original = model.get_loss_dict

        def record(outputs, batch, metrics_dict=None):
            loss_dict = original(outputs, batch, metrics_dict)
            seen.append({k: float(v) for k, v in loss_dict.items()})
            return loss_dict

        model.get_loss_dict = record
        return seen

    return attach


@pytest.fixture
def lambda_log():
    """`lambda_log(model)` makes the model record each step's depth weight (metrics' depth_lambda) into a list."""

    def attach(model) -> list:
        seen = []
        original = model.get_metrics_dict

        def record(outputs, batch):
            metrics = original(outputs, batch)
            seen.append(metrics["depth_lambda"])
            return metrics

        model.get_metrics_dict = record
        return seen

    return attach


def build_colmap_model(work: Path, stride: int = 1) -> Path:
    """A real COLMAP model (cameras, images with 2-D observations, points3D) of a prepared scene, made from its own
    LiDAR pixels (every `stride`-th), written to WORK/colmap/sparse/0."""
    import json

    import numpy as np
    from nerfstudio.data.utils.colmap_parsing_utils import Camera, Image, Point3D, rotmat2qvec, write_model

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
        v, u = v[::stride], u[::stride]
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
    return model
