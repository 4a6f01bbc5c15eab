"""The protocol's trainings: `TrainConfig` (+ the supervised model's depth settings) -> nerfstudio's TrainerConfig,
a training that resumes only its own key's checkpoints, and ns-eval's computation."""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

from reliable_depth import checkpoints
from reliable_depth.io import DataError, code_identity, read_json, relative, write_json
from reliable_depth.protocol.config import TrainConfig
from reliable_depth.protocol.graph import Log, checked_key, holds

TRAIN_KEY_FILE = "train_key.json"
"""A model folder's claim: the stage key of the training that writes it. It must stay a file of the folder: the graph
records a training only when it finishes, and a half-finished one (killed, with checkpoints) must resume only under
its own key. It is the graph's key with what it is the digest of (Job.key and Job.basis; graph.checked_key: a key its
basis does not derive is no claim), and `_folder_key` reads it after the graph's record: a folder that holds the
recorded training's checkpoint with its recorded hash is that record's key's, whatever the file says (a deleted or
edited train_key.json is written again from the record)."""
Recorded = Optional[Tuple[str, Dict[str, str]]]
"""The training stage's previous graph record, as `_folder_key` reads it: (its key, {output file relative to the model
folder: sha256}) (graph.recorded_below)."""
TIMING_FILE = "timing.json"


def trainer_config(
    train: TrainConfig,
    scene: Path,
    out_dir: Path,
    device: str,
    lam: Optional[float] = None,
    model: Optional[Dict[str, Any]] = None,
    mask: Optional[str] = None,
    depth_dir: Optional[str] = None,
):
    """The (reliable) TrainerConfig of a training on `device` (resolved: cpu, cuda or cuda:N), writing into
    out_dir/METHOD/run/{config.yml,nerfstudio_models/}.

    `lam` (supervision.lam) makes it the depth-supervised model, with `model` (its depth settings,
    `SupervisionConfig.model_settings`: checked once, when the protocol starts), the mask and the aligned prior in
    `depth_dir`. Without it, the RGB-only model (depth-lambda 0, no depth target read: it depends on neither the prior
    nor the alignment)."""
    from reliable_depth.method_configs import mipnerf360_masked_config, splatfacto_masked_config
    from reliable_depth.trainer import as_reliable

    make = splatfacto_masked_config if train.method == "splatfacto-masked" else mipnerf360_masked_config
    config = as_reliable(make(train.iters))
    config.machine.device_type = device.split(":", maxsplit=1)[0]
    config.machine.seed = train.seed
    if device == "cpu":
        config.mixed_precision = False
    config.vis = "tensorboard"
    out_dir = Path(out_dir)
    config.output_dir = out_dir.parent
    config.experiment_name = out_dir.name
    config.method_name = train.method
    config.relative_model_dir = Path(checkpoints.MODELS_DIR)
    config.timestamp = "run"
    config.steps_per_save = train.save_every
    config.steps_per_eval_image = config.steps_per_eval_all_images = train.iters + 1  # evaluation is its own stage
    config.steps_per_eval_batch = train.iters + 1
    config.save_only_latest_checkpoint = False  # ReliableTrainer keeps the newest two (and the pinned ones)
    dataparser = config.pipeline.datamanager.dataparser
    config.pipeline.datamanager.data = Path(scene)
    dataparser.depth_dir = depth_dir if lam is not None else None
    dataparser.mask_name = mask
    model_config = config.pipeline.model
    if train.method == "splatfacto-masked":
        random = train.init == "random"
        model_config.random_init = random
        dataparser.load_3D_points = not random
        if random:
            model_config.num_random, model_config.random_scale = train.random_points, train.random_scale
    for name, value in (model or {}).items():
        setattr(model_config, name, value)
    model_config.depth_lambda = 0.0 if lam is None else lam
    train.apply_options(config)
    return config


