"""nerfstudio's Trainer with checkpoints that survive a kill at any instant and resumes that continue the same run.

Differences from `nerfstudio.engine.trainer.Trainer` (nerfstudio 1.1.5):
- `save_checkpoint` writes to a temporary file beside the target and renames it into place, so a kill inside a save
  never leaves a torn `step-*.ckpt`; it keeps the latest `keep_checkpoints` files (nerfstudio keeps one or all) and
  every pinned one (`reliable_depth.checkpoints.rotate`).
- The checkpoint also holds what an uninterrupted run would still have in memory: the Python / numpy / torch random
  states, the full-image datamanager's queue of unseen training cameras and Splatfacto's densification statistics.
  `_load_checkpoint` restores them, so a resumed run draws the same images and noise as one that never stopped.
- `KILL_HOOK` (environment variable RELIABLE_DEPTH_KILL_AT=before|during|after:STEP) kills the process at a chosen
  point of a save: the deterministic kill points of the resume tests.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Optional, Type

import numpy as np
import torch
from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils.rich_utils import CONSOLE

from reliable_depth import checkpoints
from reliable_depth.io import DataError

KILL_ENV = "RELIABLE_DEPTH_KILL_AT"
TMP_DIR = ".checkpoint_tmp"


def _kill_point(where: str, step: int) -> None:
    """SIGKILL this process if RELIABLE_DEPTH_KILL_AT names this point of this step's save (tests only)."""
    spec = os.environ.get(KILL_ENV)
    if spec and spec == f"{where}:{step}":
        os.kill(os.getpid(), signal.SIGKILL)


def _rng_state() -> Dict:
    np_state = np.random.get_state()
    return {
        "python": random.getstate(),
        # numpy's state holds an ndarray, which weights-only loading refuses; a tensor and plain numbers load.
        "numpy": [np_state[0], torch.from_numpy(np_state[1].copy()), *[float(x) for x in np_state[2:]]],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def _set_rng_state(state: Dict) -> None:
    random.setstate(_as_tuple(state["python"]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), int(pos), int(has_gauss), float(cached)))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def remove_orphans(tmp_dir: Path) -> None:
    """Delete what a killed save left in `tmp_dir`: one process writes a run folder at a time (the output folder's
    lock), so any temporary file there when a save starts is an orphan."""
    if tmp_dir.is_dir():
        for orphan in tmp_dir.glob("*.tmp"):
            orphan.unlink(missing_ok=True)


def canonical(obj):
    """`obj` with every dict, list and tuple rebuilt and every string interned: pickle writes an object seen before
    as a back-reference, so the bytes of equal states would differ with which equal strings or containers happen to
    be one object (a key read back from a checkpoint is a new string, a default argument's tuple is shared)."""
    if isinstance(obj, dict):
        out = type(obj)((canonical(k), canonical(v)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):  # a module state_dict's versions (an OrderedDict attribute)
            out._metadata = canonical(obj._metadata)
        return out
    if type(obj) in (list, tuple):
        return type(obj)(canonical(v) for v in obj)
    return sys.intern(obj) if type(obj) is str else obj


def write_checkpoint(state: Dict, path: Path, tmp_dir: Path, before_rename: Callable[[], None] = lambda: None) -> None:
    """torch.save `state` to `path` atomically, with bytes that depend only on the content.

    torch.save names every zip entry after the file it writes to (`step-000000029.<random>/data.pkl` for a temporary
    name); written through a file object the entries are named `archive/...` whatever the file is called, and the
    state is pickled in `canonical` form, so two checkpoints of identical state have one sha256. The temporary file
    lives in `tmp_dir` beside nerfstudio_models/, not in it (nerfstudio parses every name there as a step); same
    filesystem, so the rename is atomic.
    """
    tmp_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f"{path.stem}.", suffix=".tmp", dir=tmp_dir)
    try:
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(canonical(state), f)
        except (RuntimeError, OSError) as err:  # a full disk surfaces as torch's "unexpected pos ..."
            free = shutil.disk_usage(tmp_dir).free
            raise DataError(f"{path}: could not write the checkpoint ({free} bytes free): {err}") from None
        before_rename()  # the temporary file is complete but not yet renamed
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _as_tuple(x):
    return tuple(_as_tuple(v) for v in x) if isinstance(x, (list, tuple)) else x


SAMPLER_COUNTERS = ("_step", "_steps_since_update")
"""nerfstudio's ProposalNetworkSampler trains its proposal networks when _steps_since_update exceeds its schedule
at _step (and always while _step < 10): two counters outside the state_dict that step_cb advances every step."""


def _samplers(model: torch.nn.Module):
    """(name, module) of every submodule that keeps the proposal sampler's step counters."""
    return [
        (n, m) for n, m in model.named_modules() if all(isinstance(getattr(m, a, None), int) for a in SAMPLER_COUNTERS)
    ]


def _sampler_counters(model: torch.nn.Module) -> Dict[str, Dict[str, int]]:
    return {n: {a: int(getattr(m, a)) for a in SAMPLER_COUNTERS} for n, m in _samplers(model)}


