"""What the benchmarks share: one training iteration as nerfstudio's Trainer.train runs it, paired timing
statistics, the machine's description, atomic JSON records, fresh processes and the run folders' options."""

from __future__ import annotations

import json
import multiprocessing
import os
import platform
import subprocess
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Sequence

import numpy as np


def run_iteration(trainer, step: int) -> None:
    """Callbacks before, `train_iteration`, callbacks after (densification and the SH schedule run in these)."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    for cb in trainer.callbacks:
        cb.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    trainer.train_iteration(step)
    for cb in trainer.callbacks:
        cb.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)


def paired_stats(times: Sequence[float], base: Sequence[float]) -> Dict:
    """Median of per-step differences to the baseline (same step, same image), with a bootstrap 95 % interval."""
    diffs = np.asarray(times) - np.asarray(base)
    rng = np.random.default_rng(0)
    boot = np.median(rng.choice(diffs, size=(2000, len(diffs))), axis=1)
    return {
        "median_diff_ms": 1000 * float(np.median(diffs)),
        "ci95_ms": [1000 * float(np.quantile(boot, 0.025)), 1000 * float(np.quantile(boot, 0.975))],
        "overhead_pct": 100 * float(np.median(diffs) / np.median(base)),
    }


def cpu_model() -> str:
    """The host's processor: the training iteration is bound by the host launching kernels, so it matters."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def machine_info() -> Dict:
    """Card, library versions and host of this process (each benchmark record carries it)."""
    import gsplat
    import torch

    cuda = torch.cuda.is_available()
    return {
        "device": torch.cuda.get_device_name(0) if cuda else platform.processor() or "cpu",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "gsplat": gsplat.__version__,
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "cpu_model": cpu_model(),
        "load_average_at_start": os.getloadavg(),
    }


def read_optional(path: Path) -> Optional[Any]:
    """A JSON file's content, or None (a missing breakdown must not cost the numbers measured around it)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def save_json(path: Path, data: Any) -> None:
    """Atomic write; unlike reliable_depth.io.write_json it keeps NaN (a measured NaN is a finding, not a bug)."""
    from reliable_depth.io import atomic_path

    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")


def in_fresh_process(fn: Callable[..., Any], *args: Any) -> Any:
    """`fn(*args)` in a newly spawned interpreter (its peak memory, imports and compiled kernels its own; a crash
    costs only this call): its return value, or its exception raised here. `fn` and `args` must pickle."""
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def add_run_paths(parser, work_folder: str = "") -> None:
    """--scene, --work and --out, defaulting to what a device call has: $RD_BENCH_SCENE (else the carried
    .gpu/scene), $RD_BENCH_WORK (else /tmp/rdbench), $OUT (else /tmp/rdbench_out)."""
    env = os.environ.get
    parser.add_argument(
        "--scene",
        type=Path,
        default=Path(env("RD_BENCH_SCENE", ".gpu/scene")),
        help="the packed scene (python -m benchmarks pack: .gpu/scene)",
    )
    parser.add_argument(
        "--work", type=Path, default=Path(env("RD_BENCH_WORK", "/tmp/rdbench")) / work_folder, help="scratch folder"
    )
    parser.add_argument(
        "--out", type=Path, default=Path(env("OUT", "/tmp/rdbench_out")), help="where the JSON records go"
    )


def check_packed(parser, scene: Path) -> None:
    """A one-line error (exit 2) unless `scene` is a packed scene."""
    if not (Path(scene) / "transforms.json").exists():
        parser.error(f"--scene {scene}: not a packed scene (no transforms.json); run python -m benchmarks pack")


def spawn_worker(script: Path, job: Dict, tree: Path, label: str) -> Dict:
    """Run `script --worker JOB` for one side of an old-vs-new benchmark and return its last stdout line as JSON.
    The side's tree comes first on the path (its reliable_depth), then this checkout (the benchmarks package; an old
    tree has none); the worker runs in a temp dir (job["tmp"]) so neither checkout is the working directory."""
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), str(repo)]))
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(
            [sys.executable, str(Path(script).resolve()), "--worker", json.dumps(dict(job, tmp=tmp))],
            env=env, cwd=tmp, capture_output=True, text=True,
        )  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"worker {label} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])
