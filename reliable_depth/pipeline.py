"""Step 3 and the whole protocol: prior -> alignment -> RGB-only model -> mask -> validation -> supervised model -> eval.

The settings are one tree, a dataclass per stage (`PriorConfig`, `AlignConfig`, `MaskConfig`, `ValidationConfig`,
`TrainConfig`, `SupervisionConfig`) nested in `PipelineConfig`; the `pipeline` command takes it as nested flags
(`--prior.backend`, `--mask.tau`, `--supervision.lam`) and sweeps decode the same classes from YAML.

`run_protocol` is the one protocol that `pipeline`, `sweep` and `demo` call. Every stage has a key: a hash of the
settings that change its output, the keys of the stages it reads and a fingerprint (names, sizes, mtimes) of the
input files it reads. A stage is skipped only when RUN/manifest.json holds the same key and its outputs are still the
files that were recorded (same fingerprint); otherwise it runs again. Outputs a run derives inside the scene are
named by their key (SCENE/aligned/<key>/, SCENE/masks/<method>-<key>-..., SCENE/renders/<key>/), so two runs with
different settings never overwrite each other. A training whose key changed never resumes the other setting's
checkpoints: its old folder is moved aside (RUN/rgb.stale-<key>) and it starts fresh. A killed training resumes from
its newest readable checkpoint (written atomically; see reliable_depth/trainer.py).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Literal, Optional, Tuple, Union

import tyro

from reliable_depth.data.scene import Scene, fingerprint
from reliable_depth.decode import field_types, to_plain
from reliable_depth.io import DataError, ensure_writable_dir, json_number, read_json, write_json

Method = Literal["splatfacto-masked", "mipnerf360-masked"]
METHODS = ("splatfacto-masked", "mipnerf360-masked")
Log = Callable[[str], None]


def settings_key(settings: Any) -> str:
    return hashlib.sha1(json.dumps(to_plain(settings), sort_keys=True, default=str).encode()).hexdigest()[:16]


def _rel(path: Path, base: Path) -> str:
    """`path` relative to `base` when below it (records that move with their folder), else absolute."""
    path, base = Path(path).resolve(), Path(base).resolve()
    try:
        return str(path.relative_to(base))
    except ValueError:
        return str(path)


def _abs(path: str, base: Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() else Path(base).resolve() / p


# ---------------------------------------------------------------------------------------------------------------
# Settings, one dataclass per stage


@dataclass
class PriorConfig:
    """Stage 1: the monocular network (skipped when SCENE/priors/NAME holds a complete run from the same network)."""

    backend: Literal["pydnet", "depth-anything-v2", "precomputed"] = "pydnet"
    """pydnet (shipped PyDNet-KITTI), depth-anything-v2 (local weights), or precomputed: maps that `reliable-depth
    prior --backend precomputed` already wrote under SCENE/priors/NAME."""
    checkpoint: Optional[Path] = None
    """Weights for the backend (a .tflite for pydnet, a Hugging Face folder for depth-anything-v2)."""
    model: str = "small"
    """Depth Anything V2 variant when no checkpoint (small, base, large, metric-outdoor-*)."""
    name: Optional[str] = None
    """Which SCENE/priors/NAME (default: the backend's name)."""

    def folder_name(self) -> str:
        return self.name or self.backend

    def check_files(self, where: str = "prior") -> None:
        """The checkpoint exists (checked before a run starts; a config may name weights of another machine)."""
        if self.checkpoint is not None and not Path(self.checkpoint).exists():
            raise DataError(f"{where}.checkpoint: {self.checkpoint} not found")

    def setup(self, device: str):
        """Build the backend on `device` (Depth Anything V2 runs on the run's GPU when there is one)."""
        from reliable_depth.prior import DepthAnythingV2Backend, PyDNetBackend

        if self.backend == "pydnet":
            return PyDNetBackend(self.checkpoint)
        if self.backend == "depth-anything-v2":
            return DepthAnythingV2Backend(self.checkpoint, self.model, device=device)
        raise DataError(
            f"prior.backend: {self.backend!r} cannot run inside the pipeline; run `reliable-depth prior --backend "
            f"precomputed` first and pass prior.name"
        )

    def check(self, where: str = "prior") -> None:
        if self.backend == "precomputed" and not self.name:
            raise DataError(f"{where}.name: required with backend precomputed (which SCENE/priors/NAME to use)")


@dataclass
class AlignConfig:
    """Stage 2: the per-image scale and shift to the metric anchors."""

    space: Optional[Literal["depth", "disparity"]] = None
    """Alignment space (default: from the prior's sense)."""
    fit: Literal["lsq", "robust"] = "lsq"
    """lsq: closed-form least squares (the paper); robust: median/MAD start + Tukey IRLS."""
    max_depth: float = 80.0
    """Clip of the aligned prior (metres for LiDAR anchors, COLMAP units for COLMAP anchors)."""
    anchors: str = "lidar_depth"
    """Anchor folder of the scene: lidar_depth (prepare-kitti) or colmap_depth (colmap-anchors)."""
    bound_shift: bool = False
    """Disparity space only: bound the shift at 1/max_depth, so the fit can reach max_depth (a free fit's positive
    shift t caps the aligned depth at 1/t: about 12 m for PyDNet-KITTI on KITTI)."""
    beyond_reach: Optional[float] = None
    """Leave out the far band the prior cannot reach: per frame, the pixels aligned at or beyond the nearest depth
    from which more than this share of the anchors lie beyond the map's largest depth (e.g. 0.5) are written as 0,
    never supervised (alignment.json: reach_depth, left_out_fraction). None: every pixel kept."""

    def check(self, where: str = "align") -> None:
        if not (math.isfinite(self.max_depth) and self.max_depth > 0):
            raise DataError(f"{where}.max_depth: must be a finite number > 0, got {self.max_depth!r}")
        if self.bound_shift and self.space == "depth":
            raise DataError(f"{where}.bound_shift: bounds the shift of a disparity-space fit; space is depth")
        if self.beyond_reach is not None and not 0 < self.beyond_reach < 1:
            raise DataError(f"{where}.beyond_reach: must be a share in (0, 1), got {self.beyond_reach!r}")

    def options(self) -> Dict:
        """The far-range options as align_scene takes them."""
        return {"bound_shift": self.bound_shift, "beyond_reach": self.beyond_reach}


@dataclass
class MaskConfig:
    """Stage 4: the fixed reliability mask from the RGB-only model's training-view renders."""

    tau: Union[float, Literal["auto"]] = 0.18
    """Threshold on e = mean_c |I_hat - I| in (0, 1] (1 = global supervision), or auto (chosen on the training
    views, see docs/pipeline.md)."""
    kind: Literal["low", "high", "random", "dim"] = "low"
    """low: e < tau; high / random: the same pixel count from the highest errors / at random; dim: the static
    depth-inconsistency proxy (docs/masks.md)."""
    seed: int = 0
    """Seed of kind random."""

    def check(self, where: str = "mask") -> None:
        if self.tau != "auto" and not (
            isinstance(self.tau, (int, float)) and not isinstance(self.tau, bool) and 0 < float(self.tau) <= 1
        ):
            raise DataError(f"{where}.tau: must be in (0, 1] or 'auto', got {self.tau!r}")


@dataclass
class ValidationConfig:
    """Stage 5: the mask's validation against ground-truth depth, and the auto-tau criterion."""

    split: Literal["train", "test"] = "test"
    """Views of the mask validation table (a report; nothing is chosen from it)."""
    taus: Tuple[float, ...] = (0.14, 0.16, 0.18, 0.20, 0.22, 1.0)
    """Thresholds of the mask validation table."""
    auto_grid: Tuple[float, ...] = (0.10, 0.12, 0.14, 0.16, 0.18, 0.20, 0.22, 0.24, 0.26, 0.28, 0.30)
    """Candidate thresholds of tau auto."""
    auto_min_coverage: float = 0.9
    """tau auto keeps at least this share of the training views' ground-truth pixels inside the mask."""

    def check(self, where: str = "validation") -> None:
        for name in ("taus", "auto_grid"):
            for i, t in enumerate(getattr(self, name)):
                if not (isinstance(t, (int, float)) and math.isfinite(t) and 0 < t <= 1):
                    raise DataError(f"{where}.{name}[{i}]: {t!r} is not a threshold in (0, 1]")
        if not 0 < self.auto_min_coverage <= 1:
            raise DataError(f"{where}.auto_min_coverage: must be in (0, 1], got {self.auto_min_coverage!r}")


@dataclass
class TrainConfig:
    """What both trainings (RGB-only and supervised) share."""

    method: Method = "splatfacto-masked"
    """Backbone."""
    iters: int = 30000
    """Iterations of each training; Splatfacto's schedules follow (the paper: 50000)."""
    seed: int = 0
    """Training seed."""
    init: Literal["lidar", "random"] = "lidar"
    """splatfacto-masked's initialisation: lidar = the scene's seed points (prepare-kitti's LiDAR PLY: ground-truth
    geometry at the start); random = Splatfacto's random_init (random_points Gaussians uniform in a cube of side
    random_scale in scene units), which uses no ground-truth depth, as the paper claims. Ignored by
    mipnerf360-masked."""
    random_points: int = 50000
    """Gaussians of init random (Splatfacto's num_random)."""
    random_scale: float = 10.0
    """Side of init random's cube in scene units (Splatfacto's random_scale)."""
    device: Optional[str] = None
    """cuda or cpu (default: cuda when available)."""
    save_every: int = 2000
    """Checkpoint interval (a killed training resumes from its newest checkpoint)."""
    overrides: tyro.conf.Suppress[Dict[str, Any]] = field(default_factory=dict)
    """Dotted TrainerConfig paths set in both trainings, e.g. {"pipeline.model.num_downscales": 1} (sweeps)."""

    def resolved_device(self) -> str:
        if self.device:
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def check(self, where: str = "train") -> None:
        if self.method not in METHODS:
            raise DataError(f"{where}.method: unknown method {self.method!r} (choose from {', '.join(METHODS)})")
        for name in ("iters", "save_every", "random_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise DataError(f"{where}.{name}: must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise DataError(f"{where}.seed: must be a non-negative integer, got {self.seed!r}")
        if self.device not in (None, "cpu", "cuda") and not str(self.device).startswith("cuda:"):
            raise DataError(f"{where}.device: {self.device!r} is not cpu or cuda")
        if not (math.isfinite(self.random_scale) and self.random_scale > 0):
            raise DataError(f"{where}.random_scale: must be > 0, got {self.random_scale!r}")


@dataclass
class SupervisionConfig:
    """The depth-supervised model: its weight and any other model setting it alone gets (the depth loss form...)."""

    lam: float = 0.1
    """Depth loss weight (the paper's lambda)."""
    model: Dict[str, str] = field(default_factory=dict)
    """Model-config fields of the supervised model only, by name, e.g. depth_loss pearson depth_trim 0.05 (every
    field of `ns-train METHOD --help`'s pipeline.model group; checked against the method's config)."""

    def check(self, where: str = "supervision") -> None:
        if isinstance(self.lam, bool) or not (isinstance(self.lam, (int, float)) and math.isfinite(self.lam)):
            raise DataError(f"{where}.lam: must be a finite number >= 0, got {self.lam!r}")
        if self.lam < 0:
            raise DataError(f"{where}.lam: must be a finite number >= 0, got {self.lam!r}")


def model_config_class(method: str):
    from reliable_depth.models.mipnerf360_masked import MipNerf360MaskedModelConfig
    from reliable_depth.models.splatfacto_masked import SplatfactoMaskedModelConfig

    return SplatfactoMaskedModelConfig if method == "splatfacto-masked" else MipNerf360MaskedModelConfig


def model_options(method: str, options: Dict[str, Any], where: str = "supervision.model") -> Dict[str, Any]:
    """Options checked against the method's model config: known field names, values of the field's type (strings
    from the command line are converted)."""
    from reliable_depth.decode import decode_value

    types = field_types(model_config_class(method))
    out = {}
    for name, value in options.items():
        key = name.replace("-", "_")
        if key not in types:
            close = sorted(k for k in types if k.startswith("depth") or k in ("random_init", "num_random"))
            raise DataError(f"{where}.{name}: {method} has no model setting {name!r} (depth settings: {close})")
        if key == "depth_lambda":
            raise DataError(f"{where}.{name}: set the depth weight with supervision.lam")
        out[key] = decode_value(types[key], _parse_scalar(value), f"{where}.{name}")
    return out


def _parse_scalar(value: Any) -> Any:
    """Command-line strings to YAML scalars ("0.05" -> 0.05, "true" -> True); other values unchanged."""
    if not isinstance(value, str):
        return value
    import yaml

    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError:
        return value
    return parsed if isinstance(parsed, (bool, int, float)) or parsed is None else value


@dataclass
class PipelineConfig:
    """The whole protocol on one scene: prior -> alignment -> RGB-only model -> mask at tau -> its evaluation and the
    mask's validation -> depth-supervised model from a fresh initialisation -> its evaluation. Resumable: finished
    stages are skipped; a stage whose settings or inputs changed runs again."""

    data: Path
    """Scene folder (prepare-kitti output, or any nerfstudio scene with anchors)."""
    output: Path = Path("runs/pipeline")
    """Run folder (manifest.json, rgb/, masked/, validation/, summary.json)."""
    prior: PriorConfig = field(default_factory=PriorConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)

    def check(self, where: str = "pipeline") -> None:
        for name in ("prior", "align", "train", "mask", "validation", "supervision"):
            getattr(self, name).check(name)
        self.prior.check_files("prior")
        model_options(self.train.method, self.supervision.model)
        if not (Path(self.data) / "transforms.json").exists():
            raise DataError(f"data: {self.data} is not a scene (no transforms.json); run prepare-kitti first")
        if self.train.init == "random" and self.train.method != "splatfacto-masked":
            raise DataError(
                "train.init: random applies to splatfacto-masked only (mipnerf360-masked has no seed points)"
            )


# ---------------------------------------------------------------------------------------------------------------
# Stage bookkeeping


class Manifest:
    """RUN/manifest.json: finished stages with their key, outputs, output fingerprint and wall time.

    Paths are stored relative to the manifest's folder, so a run folder can be moved or read from any directory.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.base = self.path.parent
        self.data = read_json(self.path) if self.path.exists() else {"stages": {}}

    def done(self, stage: str, key: str) -> Optional[Dict]:
        entry = self.data["stages"].get(stage)
        if entry is None or entry["key"] != key:
            return None
        paths = [_abs(p, self.base) for p in entry.get("paths", [])]
        if not all(p.exists() for p in paths) or fingerprint(paths) != entry.get("fingerprint"):
            return None
        return entry

    def record(self, stage: str, key: str, outputs: Dict, paths: List[Path], seconds: float) -> None:
        self.data["stages"][stage] = {
            "key": key,
            "outputs": outputs,
            "paths": [_rel(p, self.base) for p in paths],
            "fingerprint": fingerprint(paths),
            "seconds": seconds,
        }
        write_json(self.path, self.data)


def run_stage(manifest: Manifest, stage: str, key_parts: Dict, fn: Callable[[], Dict], log: Log = print) -> Dict:
    """Run `fn` unless the manifest holds this stage with the same key and unchanged outputs; returns the outputs
    (with "key" added, so that downstream keys include it).

    `fn` returns {"outputs": {...}, "paths": [files whose content must stay as recorded for the stage to count]}.
    """
    key = settings_key(key_parts)
    entry = manifest.done(stage, key)
    if entry is not None:
        log(f"[skip] {stage}: done ({entry['seconds']:.1f} s, key {key})")
        return {**entry["outputs"], "key": key}
    previous = manifest.data["stages"].get(stage)
    why = (
        ""
        if previous is None
        else (" (settings or inputs changed)" if previous["key"] != key else " (outputs changed)")
    )
    log(f"[run ] {stage}{why}")
    t = time.perf_counter()
    result = fn()
    seconds = time.perf_counter() - t
    manifest.record(stage, key, result["outputs"], result.get("paths", []), seconds)
    log(f"[done] {stage} in {seconds:.1f} s")
    return {**result["outputs"], "key": key}


# ---------------------------------------------------------------------------------------------------------------
# Training


@dataclass
class TrainSettings:
    """One training run of either method: everything that changes the trained model."""

    method: Method
    scene: Path
    iters: int
    depth_lambda: float
    mask_name: Optional[str]
    seed: int
    depth_dir: str = "depth_prior"
    init: Literal["lidar", "random"] = "lidar"
    random_points: int = 50000
    random_scale: float = 10.0
    model: Dict[str, Any] = field(default_factory=dict)
    """Model-config fields (checked by `model_options`)."""
    overrides: Dict[str, Any] = field(default_factory=dict)
    """Dotted config paths relative to the TrainerConfig, e.g. {"pipeline.model.num_downscales": 1}."""
    device: Optional[str] = None
    save_every: int = 2000

    def key_dict(self) -> Dict:
        d = to_plain(self)
        d["scene"] = str(Path(self.scene).resolve())
        d.pop("save_every")  # when checkpoints are written does not change the model
        if self.depth_lambda == 0:
            # An RGB-only model never reads its depth target: one baseline serves every prior and alignment.
            d["depth_dir"] = None
        return d


def trainer_config(s: TrainSettings, out_dir: Path):
    """The (reliable) TrainerConfig of a run, writing into out_dir/METHOD/run/{config.yml,nerfstudio_models/}."""
    import torch

    from reliable_depth.method_configs import mipnerf360_masked_config, splatfacto_masked_config
    from reliable_depth.trainer import as_reliable

    make = splatfacto_masked_config if s.method == "splatfacto-masked" else mipnerf360_masked_config
    config = as_reliable(make(s.iters))
    device = s.device or ("cuda" if torch.cuda.is_available() else "cpu")
    config.machine.device_type = device.split(":")[0]
    config.machine.seed = s.seed
    if device == "cpu":
        config.mixed_precision = False
    config.vis = "tensorboard"
    out_dir = Path(out_dir)
    config.output_dir = out_dir.parent
    config.experiment_name = out_dir.name
    config.method_name = s.method
    config.relative_model_dir = Path("nerfstudio_models")
    config.timestamp = "run"
    config.steps_per_save = s.save_every
    config.steps_per_eval_image = config.steps_per_eval_all_images = s.iters + 1  # evaluation is its own stage
    config.steps_per_eval_batch = s.iters + 1
    config.save_only_latest_checkpoint = False  # ReliableTrainer keeps the newest two
    config.pipeline.datamanager.data = Path(s.scene)
    config.pipeline.datamanager.dataparser.depth_dir = s.depth_dir
    config.pipeline.datamanager.dataparser.mask_name = s.mask_name
    model = config.pipeline.model
    if s.method == "splatfacto-masked":
        random = s.init == "random"
        model.random_init = random
        config.pipeline.datamanager.dataparser.load_3D_points = not random
        if random:
            model.num_random, model.random_scale = s.random_points, s.random_scale
    for name, value in s.model.items():
        setattr(model, name, value)
    model.depth_lambda = s.depth_lambda
    for dotted, value in s.overrides.items():
        target = config
        *parents, leaf = dotted.split(".")
        for p in parents:
            target = getattr(target, p)
        if not hasattr(target, leaf):
            raise DataError(f"override {dotted!r}: {type(target).__name__} has no field {leaf!r}")
        setattr(target, leaf, tuple(value) if isinstance(value, list) else value)
    return config


def run_dir(config) -> Path:
    return Path(config.get_base_dir())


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


TRAIN_KEY_FILE = "train_key.json"


def _readable_checkpoint(path: Path) -> bool:
    from reliable_depth.io import check_checkpoint

    try:
        check_checkpoint(path)
        return True
    except DataError:  # torn, truncated or not a checkpoint: do not resume from it
        return False


def train(s: TrainSettings, out_dir: Path, log: Log = print) -> Path:
    """Train (or resume the same settings' run from its newest readable checkpoint); returns the run's config.yml.

    The run's key (s.key_dict()) is kept in out_dir/train_key.json: a folder trained under another key is moved aside
    to out_dir.stale-<its key> and this training starts fresh.
    """
    from nerfstudio.scripts.train import _set_random_seed

    from reliable_depth.compat import register_prebuilt_gsplat
    from reliable_depth.trainer import checkpoint_steps

    register_prebuilt_gsplat()

    out_dir = Path(out_dir)
    key = settings_key(s.key_dict())
    key_file = out_dir / TRAIN_KEY_FILE
    if out_dir.exists() and any(out_dir.iterdir()):
        old = read_json(key_file).get("key") if key_file.exists() else "unkeyed"
        if old != key:
            stale = out_dir.with_name(f"{out_dir.name}.stale-{old[:10]}")
            n = 1
            while stale.exists():
                stale, n = out_dir.with_name(f"{out_dir.name}.stale-{old[:10]}-{n}"), n + 1
            os.replace(out_dir, stale)
            log(f"       {out_dir} held a training with other settings (key {old[:10]}); moved to {stale.name}")
    write_json(key_file, {"key": key, "settings": s.key_dict()})
    config = trainer_config(s, out_dir)
    base = run_dir(config)
    ckpts = base / "nerfstudio_models"
    steps = checkpoint_steps(ckpts)
    while steps and not _readable_checkpoint(ckpts / f"step-{steps[-1]:09d}.ckpt"):
        torn = ckpts / f"step-{steps[-1]:09d}.ckpt"
        # kept beside, not in, nerfstudio_models/: nerfstudio's loaders parse every file name there as a step
        (base / "torn_checkpoints").mkdir(exist_ok=True)
        os.replace(torn, base / "torn_checkpoints" / torn.name)
        log(f"       {torn.name} is torn or unreadable (moved to torn_checkpoints/); falling back")
        steps.pop()
    if steps:
        if steps[-1] >= s.iters - 1:
            return base / "config.yml"
        config.load_dir = ckpts
        config.load_step = steps[-1]
        config.max_num_iterations = s.iters - (steps[-1] + 1)
        log(f"       resuming {base.name} of {out_dir.name} from step {steps[-1]}")
    config.save_config()
    _set_random_seed(s.seed)
    with own_event_writers():
        t0 = time.perf_counter()
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        t1 = time.perf_counter()
        trainer.train()
    seconds = {"setup": t1 - t0, "train_and_save": time.perf_counter() - t1, "iterations": config.max_num_iterations}
    import torch

    if torch.cuda.is_available() and config.machine.device_type == "cuda":
        seconds["peak_gpu_memory_bytes"] = int(torch.cuda.max_memory_allocated())
    write_json(base / "timing.json", seconds)
    return base / "config.yml"


def final_checkpoint(config_path: Path, iters: int) -> Path:
    return Path(config_path).parent / "nerfstudio_models" / f"step-{iters - 1:09d}.ckpt"


def evaluate(config_path: Path, out_json: Path, images_dir: Optional[Path] = None) -> Dict:
    """ns-eval's computation for a run: mean and std of the test-view metrics, plus the eval images."""
    from reliable_depth.masks import load_pipeline

    t0 = time.perf_counter()
    config, pipeline, checkpoint, _ = load_pipeline(Path(config_path))
    t1 = time.perf_counter()
    metrics = pipeline.get_average_eval_image_metrics(output_path=images_dir, get_std=True)
    record = {
        "experiment_name": config.experiment_name,
        "method_name": config.method_name,
        "checkpoint": _rel(checkpoint, Path(out_json).parent),
        "results": metrics,
        "seconds": {"load": t1 - t0, "metrics_and_images": time.perf_counter() - t1},
    }
    write_json(out_json, record)
    return record


# ---------------------------------------------------------------------------------------------------------------
# The stages


def prior_stage(scene: Scene, manifest: Manifest, cfg: PriorConfig, device: str, log: Log = print) -> Dict:
    """Stage 1: raw prior maps of every image, keyed by the network's identity and the images' content (a finished
    SCENE/priors/NAME of the same network over the same images is reused without loading the network)."""
    from reliable_depth.prior import network_identity, prior_key, reusable_prior_key, run_prior

    name = cfg.folder_name()
    folder = scene.prior_dir(name)
    if cfg.backend == "precomputed":
        key = prior_key(scene.root, name)  # maps another tool wrote: they must be a complete, current run
    else:
        key = reusable_prior_key(scene.root, name, network_identity(cfg.backend, cfg.checkpoint, cfg.model))
        if key is None:
            log(f"[run ] prior ({cfg.backend} into {folder})")
            run_prior(scene.root, cfg.setup(device), name, overwrite=(folder / "prior.json").exists())
            key = prior_key(scene.root, name)
    record = read_json(folder / "prior.json")
    return {"folder": _rel(folder, manifest.base), "sense": record["sense"], "key": key}


def align_stage(scene: Scene, manifest: Manifest, cfg: AlignConfig, prior: Dict, pcfg: PriorConfig, log=print) -> Dict:
    """Stage 2: the aligned prior, into SCENE/aligned/<key>/ (its own folder per alignment key)."""
    from reliable_depth.alignment import align_scene

    anchors = scene.anchors_dir(cfg.anchors)
    if not anchors.is_dir():
        raise DataError(f"{anchors}: anchor folder not found (align.anchors {cfg.anchors!r})")
    parts = {"prior": prior["key"], "settings": to_plain(cfg), "anchors": fingerprint([anchors])}
    folder_name = scene.aligned_dir_name(settings_key(parts)[:12])

    def fn():
        rec = align_scene(
            scene.root,
            prior=pcfg.folder_name(),
            space=cfg.space,
            fit=cfg.fit,
            max_depth=cfg.max_depth,
            output=folder_name,
            anchors_dir=cfg.anchors,
            **cfg.options(),
        )
        o = rec["overall"]
        if not o["frames_ok"]:
            raise DataError(f"{scene.root}: no frame could be aligned (see {scene.root / folder_name}/alignment.json)")
        log(f"       alignment ({o['space']} space, {o['fit']}): MAE {o['mae']:.2f} over {o['frames_ok']} frames")
        outputs = {k: o.get(k) for k in ("space", "fit", "mae", "abs_rel", "rmse", "frames_ok")}
        return {"outputs": {**outputs, "depth_dir": folder_name}, "paths": [scene.root / folder_name]}

    return run_stage(manifest, "align", parts, fn, log)


def train_stage(
    manifest: Manifest, stage: str, s: TrainSettings, out_dir: Path, upstream: Dict, log: Log = print
) -> Dict:
    def fn():
        config_path = train(s, out_dir, log)
        ckpt = final_checkpoint(config_path, s.iters)
        if not ckpt.exists():
            raise RuntimeError(f"{ckpt}: training ended without its final checkpoint")
        return {
            "outputs": {"config": _rel(config_path, manifest.base), "checkpoint": _rel(ckpt, manifest.base)},
            "paths": [config_path, ckpt],
        }

    scene_inputs = fingerprint(Scene(Path(s.scene).resolve()).input_files())
    return run_stage(manifest, stage, {"train": s.key_dict(), "upstream": upstream, "scene": scene_inputs}, fn, log)


def eval_stage(manifest: Manifest, stage: str, trained: Dict, out_dir: Path, log: Log = print) -> Dict:
    def fn():
        out = Path(out_dir) / "eval.json"
        record = evaluate(_abs(trained["config"], manifest.base), out, Path(out_dir) / "eval_images")
        return {"outputs": {"eval": _rel(out, manifest.base), "results": record["results"]}, "paths": [out]}

    return run_stage(manifest, stage, {"trained": trained["key"]}, fn, log)


def mask_name_for(method: str, tau: float, kind: str, mask_seed: int, rgb_key: str) -> str:
    return f"{method}-{rgb_key[:8]}-{kind}-tau{tau:g}" + (f"-seed{mask_seed}" if kind == "random" else "")


def mask_stage(
    scene: Scene,
    manifest: Manifest,
    stage: str,
    method: str,
    rgb: Dict,
    tau: float,
    kind: str,
    mask_seed: int,
    depth_dir: str,
    log: Log = print,
) -> Dict:
    from reliable_depth.masks import build_mask

    name = mask_name_for(method, tau, kind, mask_seed, rgb["key"])
    parts = {"rgb": rgb["key"], "tau": tau, "kind": kind, "seed": mask_seed}
    if kind == "dim":
        parts["prior"] = depth_dir

    def fn():
        done = scene.mask_dir(name) / "mask.json"  # written last: its presence means a complete set of this key
        if done.exists():
            meta = read_json(done)
        else:
            meta = build_mask(Path(rgb["config"]), tau, name, kind, mask_seed, prior_dir=depth_dir)
        log(f"       mask {name}: {meta['overall_fraction']:.1%} of training pixels")
        return {
            "outputs": {"name": name, "fraction": meta["overall_fraction"], "tau": tau, "kind": kind},
            "paths": [scene.mask_dir(name)],
        }

    return run_stage(manifest, stage, parts, fn, log)


def auto_tau(
    scene: Scene, rgb_config: Path, depth_dir: str, grid: Tuple[float, ...], min_coverage: float = 0.9
) -> Dict:
    """Pick tau from the RGB-only model's training-view renders (never the test views).

    For each tau of the grid the low-error mask is laid over the training views' ground-truth pixels; among the taus
    that keep at least `min_coverage` of those pixels, the one with the largest MAE ratio (outside / inside) of the
    aligned prior wins. If no tau separates (ratio <= 1), tau = 1: the photometric error says nothing about the
    prior here, so the mask should not be used. The alignment was fitted to the same views' anchors, so the ratio
    is in-sample for the prior (it is a property of the mask, not a score of the model).
    """
    from reliable_depth.io import read_depth
    from reliable_depth.masks import load_renders, render_views, split_stats

    gt_dir = scene.ground_truth_dir()
    if gt_dir is None:
        raise DataError(f"{scene.root}: tau auto needs ground-truth depth ({scene.lidar_dir.name}/) for every image")
    folder, _ = render_views(rgb_config, "train")
    stems = scene.stems("train")
    errors, _ = load_renders(folder, "train", stems)
    prior = [read_depth(scene.root / depth_dir / f"{s}.npy") for s in stems]
    gt = [read_depth(gt_dir / f"{s}.npy") for s in stems]
    rows = [{"tau": t, **split_stats([e < t for e in errors], prior, gt)} for t in grid]

    keys = ("mask_fraction", "ratio", "mae_in", "mae_out")
    rows = [{"tau": r["tau"], **{k: json_number(r[k]) for k in keys}} for r in rows]  # n/a (NaN or None) -> None
    ok = [
        r
        for r in rows
        if r["mask_fraction"] is not None
        and r["mask_fraction"] >= min_coverage
        and r["ratio"] is not None
        and r["ratio"] > 1
    ]
    best = max(ok, key=lambda r: r["ratio"]) if ok else None
    return {
        "tau": best["tau"] if best else 1.0,
        "criterion": f"max MAE ratio on the training views with coverage >= {min_coverage}",
        "grid": [{k: r[k] for k in ("tau", "mask_fraction", "ratio", "mae_in", "mae_out")} for r in rows],
    }


def validate_stage(
    scene: Scene, manifest: Manifest, cfg: ValidationConfig, mask: Dict, depth_dir: str, out: Path, log: Log = print
) -> Dict:
    """Stage 5: the mask's validation tables, or n/a (one line) on a scene without ground-truth depth."""
    from reliable_depth.masks import validate_masks
    from reliable_depth.report import mask_validation_tables

    def fn():
        target = out / "validation" / "validation.json"
        if scene.ground_truth_dir() is None:
            log(f"       validation: n/a ({scene.root} has no ground-truth depth in {scene.lidar_dir.name}/)")
            write_json(target, {"status": "n/a", "reason": "no ground-truth depth", "mask": mask["name"]})
            return {"outputs": {"json": _rel(target, manifest.base), "status": "n/a"}, "paths": [target]}
        result = validate_masks(scene.root, mask["name"], cfg.split, cfg.taus, prior_dir=depth_dir)
        write_json(target, result)
        mask_validation_tables(result, out / "validation")
        return {"outputs": {"json": _rel(target, manifest.base), "status": "ok"}, "paths": [target]}

    parts = {"mask": mask["key"], "settings": to_plain(cfg), "prior": depth_dir}
    return run_stage(manifest, "validate", parts, fn, log)


# ---------------------------------------------------------------------------------------------------------------
# The protocol


@dataclass
class RunResult:
    """What the report reads about one trained model (RUN/<model>/result.json)."""

    scene: str
    scene_path: str
    method: str
    seed: int
    init: str
    tau: Optional[float]
    lam: float
    mask_kind: Optional[str]
    mask_seed: Optional[int]
    iters: int
    metrics: Dict
    mask_fraction: Optional[float] = None
    mask_name: Optional[str] = None
    tau_setting: Optional[str] = None
    """"auto" when tau was chosen by --mask.tau auto (tau holds the choice)."""
    variant: Optional[str] = None
    model: Dict = field(default_factory=dict)
    key: Optional[str] = None
    peak_gpu_memory_bytes: Optional[int] = None
    seconds_per_iteration: Optional[float] = None

    def write(self, path: Path) -> None:
        record = to_plain(self)
        record["lambda"] = record.pop("lam")
        record["scene_path"] = _rel(Path(self.scene_path), Path(path).parent)
        record["run"] = "."
        write_json(path, record)


def _scene_label(scene: Scene) -> str:
    meta = read_json(scene.transforms)
    return meta.get("reliable_depth", {}).get("sequence", scene.root.name)


def _timing(config_path: Path) -> Dict:
    p = Path(config_path).parent / "timing.json"
    return read_json(p) if p.exists() else {}


@dataclass
class ProtocolResult:
    rgb: Dict
    rgb_eval: Dict
    align: Dict
    tau: Optional[float] = None
    auto_tau: Optional[Dict] = None
    mask: Optional[Dict] = None
    validation: Optional[Dict] = None
    supervised: Optional[Dict] = None
    supervised_eval: Optional[Dict] = None


@dataclass
class Layout:
    """Where the protocol writes: the baseline's folder (its manifest, model/, eval, result.json; shared by every job
    of a sweep group) and, for a supervised run, the run folder (its manifest, validation/) with the supervised
    model's folder (model, eval, result.json)."""

    baseline: Path
    run: Optional[Path] = None
    supervised: Optional[Path] = None

    def supervised_dir(self) -> Path:
        assert self.run is not None
        return self.supervised or self.run / "model"


def run_protocol(
    cfg: PipelineConfig,
    layout: Layout,
    log: Log = print,
    variant: Optional[str] = None,
    masks_for_group: Tuple[Tuple[float, str, int], ...] = (),
) -> ProtocolResult:
    """The protocol: prior, alignment and the RGB-only model (and its evaluation) in `layout.baseline`; then, when
    `layout.run` is given, the mask, its validation, the supervised model and its evaluation.

    `masks_for_group` (tau, kind, seed): masks the baseline builds up front for the jobs that share it, so parallel
    jobs never write the same mask. Writes result.json beside every model it evaluates.
    """
    from reliable_depth.masks import loads_shared

    cfg.check()
    scene = Scene.at(cfg.data)
    base_dir = Path(layout.baseline)
    ensure_writable_dir(base_dir, "output")
    base_manifest = Manifest(base_dir / "manifest.json")
    t = cfg.train
    prior = prior_stage(scene, base_manifest, cfg.prior, t.resolved_device(), log)
    align = align_stage(scene, base_manifest, cfg.align, prior, cfg.prior, log)
    depth_dir = align["depth_dir"]
    common = dict(
        method=t.method,
        scene=scene.root,
        iters=t.iters,
        seed=t.seed,
        init=t.init,
        random_points=t.random_points,
        random_scale=t.random_scale,
        overrides=dict(t.overrides),
        device=t.device,
        save_every=t.save_every,
        depth_dir=depth_dir,
    )
    rgb_settings = TrainSettings(depth_lambda=0.0, mask_name=None, **common)
    rgb = train_stage(base_manifest, "train_rgb", rgb_settings, base_dir / "model", {}, log)
    rgb_config = _abs(rgb["config"], base_manifest.base)
    result = ProtocolResult(rgb=rgb, rgb_eval={}, align=align)
    label = _scene_label(scene)
    record = dict(scene=label, scene_path=str(scene.root), method=t.method, seed=t.seed, init=t.init, iters=t.iters)
    rgb_abs = {**rgb, "config": str(rgb_config)}
    # The RGB-only model's readers (its evaluation, the masks, auto tau, the validation) share one load of it.
    with loads_shared():
        result.rgb_eval = eval_stage(base_manifest, "eval_rgb", rgb, base_dir, log)
        written = base_dir / "result.json"
        if not (written.exists() and read_json(written).get("key") == rgb["key"]):  # jobs sharing it only read it
            RunResult(
                tau=None,
                lam=0.0,
                mask_kind=None,
                mask_seed=None,
                metrics=result.rgb_eval["results"],
                key=rgb["key"],
                **record,
                **_speed(rgb_config, t.iters),
            ).write(base_dir / "result.json")
        for tau, kind, seed in masks_for_group:
            stage = f"mask_{kind}_tau{tau:g}" + (f"_seed{seed}" if kind == "random" else "")
            mask_stage(scene, base_manifest, stage, t.method, rgb_abs, tau, kind, seed, depth_dir, log)
        if layout.run is None:
            return result
        out = Path(layout.run)
        ensure_writable_dir(out, "output")
        manifest = Manifest(out / "manifest.json")
        tau = cfg.mask.tau
        if tau == "auto":
            v = cfg.validation
            result.auto_tau = run_stage(
                manifest,
                "auto_tau",
                {"rgb": rgb["key"], "prior": depth_dir, "grid": v.auto_grid, "min": v.auto_min_coverage},
                lambda: {"outputs": auto_tau(scene, rgb_config, depth_dir, v.auto_grid, v.auto_min_coverage)},
                log,
            )
            tau = result.auto_tau["tau"]
            log(f"       auto tau = {tau:g} ({result.auto_tau['criterion']})")
        result.tau = float(tau)
        result.mask = mask_stage(
            scene, manifest, "mask", t.method, rgb_abs, float(tau), cfg.mask.kind, cfg.mask.seed, depth_dir, log
        )
        result.validation = validate_stage(scene, manifest, cfg.validation, result.mask, depth_dir, out, log)
    options = model_options(t.method, cfg.supervision.model)
    sup = TrainSettings(depth_lambda=cfg.supervision.lam, mask_name=result.mask["name"], model=options, **common)
    sup_dir = layout.supervised_dir()
    upstream = {"align": align["key"], "mask": result.mask["key"]}
    result.supervised = train_stage(manifest, "train_masked", sup, sup_dir / "model", upstream, log)
    result.supervised_eval = eval_stage(manifest, "eval_masked", result.supervised, sup_dir, log)
    written = sup_dir / "result.json"
    if written.exists() and read_json(written).get("key") == result.supervised["key"]:
        return result  # the record of this model is there already (a rerun rewrites nothing)
    RunResult(
        tau=result.tau,
        lam=cfg.supervision.lam,
        mask_kind=cfg.mask.kind,
        mask_seed=cfg.mask.seed if cfg.mask.kind == "random" else None,
        metrics=result.supervised_eval["results"],
        mask_fraction=result.mask["fraction"],
        mask_name=result.mask["name"],
        tau_setting="auto" if cfg.mask.tau == "auto" else None,
        variant=variant,
        model=options,
        key=result.supervised["key"],
        **record,
        **_speed(_abs(result.supervised["config"], manifest.base), t.iters),
    ).write(sup_dir / "result.json")
    return result


def _speed(config_path: Path, iters: int) -> Dict:
    timing = _timing(config_path)
    n = timing.get("iterations") or iters
    return {
        "peak_gpu_memory_bytes": timing.get("peak_gpu_memory_bytes"),
        "seconds_per_iteration": timing["train_and_save"] / n if "train_and_save" in timing and n else None,
    }


def run_pipeline(cfg: PipelineConfig, log: Log = print) -> Dict:
    """The whole protocol for one (tau, lambda) in one run folder; returns the summary written to RUN/summary.json.

    Layout: RUN/manifest.json (mask, validation, supervised stages), RUN/rgb/ (prior, alignment and RGB-only stages:
    manifest.json, model/, eval.json, result.json), RUN/masked/ (model/, eval.json, result.json), RUN/validation/.
    """
    out = Path(cfg.output)
    res = run_protocol(cfg, Layout(baseline=out / "rgb", run=out, supervised=out / "masked"), log)
    summary = {
        "settings": to_plain(cfg),
        "tau": res.tau,
        "auto_tau": res.auto_tau,
        "alignment": res.align,
        "rgb_only": res.rgb_eval["results"],
        "masked": res.supervised_eval["results"],
        "mask": res.mask,
        "validation": res.validation,
    }
    write_json(out / "summary.json", summary)
    return summary
