"""The user-facing commands as subprocesses: ns-train, ns-eval and ns-viewer on a scene from the bundled frames."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def run(args, **kwargs):
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1")
    return subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True, env=env, **kwargs)


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli")
    proc = run(
        [
            "ns-train",
            "splatfacto-masked",
            "--machine.device-type",
            "cpu",
            "--vis",
            "tensorboard",
            "--max-num-iterations",
            "30",
            "--output-dir",
            str(out),
            "--experiment-name",
            "cli",
            "--timestamp",
            "run",
            "--pipeline.model.depth-lambda",
            "0.1",
            "reliable-depth-data",
            "--data",
            str(scene),
            "--depth-dir",
            "lidar_depth",
        ],
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    config = out / "cli" / "splatfacto-masked" / "run" / "config.yml"
    assert config.exists()
    return config


def test_help_lists_the_plugin():
    proc = run(["ns-train", "splatfacto-masked", "--help"], timeout=120)
    assert proc.returncode == 0
    assert "--pipeline.model.depth-lambda" in proc.stdout and "Weight of the masked depth loss" in proc.stdout
    assert "reliable-depth-data" in proc.stdout


def test_ns_eval_writes_the_metrics(trained, tmp_path):
    out = tmp_path / "eval.json"
    proc = run(["ns-eval", "--load-config", str(trained), "--output-path", str(out)], timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD" not in os.environ  # checkpoints load without the hack
    results = json.loads(out.read_text())["results"]
    for key in ("psnr", "ssim", "depth_abs_rel", "depth_rmse"):
        assert isinstance(results[key], float)
    assert 5 < results["psnr"] < 40 and 0 < results["depth_abs_rel"] < 2 and 0 < results["depth_rmse"] < 40
    assert "lpips" in results
    if results["lpips"] is None:  # no genuine AlexNet weights on this machine: null and one warning, not a number
        assert proc.stderr.count("LPIPS unavailable") == 1


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ns_viewer_serves_the_model(trained):
    port = free_port()
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1")
    cmd = [str(BIN / "ns-viewer"), "--load-config", str(trained), "--viewer.websocket-host", "127.0.0.1"]
    cmd += ["--viewer.websocket-port", str(port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    try:
        deadline, body = time.time() + 180, None
        while time.time() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as response:
                    body = response.read()
                break
            except OSError:
                time.sleep(1)
        assert proc.poll() is None, proc.stdout.read().decode()[-3000:]
        assert body is not None and b"<html" in body.lower()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
