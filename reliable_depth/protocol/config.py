"""The protocol's settings: one tree, a dataclass per stage, nested in `PipelineConfig`.

The `pipeline` command takes it as nested flags (`--prior.backend`, `--mask.tau`, `--supervision.lam`), sweeps decode
the same classes from YAML, and each stage function takes its own config whole.

Defaults are the paper's setting: the MSE depth loss, lambda 0.1, tau 0.18, Splatfacto's random initialisation (no
ground-truth depth anywhere); the iterations are stock Splatfacto's 30000 (the paper: 50000). The study's recommended
recipe is configs/recommended.yaml (`reliable-depth sweep --config configs/recommended.yaml`, docs/study.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Literal, Optional, Tuple, Union

import tyro

from reliable_depth.data.scene import LIDAR_DIR
from reliable_depth.decode import field_types
from reliable_depth.io import DataError
from reliable_depth.masks import VALIDATION_TAUS
from reliable_depth.paper import PAPER_TAU

Method = Literal["splatfacto-masked", "mipnerf360-masked"]
METHODS = ("splatfacto-masked", "mipnerf360-masked")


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
    anchors: str = LIDAR_DIR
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

    def run(self, scene: Path, prior: Optional[str], output: str, num_anchors: Optional[int] = None, seed: int = 0):
        """`alignment.align_scene` with these settings (the one place they are unpacked); returns its record."""
        from reliable_depth.alignment import align_scene  # it checks the values itself, naming the flags

        return align_scene(
            scene,
            prior=prior,
            space=self.space,
            fit=self.fit,
            max_depth=self.max_depth,
            num_anchors=num_anchors,
            seed=seed,
            output=output,
            anchors_dir=self.anchors,
            bound_shift=self.bound_shift,
            beyond_reach=self.beyond_reach,
        )


@dataclass
class MaskConfig:
    """Stage 4: the fixed reliability mask from the RGB-only model's training-view renders (default: the paper's
    low-error mask at tau 0.18)."""

    tau: Union[float, Literal["auto"]] = PAPER_TAU
    """Threshold on e = mean_c |I_hat - I| in (0, 1] (1 = global supervision), or auto (chosen on the training
    views, see docs/pipeline.md). Default 0.18: the paper's."""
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
    taus: Tuple[float, ...] = VALIDATION_TAUS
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
    """What both trainings (RGB-only and supervised) share. Default init random: the paper's "no ground-truth depth"
    setting, and the recipe's (configs/recommended.yaml)."""

    method: Method = "splatfacto-masked"
    """Backbone."""
    iters: int = 30000
    """Iterations of each training; Splatfacto's schedules follow (the paper: 50000)."""
    seed: int = 0
    """Training seed."""
    init: Literal["lidar", "random"] = "random"
    """random (default; the paper's setting and the recipe's) = Splatfacto's random_init: random_points Gaussians
    uniform in a cube of side random_scale in scene units, no ground-truth depth used; lidar = the scene's seed
    points (prepare-kitti's LiDAR PLY: ground-truth geometry at the start), splatfacto-masked only.
    mipnerf360-masked has no seed points: random is what it always does."""
    random_points: int = 50000
    """Gaussians of init random (Splatfacto's num_random; the recipe: 10000)."""
    random_scale: float = 10.0
    """Side of init random's cube in scene units (Splatfacto's random_scale)."""
    device: Optional[str] = None
    """cuda or cpu (default: cuda when available)."""
    save_every: int = 2000
    """Checkpoint interval (a killed training resumes from its newest checkpoint)."""
    keep_stale: int = 2
    """Trainings of other settings kept beside a model folder (model.stale-<key>; the newest N, older ones deleted);
    one whose settings come back resumes from its own checkpoints. `reliable-depth clean RUN` removes them all."""
    overrides: tyro.conf.Suppress[Dict[str, Any]] = field(default_factory=dict)
    """Dotted TrainerConfig paths set in both trainings, e.g. {"pipeline.model.num_downscales": 1} (sweeps)."""

    def resolved_device(self, where: str = "train") -> str:
        """The device (cuda when available, else cpu); a cuda device this machine lacks is a DataError naming it, so
        it stops the protocol before its first stage, not after the prior and the alignment."""
        import torch

        if not self.device:
            return "cuda" if torch.cuda.is_available() else "cpu"
        if self.device.startswith("cuda"):
            count = torch.cuda.device_count() if torch.cuda.is_available() else 0
            index = int(self.device.split(":", 1)[1]) if ":" in self.device else 0
            if index >= count:
                seen = f"{count} visible" if count else "none visible"
                raise DataError(
                    f"{where}.device: {self.device} is not available on this machine (CUDA devices: {seen})"
                )
        return self.device

    def check(self, where: str = "train") -> None:
        if self.method not in METHODS:
            raise DataError(f"{where}.method: unknown method {self.method!r} (choose from {', '.join(METHODS)})")
        for name in ("iters", "save_every", "random_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise DataError(f"{where}.{name}: must be a positive integer, got {v!r}")
        for name in ("seed", "keep_stale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise DataError(f"{where}.{name}: must be a non-negative integer, got {v!r}")
        if self.device not in (None, "cpu", "cuda") and not (
            str(self.device).startswith("cuda:") and str(self.device)[5:].isdigit()
        ):
            raise DataError(f"{where}.device: {self.device!r} is not cpu or cuda (or cuda:N)")
        if not (math.isfinite(self.random_scale) and self.random_scale > 0):
            raise DataError(f"{where}.random_scale: must be > 0, got {self.random_scale!r}")
        if self.init == "lidar" and self.method != "splatfacto-masked":
            raise DataError(f"{where}.init: lidar applies to splatfacto-masked only ({self.method} has no seed points)")


@dataclass
class SupervisionConfig:
    """The depth-supervised model: its weight and any other model setting it alone gets (the depth loss form...)."""

    lam: float = 0.1
    """Depth loss weight (the paper's lambda; default 0.1: the paper's)."""
    model: Dict[str, str] = field(default_factory=dict)
    """Model-config fields of the supervised model only, by name, e.g. depth_loss pearson depth_trim 0.05 (every
    field of `ns-train METHOD --help`'s pipeline.model group; checked against the method's config). Default: none,
    so the model's own, the paper's MSE depth loss (the recipe: depth_loss inverse-l1)."""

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


def check_model_values(method: str, model: Dict[str, Any], lam: float, where: str = "supervision.model") -> None:
    """The supervised model's depth settings checked as the model will check them at its setup (a trim of 2, a
    patch-pearson on ray batches), so a bad value stops the protocol before its first stage."""
    from reliable_depth.losses import check_depth_loss_options

    config = model_config_class(method)(**model)
    config.depth_lambda = lam
    try:
        check_depth_loss_options(config, ray_batches=method == "mipnerf360-masked")
    except DataError as err:
        raise DataError(f"{where}: {err}") from None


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

    def resolve(self) -> Resolved:
        """Check every setting (before any stage runs); the values the stages need derived from them, once."""
        for name in ("prior", "align", "train", "mask", "validation", "supervision"):
            getattr(self, name).check(name)
        self.prior.check_files("prior")
        model = model_options(self.train.method, self.supervision.model)
        check_model_values(self.train.method, model, self.supervision.lam)
        if not (Path(self.data) / "transforms.json").exists():
            raise DataError(f"data: {self.data} is not a scene (no transforms.json); run prepare-kitti first")
        return Resolved(device=self.train.resolved_device(), model=model)


@dataclass(frozen=True)
class Resolved:
    """What the protocol derives from its `PipelineConfig` when it starts (`PipelineConfig.resolve`) and hands to
    the stages that need it."""

    device: str
    """train.device, or cuda when available, else cpu: the trainings' and the prior network's device."""
    model: Dict[str, Any]
    """supervision.model checked against the method's model config, values of the fields' types."""
