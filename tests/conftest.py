"""Shared fixtures: scenes prepared from the bundled real KITTI frames, built once per session in a temp folder."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# get_viewmat is torch.compile'd in Splatfacto; compiling it costs seconds per process on a CPU.
os.environ.setdefault("TORCHDYNAMO_DISABLE", "1")

# `make test` runs the suite on every core with pytest-xdist (one worker per core). Each worker then gets its share of
# the cores as torch / OpenMP threads, and so do the trainings it starts in subprocesses (they inherit the
# environment): two workers with two threads each would oversubscribe two cores. Set before torch is imported; an
# explicit OMP_NUM_THREADS is kept.
XDIST_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
if XDIST_WORKERS > 1:
    _cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    _threads = str(max(1, _cores // XDIST_WORKERS))
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, _threads)

from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE  # noqa: E402
from reliable_depth.data.kitti import SplitSpec, prepare_kitti  # noqa: E402

DEMO_SPLIT = SplitSpec(subsample=2, test_every=5)


def pytest_configure(config):
    """Under xdist: torch's intra-op threads as set above (torch may have been imported before this file), and the
    compiled raster kernel built once in the controller before the workers start, so that they load it from the cache
    instead of each compiling it (the build itself is race-free: a private name, then a rename)."""
    if XDIST_WORKERS > 1:
        import torch

        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    if getattr(config, "workerinput", None) is None and (getattr(config.option, "numprocesses", None) or 0) > 0:
        from reliable_depth._raster_kernels import load_composite_kernel

        load_composite_kernel()  # None (and the reason in LOAD_ERROR) without a compiler: the workers see the same


# The slowest tests (durations of a serial run), queued first under xdist so that none of them starts last and runs
# alone on one core at the end; a module named here moves as a whole. A renamed test only loses its place.
SLOW_FIRST = (
    "tests/test_readme_tour.py::test_the_readme_tour_runs_as_written",
    "tests/test_sweep_report.py::test_sweep_with_submitit_local_executor_reuses_the_baseline",
    "tests/test_stage_graph.py::test_a_resumed_training_stays_evaluable",
    "tests/test_mipnerf360.py::test_training_loss_falls_with_distortion_and_depth_terms",
    "tests/test_sweep_report.py::test_local_executor_runs_jobs_side_by_side_on_the_cpu",
    "tests/test_bench_scripts.py::test_throughput_smoke",
    "tests/test_splatfacto_masked.py::test_training_raises_train_view_psnr_and_logs_depth_loss",
    "tests/test_cli.py",
    "tests/test_pipeline.py::test_resume_after_kills_at_chosen_points",
    "tests/test_stage_graph.py",
    "tests/test_pipeline.py::test_changed_settings_rerun_only_what_depends_on_them",
    "tests/test_tour.py::test_ns_train_on_nerfstudio_data",
    "tests/test_masks.py",
)


def _slow_rank(nodeid: str) -> int:
    return next((i for i, name in enumerate(SLOW_FIRST) if nodeid == name or nodeid.startswith(name + "::")), 999)


def pytest_collection_modifyitems(config, items):
    """Under `--dist loadgroup`, the tests of a module that share a module-scoped fixture (a trained model, a finished
    pipeline) run on one worker, so that the fixture is built once; every other test goes to whichever worker is
    free; the slowest are queued first. Without xdist the marker does nothing and the order is the files' order."""
    if getattr(config, "workerinput", None) is not None:
        items.sort(key=lambda item: _slow_rank(item.nodeid))  # stable: the files' order otherwise
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d[-1].scope in ("module", "class", "package") for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))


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
