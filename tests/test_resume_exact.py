"""Exact resumes: a training killed after any of its checkpoints (or inside a save) and resumed ends with the
uninterrupted run's final checkpoint bit for bit (every tensor, and the file's sha256) and the same test PSNR.

Each resumed run is a chain of processes, each SIGKILLed at its own point (RELIABLE_DEPTH_KILL_AT) and the next
resuming from the newest checkpoint the last one left; the final model equals the uninterrupted one only if every
resume of the chain was exact. The schedules are set so that the resumes cross what carries state from step to step:
Splatfacto's resolution change, its densification, the camera queue's refill; Mip-NeRF-360's proposal annealing and
its proposal-update schedule.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path
from typing import Dict, List

import pytest
import torch

from reliable_depth.protocol.config import MipNerf360Options, SplatfactoOptions, TrainConfig
from reliable_depth.protocol.training import evaluate, train, trainer_config

STUDY = os.environ.get("RELIABLE_DEPTH_STUDY_RESUME")
"""'ITERS,SAVE_EVERY' (e.g. 3000,500): the study-length check (docs/pipeline.md) instead of the tiny tests, with
each method's own schedules and 10,000 random Gaussians; outside `make test`."""
ITERS, SAVE_EVERY = (int(v) for v in STUDY.split(",")) if STUDY else (30, 5)
tiny = pytest.mark.skipif(bool(STUDY), reason="RELIABLE_DEPTH_STUDY_RESUME runs the study-length check instead")
SPLATFACTO = SplatfactoOptions(
    # Densification every 4 steps from step 16 (num_train_data 12 + refine_every 4 after the start) to 24; no opacity
    # reset (every 40). The resolution schedule is 3 steps at 30 iterations: 1/4 until step 3, 1/2 until 6, then 1.
    refine_every=4,
    stop_split_at=25,
    reset_alpha_every=10,
)
MIPNERF360 = MipNerf360Options(
    # Annealing over the first 20 steps; the proposal networks trained every 1..3 steps along a 20-step warm-up.
    proposal_weights_anneal_max_num_iters=20,
    proposal_warmup=20,
    proposal_update_every=3,
    nerf_mlp_width=64,
    proposal_mlp_width=32,
    num_proposal_samples_per_ray=(32, 32),
    num_nerf_samples_per_ray=16,
    train_num_rays_per_batch=256,
)


def config(scene: Path, out: Path, method: str):
    blocks = {"splatfacto": SPLATFACTO, "mipnerf360": MIPNERF360}
    points = 500
    if STUDY:  # each method's own schedules
        blocks, points = {}, 10000
    cfg = TrainConfig(method=method, iters=ITERS, save_every=SAVE_EVERY, device="cpu", random_points=points, **blocks)
    return trainer_config(cfg, scene, out, "cpu")


def killed(kill_at: str, scene: Path, out: Path, method: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1", RELIABLE_DEPTH_KILL_AT=kill_at)
    code = (
        "from pathlib import Path; from reliable_depth.protocol.training import train; "
        "from test_resume_exact import config; "
        f"train(config(Path({str(scene)!r}), Path({str(out)!r}), {method!r}), 'k')"
    )
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=Path(__file__).parent
    )


def run_dir(out: Path, method: str) -> Path:
    return out / method / "run"


def final_checkpoint(out: Path, method: str) -> Path:
    return run_dir(out, method) / "nerfstudio_models" / f"step-{ITERS - 1:09d}.ckpt"


def tensors(obj, prefix: str = "") -> Dict[str, object]:
    """Every leaf of a checkpoint by its path (tensors, numbers, the random states)."""
    if isinstance(obj, dict):
        return {k: v for key, value in obj.items() for k, v in tensors(value, f"{prefix}.{key}").items()}
    if isinstance(obj, (list, tuple)):
        return {k: v for i, value in enumerate(obj) for k, v in tensors(value, f"{prefix}[{i}]").items()}
    return {prefix: obj}