@dataclass
class ReliableTrainerConfig(TrainerConfig):
    """nerfstudio's TrainerConfig with atomic checkpoints and exact resumes (reliable_depth.trainer)."""

    _target: Type = field(default_factory=lambda: ReliableTrainer)
    keep_checkpoints: int = 2
    """Finished checkpoints kept (the newest ones); 2 leaves one to fall back to if the newest is unreadable."""


class ReliableTrainer(Trainer):
    """Trainer whose checkpoints are written atomically and whose resumes continue the interrupted run exactly."""

    config: ReliableTrainerConfig

    def _extra_state(self) -> Dict:
        extra: Dict = {"rng": _rng_state()}
        dm = self.pipeline.datamanager
        if hasattr(dm, "train_unseen_cameras"):
            extra["train_unseen_cameras"] = [int(i) for i in dm.train_unseen_cameras]
        # FullImageDatamanager refills its camera queue from its own random.Random (seeded once, at setup): without
        # its state a resumed run draws the first refill's order again.
        if isinstance(getattr(dm, "random_generator", None), random.Random):
            extra["camera_sampling_rng"] = dm.random_generator.getstate()
        model = self.pipeline.model
        if isinstance(getattr(model, "strategy_state", None), dict):
            extra["strategy_state"] = model.strategy_state
        extra["sampler_counters"] = _sampler_counters(model)
        return extra

    def _restore_extra_state(self, extra: Dict) -> None:
        _set_rng_state(extra["rng"])
        dm = self.pipeline.datamanager
        if "train_unseen_cameras" in extra and hasattr(dm, "train_unseen_cameras"):
            dm.train_unseen_cameras = list(extra["train_unseen_cameras"])
        if "camera_sampling_rng" in extra and isinstance(getattr(dm, "random_generator", None), random.Random):
            dm.random_generator.setstate(_as_tuple(extra["camera_sampling_rng"]))
        model = self.pipeline.model
        if "strategy_state" in extra and isinstance(getattr(model, "strategy_state", None), dict):
            model.strategy_state.update(
                {k: (v.to(model.device) if torch.is_tensor(v) else v) for k, v in extra["strategy_state"].items()}
            )
        samplers = dict(_samplers(model))
        for name, counters in extra.get("sampler_counters", {}).items():
            for attr, value in counters.items():
                setattr(samplers[name], attr, int(value))

    def save_checkpoint(self, step: int) -> None:
        """nerfstudio's checkpoint content plus the run state, written atomically; older checkpoints pruned."""
        _kill_point("before", step)
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        ckpt_path: Path = self.checkpoint_dir / checkpoints.name(step)
        state = {
            "step": step,
            "pipeline": self.pipeline.module.state_dict()
            if hasattr(self.pipeline, "module")
            else self.pipeline.state_dict(),
            "optimizers": {k: v.state_dict() for (k, v) in self.optimizers.optimizers.items()},
            "schedulers": {k: v.state_dict() for (k, v) in self.optimizers.schedulers.items()},
            "scalers": self.grad_scaler.state_dict(),
            "reliable_depth": self._extra_state(),
        }
        tmp_dir = self.checkpoint_dir.parent / TMP_DIR
        remove_orphans(tmp_dir)
        write_checkpoint(state, ckpt_path, tmp_dir, lambda: _kill_point("during", step))
        keep = 1 if self.config.save_only_latest_checkpoint else max(1, self.config.keep_checkpoints)
        checkpoints.rotate(self.checkpoint_dir, keep)
        _kill_point("after", step)

    def _load_checkpoint(self) -> None:
        """nerfstudio's loading (load_dir / load_step or load_checkpoint) plus the run state saved with it."""
        if self.config.load_dir is None and self.config.load_checkpoint is None:
            CONSOLE.print("No Nerfstudio checkpoint to load, so training from scratch.")
            return
        if self.config.load_dir is not None:
            step: Optional[int] = self.config.load_step
            if step is None:
                found = checkpoints.steps(self.config.load_dir)
                if not found:
                    raise FileNotFoundError(f"{self.config.load_dir}: no step-*.ckpt to resume from")
                step = found[-1]
            load_path = Path(self.config.load_dir) / checkpoints.name(step)
        else:
            load_path = Path(self.config.load_checkpoint)
        loaded = torch.load(load_path, map_location="cpu")
        self._start_step = loaded["step"] + 1
        self.pipeline.load_pipeline(loaded["pipeline"], loaded["step"])
        self.optimizers.load_optimizers(loaded["optimizers"])
        if "schedulers" in loaded and self.config.load_scheduler:
            self.optimizers.load_schedulers(loaded["schedulers"])
        self.grad_scaler.load_state_dict(loaded["scalers"])
        extra = loaded.get("reliable_depth")
        if extra is not None:
            self._restore_extra_state(extra)
        CONSOLE.print(f"Done loading Nerfstudio checkpoint from {load_path}")


def as_reliable(config: TrainerConfig) -> ReliableTrainerConfig:
    """The same trainer settings under ReliableTrainerConfig (fields copied, nothing else changed)."""
    if isinstance(config, ReliableTrainerConfig):
        return config
    import dataclasses

    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name != "_target"}
    return ReliableTrainerConfig(**values)
