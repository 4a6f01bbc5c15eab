"""What the benchmarks share: one training iteration as nerfstudio's Trainer.train runs it, paired timing
statistics, the machine's description and atomic JSON records."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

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
