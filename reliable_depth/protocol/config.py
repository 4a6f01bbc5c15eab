"""The protocol's settings: one tree, a dataclass per stage, nested in `PipelineConfig`.

The `pipeline` command takes it as nested flags (`--prior.backend`, `--mask.tau`, `--supervision.lam`), sweeps decode
the same classes from YAML, and each stage function takes its own config whole.

Defaults are the paper's setting: the MSE depth loss, lambda 0.1, tau 0.18, Splatfacto's random initialisation (no
ground-truth depth anywhere); the iterations are stock Splatfacto's 30000 (the paper: 50000). The study's recommended
recipe is configs/recommended.yaml (`reliable-depth sweep --config configs/recommended.yaml`, docs/study.md).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Dict, List, Literal, Optional, Tuple, Union

from reliable_depth.data.scene import LIDAR_DIR
from reliable_depth.depth_options import DepthLossOptions, check_depth_loss_options
from reliable_depth.io import DataError
from reliable_depth.paper import MAX_DEPTH, PAPER_TAU, VALIDATION_TAUS

Method = Literal["splatfacto-masked", "mipnerf360-masked"]
METHODS = ("splatfacto-masked", "mipnerf360-masked")


@dataclass
class PriorConfig:
    """Stage 1: the monocular network (skipped when SCENE/priors/NAME holds a complete run from the same network)."""

    backend: Literal["pydnet", "depth-anything-v2", "precomputed"] = "pydnet"
    """pydnet (the shipped MIT PyDNet-KITTI, or another PyDNet .tflite via checkpoint), depth-anything-v2 (Hugging
    Face weights from checkpoint or the local HF cache), or precomputed: maps of your own (`reliable-depth prior
    --backend precomputed --maps DIR`; the pipeline then reads them from SCENE/priors/NAME)."""
    checkpoint: Optional[Path] = None
    """Weights for the backend (a .tflite for pydnet, a Hugging Face folder for depth-anything-v2)."""
    model: str = "small"
    """Depth Anything V2 variant when no checkpoint: small, base, large, metric-outdoor-{small,base,large}."""
    name: Optional[str] = None
    """Which SCENE/priors/NAME (default: the backend's name)."""

    def folder_name(self) -> str:
        return self.name or self.backend

    def check_files(self, where: str = "prior") -> None:
        """The checkpoint exists (checked before a run starts; a config may name weights of another machine)."""
        if self.checkpoint is not None and not Path(self.checkpoint).exists():
            raise DataError(f"{where}.checkpoint: {self.checkpoint} not found")

    def setup(self, device: Optional[str], batch_size: int = 4):
        """Build the backend on `device` (Depth Anything V2 runs on the run's GPU when there is one; None: cuda when
        available), `batch_size` images per forward pass."""
        from reliable_depth.prior import DepthAnythingV2Backend, PyDNetBackend

        if self.backend == "pydnet":
            return PyDNetBackend(self.checkpoint)
        if self.backend == "depth-anything-v2":
            return DepthAnythingV2Backend(self.checkpoint, self.model, batch_size, device=device)
        raise DataError(
            f"prior.backend: {self.backend!r} cannot run inside the pipeline; run `reliable-depth prior --backend "
            f"precomputed` first and pass prior.name"
        )

    def check(self, where: str = "prior") -> None:
        if self.backend == "precomputed" and not self.name:
            raise DataError(f"{where}.name: required with backend precomputed (which SCENE/priors/NAME to use)")


@dataclass(kw_only=True)
class FitConfig:
    """How a raw prior's per-image scale and shift are fitted (the alignment and its reports)."""

    space: Optional[Literal["depth", "disparity"]] = None
    """Fit d = s r + t (depth) or 1/d = s r + t (disparity). Default: from the prior's recorded sense."""
    fit: Literal["lsq", "robust"] = "lsq"
    """lsq: closed-form least squares (the paper); robust: median/MAD start + Tukey IRLS."""


@dataclass(kw_only=True)
class AlignConfig(FitConfig):
    """Stage 2: the per-image scale and shift to the metric anchors."""

    max_depth: float = MAX_DEPTH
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

    def label(self) -> str:
        """The mask's name at a fixed tau: KIND_tauTAU, plus _seedS for kind random (build-mask's default name and
        the pipeline's mask stage's)."""
        return f"{self.kind}_tau{float(self.tau):g}" + (f"_seed{self.seed}" if self.kind == "random" else "")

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


def _set_fields(options, defaults) -> Dict[str, Any]:
    """The fields of a dataclass whose value differs from `defaults`' (None for the option blocks: 'the method's')."""
    return {
        f.name: getattr(options, f.name)
        for f in dataclasses.fields(options)
        if getattr(options, f.name) != getattr(defaults, f.name)
    }


@dataclass
class Options:
    """A block of nerfstudio settings of a training, each field named as in the TrainerConfig part that `OWNER`
    names for it (its dotted path); None keeps the method config's value (scaled to train.iters where it is a step
    count). tests/test_settings_tree.py pins every field to a field of the same name and type there."""

    OWNER: ClassVar[Dict[str, str]] = {}

    def set_fields(self) -> Dict[str, Any]:
        return _set_fields(self, type(self)())

    def dotted(self) -> Dict[str, Any]:
        """The set fields as {dotted TrainerConfig path: value} (the training key's form)."""
        return {f"{self.OWNER[name]}.{name}": v for name, v in self.set_fields().items()}

    def apply(self, config) -> None:
        """Set the fields that are not None on `config` (a TrainerConfig)."""
        for name, value in self.set_fields().items():
            owner = config
            for part in self.OWNER[name].split("."):
                owner = getattr(owner, part)
            setattr(owner, name, tuple(value) if isinstance(value, list) else value)

    def check(self, where: str) -> None:
        for name, value in self.set_fields().items():
            values = value if isinstance(value, (list, tuple)) else [value]
            if not values or any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in values):
                raise DataError(f"{where}.{name}: must be a non-negative integer (or a list of them), got {value!r}")


