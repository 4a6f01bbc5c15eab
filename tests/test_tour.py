"""The command line of the issue: `ns-train splatfacto-masked nerfstudio-data --data X` (a stock dataparser swapped
in through tyro), two CPU iterations in a subprocess with no terminal, then the run's checkpoint."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from test_dataparsers import make_nerfstudio_scene

BIN = Path(sys.executable).parent


def test_ns_train_on_nerfstudio_data(tmp_path):
    scene = make_nerfstudio_scene(tmp_path / "scene", depth="png")
    cmd = [
        str(BIN / "ns-train"), "splatfacto-masked", "--machine.device-type", "cpu", "--vis", "tensorboard",
        "--max-num-iterations", "2", "--output-dir", str(tmp_path / "outputs"), "--timestamp", "t",
        "--pipeline.model.num-random", "300", "--pipeline.model.depth-lambda", "0.1",
        "nerfstudio-data", "--data", str(scene), "--eval-mode", "interval", "--eval-interval", "4",
    ]  # fmt: skip
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1")
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "depth targets: per-frame depth_file_path (x 0.001 to metres)" in result.stdout
    run = tmp_path / "outputs" / "unnamed" / "splatfacto-masked" / "t"  # nerfstudio names runs by the top-level --data
    assert (run / "config.yml").exists() and list((run / "nerfstudio_models").glob("step-*.ckpt"))
