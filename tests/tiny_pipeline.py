"""One finished tiny pipeline on a copy of the session's scene, for the modules that edit copies of it and rerun
(tests/test_graph_caches.py, tests/test_side_keys.py): its settings, a rerun that returns the log, and which stages
a log says ran."""

from __future__ import annotations

import shutil
from pathlib import Path

from reliable_depth.protocol.config import PipelineConfig, SupervisionConfig, TrainConfig
from reliable_depth.protocol.run import run_pipeline

METHOD = "splatfacto-masked"


def settings(scene: Path, out: Path, lam: float = 0.05) -> PipelineConfig:
    return PipelineConfig(
        data=scene,
        output=out,
        train=TrainConfig(iters=12, save_every=4, device="cpu", random_points=500),
        supervision=SupervisionConfig(lam=lam),
    )


def rerun(root: Path, out_name: str = "run", lam: float = 0.05) -> str:
    """The pipeline on ROOT/scene into ROOT/<out_name>; its log."""
    logs = []
    run_pipeline(settings(root / "scene", root / out_name, lam), log=logs.append)
    return "\n".join(logs)


def ran(text: str):
    """The stages a log says ran (not skipped), sorted."""
    return sorted(line.split()[2] for line in text.splitlines() if line.startswith("[run ]"))


def finished(scene: Path, root: Path) -> Path:
    """ROOT/scene (a copy of `scene` without what other tests' runs wrote into it: the callers count masks and
    renders) with a finished run in ROOT/run."""
    derived = shutil.ignore_patterns("masks", "renders", "aligned", ".lock")
    shutil.copytree(scene, root / "scene", symlinks=True, ignore=derived)
    rerun(root)
    return root
