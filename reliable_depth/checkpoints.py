"""Checkpoints of a nerfstudio run folder: their names, the keep-N rotation, the torn/missing checks and loading.

A run folder is RUN_DIR/{config.yml, nerfstudio_models/step-NNNNNNNNN.ckpt, pinned_checkpoints.json}. The rotation
keeps the newest N checkpoints and never deletes a pinned one: the step config.yml's load_step names (older runs
saved it on resume) and every checkpoint an evaluation or a mask was made from (`pin`). Config files written here
have no load_step, so ns-eval / ns-viewer take the newest checkpoint.
"""

from __future__ import annotations

import os
import re
import zipfile
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Set, Tuple

from reliable_depth.io import DataError, read_json, write_json

MODELS_DIR = "nerfstudio_models"
TORN_DIR = "torn_checkpoints"
"""Beside, not in, nerfstudio_models/: nerfstudio's loaders parse every file name there as a step."""
PINS_FILE = "pinned_checkpoints.json"
STEP_CKPT = re.compile(r"step-(\d+)\.ckpt")


def name(step: int) -> str:
    return f"step-{step:09d}.ckpt"


def steps(folder: Path) -> List[int]:
    """Steps of the finished checkpoints in a nerfstudio_models folder, ascending (temporary files excluded)."""
    if not Path(folder).is_dir():
        return []
    return sorted(int(m.group(1)) for p in Path(folder).iterdir() if (m := STEP_CKPT.fullmatch(p.name)))


def final(config_path: Path, iters: int) -> Path:
    """The last checkpoint of a training of `iters` iterations (nerfstudio saves at step iters - 1)."""
    return Path(config_path).parent / MODELS_DIR / name(iters - 1)


def check(path: Path) -> None:
    """Check that `path` is a complete torch checkpoint that weights-only loading opens; DataError otherwise.

    torch.save writes a zip archive whose central directory is at the end, so a torn or truncated write loses it;
    each member's CRC catches damage inside; the weights-only unpickling (memory-mapped: storages are not read)
    catches an archive that is not a checkpoint. Cost: one read of the file, no tensor copies.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: torn or truncated checkpoint (empty file)")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != b"PK\x03\x04":
        raise DataError(f"{path}: not a checkpoint (not a torch zip archive)")
    try:
        with zipfile.ZipFile(path) as archive:
            if not any(n == "data.pkl" or n.endswith("/data.pkl") for n in archive.namelist()):
                raise DataError(f"{path}: not a checkpoint (a zip archive without data.pkl)")
            bad = archive.testzip()
    except (zipfile.BadZipFile, EOFError, OSError, zlib.error) as err:
        raise DataError(f"{path}: torn or truncated checkpoint ({err})") from err
    if bad is not None:
        raise DataError(f"{path}: torn or truncated checkpoint (member {bad} fails its CRC)")
    import torch

    try:
        torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as err:  # UnpicklingError for disallowed globals, RuntimeError for a malformed record
        # torch's message starts with advice to load unsafely; only its "WeightsUnpickler error" line is the cause.
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        cause = next((line for line in lines if "WeightsUnpickler error" in line), lines[0] if lines else repr(err))
        raise DataError(f"{path}: not a checkpoint that weights-only loading opens ({cause})") from err


def readable(path: Path) -> bool:
    try:
        check(path)
        return True
    except DataError:
        return False


def set_aside(path: Path, why: str, log=print) -> None:
    """Move a checkpoint out of nerfstudio_models/ into torn_checkpoints/ (nothing is deleted)."""
    path = Path(path)
    target = path.parent.parent / TORN_DIR / path.name
    target.parent.mkdir(exist_ok=True)
    os.replace(path, target)
    log(f"       {path.name} {why} (moved to {TORN_DIR}/)")


def resumable_steps(run_dir: Path, log=print) -> List[int]:
    """Steps left to resume from after moving torn or unreadable newest checkpoints aside."""
    folder = Path(run_dir) / MODELS_DIR
    found = steps(folder)
    while found and not readable(folder / name(found[-1])):
        set_aside(folder / name(found.pop()), "is torn or unreadable; falling back", log)
    return found


def _config_load_step(run_dir: Path) -> Optional[int]:
    """config.yml's load_step (read as text: no unpickling of the whole config on every save)."""
    path = Path(run_dir) / "config.yml"
    if not path.is_file():
        return None
    m = re.search(r"^load_step: (\d+)\s*$", path.read_text(errors="replace"), re.MULTILINE)
    return int(m.group(1)) if m else None


def pinned(run_dir: Path) -> Set[int]:
    """Steps the rotation must keep: config.yml's load_step and every pinned checkpoint."""
    pins = Path(run_dir) / PINS_FILE
    out = set(read_json(pins).get("steps", [])) if pins.is_file() else set()
    step = _config_load_step(run_dir)
    return out | ({step} if step is not None else set())


def pin(checkpoint: Path, reader: str) -> None:
    """Record that `reader` (an evaluation, a mask) was made from this checkpoint, so the rotation keeps it."""
    checkpoint = Path(checkpoint)
    m = STEP_CKPT.fullmatch(checkpoint.name)
    if m is None:
        return
    path = checkpoint.parent.parent / PINS_FILE
    record = read_json(path) if path.is_file() else {"steps": [], "readers": {}}
    step = int(m.group(1))
    if step not in record["steps"] or record["readers"].get(reader) != step:
        record["steps"] = sorted(set(record["steps"]) | {step})
        record["readers"][reader] = step
        write_json(path, record)