@dataclass
class DataOptions(Options):
    """The data path's settings (the reliable-depth-data dataparser's)."""

    OWNER: ClassVar[Dict[str, str]] = dict.fromkeys(
        ("downscale_factor", "max_seed_points"), "pipeline.datamanager.dataparser"
    )
    downscale_factor: Optional[int] = None
    """Load the images downscaled by this factor (the scene's images_N/; the priors are reduced at load time)."""
    max_seed_points: Optional[int] = None
    """Seed points kept of the scene's PLY at init lidar (0: none)."""


@dataclass
class SplatfactoOptions(Options):
    """Splatfacto's settings that benchmarks, tests and sweeps change (SplatfactoModelConfig's)."""

    OWNER: ClassVar[Dict[str, str]] = dict.fromkeys(
        ("num_downscales", "warmup_length", "refine_every", "stop_split_at", "reset_alpha_every"), "pipeline.model"
    )
    num_downscales: Optional[int] = None
    """Downscales of the resolution schedule at the start (0: full resolution from the first step)."""
    warmup_length: Optional[int] = None
    """Steps before the first densification (a value beyond the run: no densification)."""
    refine_every: Optional[int] = None
    """Steps between densifications."""
    stop_split_at: Optional[int] = None
    """Step after which no Gaussian is split or duplicated."""
    reset_alpha_every: Optional[int] = None
    """Densifications between opacity resets."""


@dataclass
class MipNerf360Options(Options):
    """Mip-NeRF-360's settings that the CPU configs and tests make smaller (MipNerf360MaskedModelConfig's, and the
    ray datamanager's batch size)."""

    OWNER: ClassVar[Dict[str, str]] = {
        "train_num_rays_per_batch": "pipeline.datamanager",
        **dict.fromkeys(
            (
                "nerf_mlp_width",
                "proposal_mlp_width",
                "num_proposal_samples_per_ray",
                "num_nerf_samples_per_ray",
                "eval_num_rays_per_chunk",
                "proposal_warmup",
                "proposal_update_every",
                "proposal_weights_anneal_max_num_iters",
            ),
            "pipeline.model",
        ),
    }
    train_num_rays_per_batch: Optional[int] = None
    """Rays per training batch."""
    nerf_mlp_width: Optional[int] = None
    """Width of the NeRF MLP."""
    proposal_mlp_width: Optional[int] = None
    """Width of the proposal MLPs."""
    num_proposal_samples_per_ray: Optional[Tuple[int, ...]] = None
    """Samples per ray of each proposal level."""
    num_nerf_samples_per_ray: Optional[int] = None
    """Samples per ray of the NeRF level."""
    eval_num_rays_per_chunk: Optional[int] = None
    """Rays per chunk when rendering a whole image."""
    proposal_warmup: Optional[int] = None
    """Steps of the proposal-update warm-up."""
    proposal_update_every: Optional[int] = None
    """Steps between proposal updates after the warm-up."""
    proposal_weights_anneal_max_num_iters: Optional[int] = None
    """Steps of the proposal-weight annealing."""


OPTION_BLOCKS = {"data": DataOptions, "splatfacto": SplatfactoOptions, "mipnerf360": MipNerf360Options}
"""TrainConfig's option blocks by field name."""
METHOD_BLOCK = {"splatfacto-masked": "splatfacto", "mipnerf360-masked": "mipnerf360"}
"""The option block each method reads besides `data`."""