def differences(a: Path, b: Path) -> List[str]:
    left, right = (tensors(torch.load(p, map_location="cpu", weights_only=False)) for p in (a, b))
    out = [k for k in sorted(set(left) ^ set(right))]
    for k in sorted(set(left) & set(right)):
        x, y = left[k], right[k]
        same = torch.equal(x, y) if torch.is_tensor(x) and torch.is_tensor(y) else x == y
        if not same:
            out.append(k)
    return out


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def resume_chain(scene: Path, out: Path, method: str, kills: List[str]) -> List[str]:
    """Run the training as a chain of processes killed at `kills`, then finish it in this process; the log."""
    for kill_at in kills:
        proc = killed(kill_at, scene, out, method)
        assert proc.returncode == -9, f"{kill_at}: {proc.stdout[-1500:]}{proc.stderr[-1500:]}"
    logs: List[str] = []
    train(config(scene, out, method), "k", log=logs.append)
    return logs


def assert_same_model(scene: Path, tmp_path: Path, straight: Path, resumed: Path, method: str) -> None:
    a, b = final_checkpoint(straight, method), final_checkpoint(resumed, method)
    assert differences(a, b) == []
    assert sha256(a) == sha256(b)  # the bytes depend only on the content, not on the run folder or temporary name
    psnr = [
        evaluate(run_dir(out, method) / "config.yml", tmp_path / f"{out.name}.json")["results"]["psnr"]
        for out in (straight, resumed)
    ]
    assert psnr[0] == psnr[1]


@tiny
def test_splatfacto_resumes_exactly_across_resolution_densification_and_queue_refill(scene, tmp_path):
    """Killed after step 5 (resolution 1/2 -> 1 at step 6 ahead), inside the save of step 15 (resumed from 10: the
    densification of step 16 ahead, and the save's temporary file left behind) and after step 20 (the camera queue's
    refill at step 23, whose order comes from the datamanager's own random generator, and a densification at 24)."""
    method = "splatfacto-masked"
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train(config(scene, straight, method), "k", log=lambda *_: None)
    logs = resume_chain(scene, resumed, method, ["after:5", "during:15", "after:20"])
    assert any("from step 20" in line for line in logs)
    tmp_dir = run_dir(resumed, method) / ".checkpoint_tmp"
    assert not list(tmp_dir.glob("*.tmp"))  # the killed save's orphan is removed by the next save
    n_final = torch.load(final_checkpoint(resumed, method), map_location="cpu")["pipeline"]
    assert n_final["_model.gauss_params.means"].shape[0] != 500  # densification and culling did run
    assert_same_model(scene, tmp_path, straight, resumed, method)


@tiny
def test_mipnerf360_resumes_exactly_across_its_proposal_annealing(scene, tmp_path):
    """Killed after steps 5 and 15: mid-annealing, and with the proposal sampler's update counters (outside the
    state dict) deciding on the next steps whether the proposal networks train."""
    method = "mipnerf360-masked"
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train(config(scene, straight, method), "k", log=lambda *_: None)
    logs = resume_chain(scene, resumed, method, ["after:5", "after:15"])
    assert any("from step 15" in line for line in logs)
    assert_same_model(scene, tmp_path, straight, resumed, method)


@pytest.mark.skipif(not STUDY, reason="the study-length check: set RELIABLE_DEPTH_STUDY_RESUME=ITERS,SAVE_EVERY")
def test_study_length_splatfacto_resume(scene, tmp_path):
    """Killed after the first save, inside the middle one and after the last one before the end."""
    method = "splatfacto-masked"
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train(config(scene, straight, method), "k", log=lambda *_: None)
    middle = ITERS // 2 // SAVE_EVERY * SAVE_EVERY
    last = (ITERS - 2) // SAVE_EVERY * SAVE_EVERY
    resume_chain(scene, resumed, method, [f"after:{SAVE_EVERY}", f"during:{middle}", f"after:{last}"])
    assert_same_model(scene, tmp_path, straight, resumed, method)
    print(f"final checkpoint sha256 {sha256(final_checkpoint(resumed, method))} equal to the uninterrupted run's")