def rotate(folder: Path, keep: int) -> None:
    """Delete all but the newest `keep` checkpoints of a nerfstudio_models folder, never a pinned one."""
    folder = Path(folder)
    keep_steps = pinned(folder.parent)
    for old in steps(folder)[: -max(1, keep)]:
        if old not in keep_steps:
            (folder / name(old)).unlink(missing_ok=True)


def read_run_config(config_path: Path):
    """The TrainerConfig of a run's config.yml (what eval_setup reads), without setting anything up."""
    import yaml
    from nerfstudio.engine.trainer import TrainerConfig

    config_path = Path(config_path)
    if not config_path.is_file():
        raise DataError(f"{config_path}: run config not found")
    try:
        config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    except (yaml.YAMLError, UnicodeDecodeError, AttributeError, TypeError, ImportError) as err:
        raise DataError(f"{config_path}: not a readable nerfstudio run config ({err})") from err
    if not isinstance(config, TrainerConfig):
        raise DataError(f"{config_path}: not a nerfstudio run config (got {type(config).__name__})")
    return here(config, config_path)


def here(config, config_path: Path):
    """The config with its output folder where its config.yml now lies (a run folder that was moved)."""
    base = Path(config_path).resolve().parent
    if Path(config.get_base_dir()).resolve() != base:
        config.output_dir = base.parents[2]  # base = output_dir / experiment / method / timestamp
    return config


def repair_run_config(config_path: Path, scene: Optional[Path] = None, depth_dir: Optional[str] = None) -> bool:
    """Rewrite a run's config.yml when it names another folder than where it lies (a moved run folder: ns-eval and
    ns-viewer read output_dir from it), another scene than `scene` (moved with it), a load_step (the rotation
    may have removed that step) or another aligned-prior folder than `depth_dir` (a training skipped because its
    training views' maps are the same content in the current alignment's folder: its evaluation and ns-eval must read
    the current test maps, and the superseded folder may be deleted); True when it was rewritten."""
    import yaml

    from reliable_depth.io import write_text

    config_path = Path(config_path)
    config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    dm = config.pipeline.datamanager
    moved = Path(config.get_base_dir()).resolve() != config_path.resolve().parent
    other_scene = scene is not None and dm.data is not None and Path(dm.data).resolve() != Path(scene).resolve()
    parser = dm.dataparser
    other_depth = depth_dir is not None and getattr(parser, "depth_dir", None) not in (None, depth_dir)
    if not (moved or other_scene or other_depth or config.load_step is not None):
        return False
    config = here(config, config_path)
    config.load_dir, config.load_step = None, None
    if other_scene:
        dm.data = Path(scene).resolve()
    if other_depth:
        parser.depth_dir = depth_dir
    write_text(config_path, yaml.dump(config))
    return True


def run_checkpoint(config_path: Path, config=None) -> Path:
    """The checkpoint eval_setup will load for a run (its load_step, else the newest step-*.ckpt), checked with
    `check`: a missing, torn or foreign file is a DataError before the slow pipeline setup."""
    config = config if config is not None else read_run_config(config_path)
    folder = Path(config.get_checkpoint_dir())
    if not folder.is_dir():
        raise DataError(f"{folder}: checkpoint folder of {config_path} not found")
    names = sorted(p.name for p in folder.iterdir())
    # nerfstudio parses a step out of every name in the folder; anything else there breaks its loader.
    stray = [n for n in names if not STEP_CKPT.fullmatch(n)]
    if stray:
        raise DataError(f"{folder / stray[0]}: not a step-NNNNNNNNN.ckpt file in the checkpoint folder")
    if config.load_step is not None:
        path = folder / name(config.load_step)
    elif names:
        path = folder / name(steps(folder)[-1])
    else:
        raise DataError(f"{folder}: no checkpoint (step-*.ckpt) of {config_path}")
    check(path)
    return path


_LOADED: Optional[Dict] = None


@contextmanager
def loads_shared() -> Iterator[None]:
    """Inside the block, `load_pipeline` loads each checkpoint once: the mask, the RGB-only evaluation and the mask's
    validation read one model instead of loading it three times (about 0.3 s a load on the GPU at 1242x375). Nothing
    is kept after the block, so no model stays on the GPU during the next training."""
    global _LOADED
    outer = _LOADED
    _LOADED = {} if outer is None else outer
    try:
        yield
    finally:
        _LOADED = outer


def load_pipeline(config_path: Path) -> Tuple:
    """(config, pipeline, checkpoint path, step) of a trained run (either method), via nerfstudio's eval_setup, from
    wherever the run folder now is. The config and its checkpoint are checked first."""
    from nerfstudio.utils.eval_utils import eval_setup

    config_path = Path(config_path)
    checkpoint = run_checkpoint(config_path)
    st = checkpoint.stat()
    key = (str(config_path.resolve()), str(checkpoint), st.st_size, st.st_mtime_ns)
    if _LOADED is not None and key in _LOADED:
        return _LOADED[key]
    config, pipeline, path, step = eval_setup(
        config_path, test_mode="test", update_config_callback=lambda c: here(c, config_path)
    )
    loaded = (config, pipeline, Path(path), step)
    if _LOADED is not None:
        _LOADED[key] = loaded
    return loaded