def overrides_migration(where: str, overrides: Dict[str, Dict[str, Any]]) -> DataError:
    """The one-line error for a sweep config that still has the dotted `overrides` ({method: {dotted path: value}};
    gone since the settings they set are typed fields of train's option blocks), naming the replacement."""
    blocks: Dict[str, Dict[str, Any]] = {}
    for method, paths in overrides.items():
        for dotted, value in (paths or {}).items():
            prefix, _, name = str(dotted).rpartition(".")
            owners = ("data", METHOD_BLOCK.get(method))
            block = next((b for b in owners if b and OPTION_BLOCKS[b].OWNER.get(name) == prefix), None)
            if block is None:
                fields = ", ".join(f"train.{b}" for b in OPTION_BLOCKS)
                return DataError(
                    f"{where}.overrides: dotted settings are gone and {dotted!r} is none of {fields}'s fields"
                )
            blocks.setdefault(block, {})[name] = value
    text = ", ".join(f"{b}: {{{', '.join(f'{k}: {v}' for k, v in f.items())}}}" for b, f in blocks.items())
    return DataError(f"{where}.overrides: dotted settings are typed fields now; write train: {{{text}}} instead")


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
    data: DataOptions = field(default_factory=DataOptions)
    """The data path's settings of both trainings (None: the method's)."""
    splatfacto: SplatfactoOptions = field(default_factory=SplatfactoOptions)
    """Splatfacto's settings of both trainings when method is splatfacto-masked (None: the method's)."""
    mipnerf360: MipNerf360Options = field(default_factory=MipNerf360Options)
    """Mip-NeRF-360's settings of both trainings when method is mipnerf360-masked (None: the method's)."""

    def method_options(self) -> List[Options]:
        """The option blocks this training's method reads (the other method's block does not change it)."""
        return [self.data, getattr(self, METHOD_BLOCK[self.method])]

    def apply_options(self, config) -> None:
        """Set the set fields of this method's option blocks on its TrainerConfig."""
        for block in self.method_options():
            block.apply(config)

    def key_settings(self) -> Dict[str, Any]:
        """What identifies the trained model: every field but how often it saves and how many set-aside trainings it
        keeps, with the option blocks as the {dotted TrainerConfig path: value} they set. That is the form the keys
        had before the blocks were typed fields, so a run folder trained then is still finished."""
        skip = ("save_every", "keep_stale", *OPTION_BLOCKS)
        settings = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip}
        settings["overrides"] = {path: v for block in self.method_options() for path, v in block.dotted().items()}
        return settings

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
        for name in OPTION_BLOCKS:
            getattr(self, name).check(f"{where}.{name}")


def check_depth(depth: DepthLossOptions, lam: float, method: str, where: str) -> None:
    """Depth settings checked as `method`'s model checks them at its setup, so a bad value stops a run before its
    first stage."""
    try:
        check_depth_loss_options(depth, ray_batches=method == "mipnerf360-masked", depth_lambda=lam)
    except DataError as err:
        raise DataError(f"{where}: {err}") from None


@dataclass
class SupervisionConfig:
    """The depth-supervised model: its weight and its depth loss (the RGB-only model has neither)."""

    lam: float = 0.1
    """Depth loss weight (the paper's lambda; default 0.1: the paper's)."""
    depth: DepthLossOptions = field(default_factory=DepthLossOptions)
    """The depth loss of the supervised model (default: the paper's MSE; the recipe: depth-loss l1). Copied onto the
    model config of either method (`DepthLossOptions`, `ns-train METHOD --help`'s pipeline.model group)."""

    def check(self, where: str = "supervision", method: str = "splatfacto-masked") -> None:
        """The weight, and the depth settings as the model will check them at its setup (a trim of 2, a patch-pearson
        on ray batches), so a bad value stops the protocol before its first stage."""
        if isinstance(self.lam, bool) or not (isinstance(self.lam, (int, float)) and math.isfinite(self.lam)):
            raise DataError(f"{where}.lam: must be a finite number >= 0, got {self.lam!r}")
        if self.lam < 0:
            raise DataError(f"{where}.lam: must be a finite number >= 0, got {self.lam!r}")
        check_depth(self.depth, self.lam, method, f"{where}.depth")

    def model_settings(self) -> Dict[str, Any]:
        """The depth settings that differ from `DepthLossOptions`' defaults: what the supervised model's config gets
        (its iteration-scaled depth_schedule_steps stays unless set) and what its key and record name."""
        return _set_fields(self.depth, DepthLossOptions())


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
        for name in ("prior", "align", "train", "mask", "validation"):
            getattr(self, name).check(name)
        self.supervision.check("supervision", self.train.method)
        self.prior.check_files("prior")
        if not (Path(self.data) / "transforms.json").exists():
            raise DataError(f"data: {self.data} is not a scene (no transforms.json); run prepare-kitti first")
        return Resolved(device=self.train.resolved_device(), model=self.supervision.model_settings())


@dataclass(frozen=True)
class Resolved:
    """What the protocol derives from its `PipelineConfig` when it starts (`PipelineConfig.resolve`) and hands to
    the stages that need it."""

    device: str
    """train.device, or cuda when available, else cpu: the trainings' and the prior network's device."""
    model: Dict[str, Any]
    """The supervised model's depth settings (`SupervisionConfig.model_settings`)."""