@contextlib.contextmanager
def own_event_writers() -> Iterator[None]:
    """Give one training nerfstudio's event writers to itself, and close them after it.

    nerfstudio keeps its writers in a module-level list that every Trainer.setup appends to and nothing empties: in
    a process that trains several runs (this pipeline, a sweep) each later run would also log into every earlier
    run's tensorboard file and print one progress table per earlier run, a cost that grows run by run.
    """
    import nerfstudio.configs.base_config  # noqa: F401  (writer and base_config import each other; this order works)
    from nerfstudio.utils import writer

    saved = list(writer.EVENT_WRITERS)
    writer.EVENT_WRITERS.clear()
    try:
        yield
    finally:
        for w in writer.EVENT_WRITERS:
            if getattr(w, "tb_writer", None) is not None:
                w.tb_writer.close()
        writer.EVENT_WRITERS[:] = saved
        writer.EVENT_STORAGE.clear()


STALE = ".stale-"
"""A model folder trained under another key is set aside as <folder>.stale-<its key[:10]>."""


def _claim(
    out_dir: Path, key: str, log: Log, keep_stale: int = 2, recorded: Recorded = None, basis: Optional[Dict] = None
) -> None:
    """out_dir is this key's: a folder trained under another key is set aside to out_dir.stale-<its key>; a folder
    this key set aside earlier comes back (its training resumes instead of starting over); beyond the newest
    `keep_stale` set-aside folders, the older ones are deleted. Whose a folder is: `_folder_key`; `basis`: what the
    key is the digest of (graph.Job.basis), kept with it."""
    key_file = out_dir / TRAIN_KEY_FILE
    if out_dir.exists() and any(out_dir.iterdir()):
        old = _folder_key(out_dir, recorded)
        if old != key:
            stale = out_dir.with_name(f"{out_dir.name}{STALE}{old[:10]}")
            if stale.exists():  # an older set-aside of the same key: this one went further
                shutil.rmtree(stale)
            os.replace(out_dir, stale)
            os.utime(stale)  # its time is when it was set aside: the newest set-aside are kept
            log(f"       {out_dir} held a training of another key ({old[:10]}); moved to {stale.name}")
    mine = out_dir.with_name(f"{out_dir.name}{STALE}{key[:10]}")
    if not (out_dir.exists() and any(out_dir.iterdir())) and mine.is_dir() and _folder_key(mine, recorded) == key:
        if out_dir.exists():
            out_dir.rmdir()
        os.replace(mine, out_dir)
        log(f"       {mine.name} is a training of this key: taken back, it resumes from its newest checkpoint")
    _prune_stale(out_dir, keep_stale, log)
    write_json(key_file, {"key": key, **({"basis": basis} if basis is not None else {})})


def _folder_key(folder: Path, recorded: Recorded = None) -> str:
    """The key of the training `folder` holds: the graph record's (`recorded`) when the folder holds its recorded
    checkpoint with its recorded hash (train_key.json is then written again from it if it says otherwise); else
    train_key.json's (a half-finished training: the graph has no record of it yet); else "unkeyed"."""
    path = folder / TRAIN_KEY_FILE
    try:
        written = (checked_key(read_json(path)) if path.exists() else None) or "unkeyed"
    except DataError:
        written = "unkeyed"
    if recorded is not None and holds(folder, recorded[1]):
        if written != recorded[0]:
            write_json(path, {"key": recorded[0]})
        return recorded[0]
    return written


def stale_folders(out_dir: Path) -> List[Path]:
    """The set-aside trainings beside out_dir, newest first."""
    found = [p for p in out_dir.parent.glob(f"{out_dir.name}{STALE}*") if p.is_dir()]
    return sorted(found, key=lambda p: p.stat().st_mtime_ns, reverse=True)


def _prune_stale(out_dir: Path, keep: int, log: Log) -> None:
    for old in stale_folders(out_dir)[max(0, keep) :]:
        shutil.rmtree(old)
        log(f"       {old.name} removed (train.keep_stale {keep}: only the newest set-aside trainings are kept)")


