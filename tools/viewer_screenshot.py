"""Screenshot of nerfstudio's viewer on a trained model, headless: ns-viewer + Chromium, all on 127.0.0.1.

    python tools/viewer_screenshot.py --load-config outputs/.../config.yml --output docs/viewer.png

Starts `ns-viewer --load-config CONFIG --viewer.websocket-host 127.0.0.1` on a free port, opens it in headless
Chromium (software WebGL) through the DevTools protocol, waits for the render to settle (the page stops changing)
and saves a PNG. Both processes are stopped at the end, also on errors, and everything is bounded by --timeout.
Without --load-config it first trains a small CPU model on the bundled KITTI frames (RGB-only, --iterations steps)
in --workdir. Needs Chromium (`apt-get install -y chromium` on Debian).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import tyro

HOST = "127.0.0.1"
BIN = Path(sys.executable).parent


@dataclass
class Args:
    load_config: Optional[Path] = None
    """config.yml of a trained run; None trains a small CPU model on the bundled frames first."""
    output: Path = Path("docs/viewer.png")
    """Where the PNG goes."""
    width: int = 1280
    """Browser window width (pixels)."""
    height: int = 720
    """Browser window height (pixels)."""
    timeout: float = 600.0
    """Hard limit for the whole run in seconds (training included)."""
    settle: float = 20.0
    """Seconds the page must stay unchanged (polled every 5 s) before the screenshot: the viewer refines its render."""
    min_wait: float = 30.0
    """Seconds to wait after the page loaded before the first comparison."""
    workdir: Path = Path("/tmp/viewer_screenshot")
    """Scene and run folder of the small model trained without --load-config."""
    iterations: int = 300
    """Training iterations of that model."""
    chromium: str = "chromium"
    """Chromium executable."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def wait_for_http(url: str, deadline: float, proc: subprocess.Popen, what: str) -> None:
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with code {proc.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(1)
    raise TimeoutError(f"{what} did not answer at {url}")


def start(cmd: List[str], log: Path, env=None) -> subprocess.Popen:
    # Own process group, so that stop() ends exactly this process and its children.
    with open(log, "w") as f:
        return subprocess.Popen(
            cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True
        )


def stop(proc: Optional[subprocess.Popen]) -> None:
    if proc is None or proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def train_small_model(args: Args, deadline: float) -> Path:
    """The bundled frames at 621x187, splatfacto-masked RGB-only for a few hundred CPU iterations."""
    scene, runs = args.workdir / "sfnd", args.workdir / "outputs"
    if not (scene / "transforms.json").exists():
        from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
        from reliable_depth.data.kitti import SplitSpec, prepare_kitti

        prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, SplitSpec(subsample=2, test_every=5), downscale=1)
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1")
    cmd = [str(BIN / "ns-train"), "splatfacto-masked", "--machine.device-type", "cpu", "--vis", "tensorboard",
           "--max-num-iterations", str(args.iterations), "--steps-per-save", str(args.iterations),
           "--steps-per-eval-image", "1000000", "--steps-per-eval-all-images", "1000000",
           "--pipeline.model.depth-lambda", "0", "--output-dir", str(runs), "--timestamp", "screenshot",
           "reliable-depth-data", "--data", str(scene)]  # fmt: skip
    subprocess.run(cmd, check=True, timeout=max(1.0, deadline - time.time()), env=env, stdin=subprocess.DEVNULL)
    return next(runs.glob("*/splatfacto-masked/screenshot/config.yml"))


def screenshot(ws_url: str) -> bytes:
    """Page.captureScreenshot over the DevTools websocket."""
    import base64

    from websockets.sync.client import connect

    with connect(ws_url, max_size=1 << 26, open_timeout=10) as ws:
        ws.send(json.dumps({"id": 1, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
        while True:
            reply = json.loads(ws.recv(timeout=30))
            if reply.get("id") == 1:
                return base64.b64decode(reply["result"]["data"])


def main(args: Args) -> None:
    deadline = time.time() + args.timeout
    if shutil.which(args.chromium) is None:
        sys.exit(f"{args.chromium}: not found (Debian: apt-get install -y chromium)")
    config = args.load_config if args.load_config is not None else train_small_model(args, deadline)
    logs = Path(tempfile.mkdtemp(prefix="viewer_screenshot_"))
    viewer = browser = None
    try:
        port, devtools = free_port(), free_port()
        viewer = start(
            [str(BIN / "ns-viewer"), "--load-config", str(config), "--viewer.websocket-host", HOST,
             "--viewer.websocket-port", str(port)],
            logs / "ns-viewer.log", env=dict(os.environ, TORCHDYNAMO_DISABLE="1"),
        )  # fmt: skip
        url = f"http://{HOST}:{port}"
        wait_for_http(url, deadline, viewer, "ns-viewer")
        browser = start(
            [args.chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--no-first-run", "--disable-extensions", f"--remote-debugging-address={HOST}",
             f"--remote-debugging-port={devtools}", f"--user-data-dir={logs / 'profile'}",
             f"--window-size={args.width},{args.height}", url],
            logs / "chromium.log",
        )  # fmt: skip
        wait_for_http(f"http://{HOST}:{devtools}/json/version", deadline, browser, "chromium")
        pages = []
        while not pages and time.time() < deadline:
            with urllib.request.urlopen(f"http://{HOST}:{devtools}/json/list", timeout=5) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page" and t["url"].startswith(url)]
            time.sleep(1)
        if not pages:
            raise TimeoutError("chromium opened no viewer page")
        ws_url = pages[0]["webSocketDebuggerUrl"]
        time.sleep(min(args.min_wait, max(0.0, deadline - time.time() - 10)))
        last, since = None, time.time()
        while True:
            png = screenshot(ws_url)
            digest = hashlib.sha256(png).hexdigest()
            if digest != last:
                last, since = digest, time.time()
            if time.time() - since >= args.settle or time.time() > deadline - 10:
                break
            time.sleep(5)
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_bytes(png)
        settled = time.time() - since >= args.settle
        print(f"{args.output}: {len(png):,} bytes ({'settled' if settled else 'time limit reached'}); logs in {logs}")
    finally:
        stop(browser)
        stop(viewer)


if __name__ == "__main__":
    main(tyro.cli(Args))
