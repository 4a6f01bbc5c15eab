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