def clean(run: Path) -> List[Path]:
    """What `reliable-depth clean RUN` removes below a run or sweep folder: set-aside trainings (*.stale-*), torn
    checkpoints and temporary files of killed saves. Returns the removed paths."""
    from reliable_depth.trainer import TMP_DIR

    run = Path(run)
    if not run.is_dir():
        raise DataError(f"{run}: run folder not found")
    found = [p for p in run.rglob(f"*{STALE}*") if p.is_dir() and STALE in p.name]
    found += [p for p in run.rglob(checkpoints.TORN_DIR) if p.is_dir()]
    found += [p for p in run.rglob(f"{TMP_DIR}/*.tmp") if p.is_file()]
    removed = []
    for path in sorted(set(found)):
        if path.exists():  # not already gone with a folder above it
            shutil.rmtree(path) if path.is_dir() else path.unlink()
            removed.append(path)
    return removed


def train(
    config,
    key: str,
    stale: List[Path] = (),
    log: Log = print,
    keep_stale: int = 2,
    recorded: Recorded = None,
    basis: Optional[Dict] = None,
) -> Path:
    """Train a TrainerConfig (from `trainer_config`), or resume the same key's run from its newest readable
    checkpoint; returns the run's config.yml.

    `key` (the stage key: settings and the content of every file the training reads) is kept in
    out_dir/train_key.json; `stale` are recorded checkpoints whose content changed since: they are set aside and the
    training resumes from the newest one left. config.yml is written without load_step, so ns-eval, ns-viewer and
    the protocol's loader take the newest checkpoint (the rotation may delete the one a resume started from).
    `recorded`: the stage's previous graph record (`Recorded`), which says whose a model folder is before its
    train_key.json does; `basis`: what `key` is the digest of (graph.Job.basis), kept in train_key.json with it.
    """
    from nerfstudio.scripts.train import _set_random_seed

    from reliable_depth.compat import register_prebuilt_gsplat

    register_prebuilt_gsplat()
    out_dir = Path(config.output_dir) / config.experiment_name
    _claim(out_dir, key, log, keep_stale, recorded, basis)
    base = Path(config.get_base_dir())
    for path in stale:
        if path.is_file() and path.parent == base / checkpoints.MODELS_DIR:
            checkpoints.set_aside(path, "differs from the recorded checkpoint", log)
    from reliable_depth.trainer import TMP_DIR, remove_orphans

    remove_orphans(base / TMP_DIR)  # what a save killed in an earlier process left (its next save would too)
    found = checkpoints.resumable_steps(base, log)
    iters = config.max_num_iterations
    if found and found[-1] >= iters - 1:
        return base / "config.yml"
    config.save_config()  # before load_step is set
    if found:
        config.load_dir = base / checkpoints.MODELS_DIR
        config.load_step = found[-1]
        config.max_num_iterations = iters - (found[-1] + 1)
        log(f"       resuming {base.name} of {out_dir.name} from step {found[-1]}")
    _set_random_seed(config.machine.seed)
    with own_event_writers():
        t0 = time.perf_counter()
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        t1 = time.perf_counter()
        trainer.train()
    seconds = {
        "setup": t1 - t0,
        "train_and_save": time.perf_counter() - t1,
        "iterations": config.max_num_iterations,
        "code": code_identity(),
    }
    import torch

    if torch.cuda.is_available() and config.machine.device_type == "cuda":
        seconds["peak_gpu_memory_bytes"] = int(torch.cuda.max_memory_allocated())
    write_json(base / TIMING_FILE, seconds)
    return base / "config.yml"


def evaluate(config_path: Path, out_json: Path, images_dir: Optional[Path] = None) -> Dict:
    """ns-eval's computation for a run: mean and std of the test-view metrics, plus the eval images."""
    from reliable_depth.protocol.graph import file_hash

    t0 = time.perf_counter()
    config, pipeline, checkpoint, _ = checkpoints.load_pipeline(Path(config_path))
    t1 = time.perf_counter()
    metrics = pipeline.get_average_eval_image_metrics(output_path=images_dir, get_std=True)
    record = {
        "experiment_name": config.experiment_name,
        "method_name": config.method_name,
        "checkpoint": relative(checkpoint, Path(out_json).parent),
        "checkpoint_sha256": file_hash(checkpoint),
        "results": metrics,
        "seconds": {"load": t1 - t0, "metrics_and_images": time.perf_counter() - t1},
    }
    write_json(out_json, record)
    return record
