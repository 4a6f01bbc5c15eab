"""Step 3 and the whole protocol: prior -> alignment -> RGB-only model -> mask -> masked model -> eval -> validation.

Every stage records its settings key (a hash of its settings and of the keys of the stages it reads) and its
outputs in RUN/manifest.json once it has finished, and is skipped when a rerun finds the same key and its outputs
in place. A killed run therefore resumes at the first unfinished stage; a training stage killed half-way resumes
from its latest checkpoint (saved every `save_every` steps).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Literal, Optional, Tuple, Union

import tyro

from reliable_depth.io import DataError, read_json, write_json

Method = Literal["splatfacto-masked", "mipnerf360-masked"]
METHODS = ("splatfacto-masked", "mipnerf360-masked")


def settings_key(settings: Dict) -> str:
    return hashlib.sha1(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Manifest:
    """RUN/manifest.json: finished stages with their settings key, outputs and wall time."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.data = read_json(self.path) if self.path.exists() else {"stages": {}}

    def done(self, stage: str, key: str) -> Optional[Dict]:
        entry = self.data["stages"].get(stage)
        if entry is None or entry["key"] != key:
            return None
        if not all(Path(p).exists() for p in entry.get("paths", [])):
            return None
        return entry

    def record(self, stage: str, key: str, outputs: Dict, paths: List[Path], seconds: float) -> None:
        self.data["stages"][stage] = {
            "key": key,
            "outputs": outputs,
            "paths": [str(p) for p in paths],
            "seconds": seconds,
        }
        write_json(self.path, self.data)


def run_stage(manifest: Manifest, stage: str, settings: Dict, fn: Callable[[], Dict], log=print) -> Dict:
    """Run `fn` unless the manifest holds this stage with the same settings; returns the stage's outputs.

    `fn` returns {"outputs": {...}, "paths": [files that must still exist for the stage to count as done]}.
    """
    key = settings_key(settings)
    entry = manifest.done(stage, key)
    if entry is not None:
        log(f"[skip] {stage}: done ({entry['seconds']:.1f} s, key {key})")
        return entry["outputs"]
    log(f"[run ] {stage}")
    t = time.perf_counter()
    result = fn()
    seconds = time.perf_counter() - t
    manifest.record(stage, key, result["outputs"], result.get("paths", []), seconds)
    log(f"[done] {stage} in {seconds:.1f} s")
    return result["outputs"]


@dataclass
class TrainSettings:
    """One training run of either method."""

    method: Method
    scene: Path
    iters: int
    depth_lambda: float
    mask_name: Optional[str]
    seed: int
    depth_dir: str = "depth_prior"
    overrides: Dict[str, object] = field(default_factory=dict)
    """Dotted config paths relative to the TrainerConfig, e.g. {"pipeline.model.num_downscales": 1}."""
    device: Optional[str] = None
    save_every: int = 2000

    def key_dict(self) -> Dict:
        d = asdict(self)
        d["scene"] = str(Path(self.scene).resolve())
        return d


def trainer_config(s: TrainSettings, out_dir: Path):
    """The TrainerConfig of a run, writing into out_dir/config.yml and out_dir/nerfstudio_models/."""
    import torch

    from reliable_depth.method_configs import mipnerf360_masked_config, splatfacto_masked_config

    make = splatfacto_masked_config if s.method == "splatfacto-masked" else mipnerf360_masked_config
    config = make(s.iters)
    device = s.device or ("cuda" if torch.cuda.is_available() else "cpu")
    config.machine.device_type = device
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
    config.save_only_latest_checkpoint = True
    config.pipeline.datamanager.data = Path(s.scene)
    config.pipeline.datamanager.dataparser.depth_dir = s.depth_dir
    config.pipeline.datamanager.dataparser.mask_name = s.mask_name
    config.pipeline.model.depth_lambda = s.depth_lambda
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


def train(s: TrainSettings, out_dir: Path) -> Path:
    """Train (or resume from the latest checkpoint) and return the run's config.yml."""
    from nerfstudio.scripts.train import _set_random_seed

    config = trainer_config(s, out_dir)
    base = run_dir(config)
    ckpts = base / "nerfstudio_models"
    done = sorted(int(c.stem[5:]) for c in ckpts.glob("step-*.ckpt")) if ckpts.is_dir() else []
    if done:
        # A killed training resumes after its last checkpoint; nerfstudio counts max_num_iterations from there.
        config.load_dir = ckpts
        config.max_num_iterations = s.iters - (done[-1] + 1)
        if config.max_num_iterations <= 0:
            return base / "config.yml"
    config.save_config()
    _set_random_seed(s.seed)
    with own_event_writers():
        t0 = time.perf_counter()
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        t1 = time.perf_counter()
        trainer.train()
    seconds = {"setup": t1 - t0, "train_and_save": time.perf_counter() - t1, "iterations": config.max_num_iterations}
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
        "checkpoint": str(checkpoint),
        "results": metrics,
        "seconds": {"load": t1 - t0, "metrics_and_images": time.perf_counter() - t1},
    }
    write_json(out_json, record)
    return record


@dataclass
class PipelineSettings:
    """The whole protocol on one scene: prior -> alignment -> RGB-only model -> mask at tau -> its evaluation and the
    mask's validation -> masked model from a fresh initialisation -> its evaluation. Resumable: finished stages are
    skipped."""

    data: Path
    """Scene folder (prepare-kitti output or any nerfstudio scene with anchors)."""
    output: Path = Path("runs/pipeline")
    """Run folder (manifest.json, rgb/, masked/, validation/, summary.json)."""
    method: Method = "splatfacto-masked"
    """Backbone."""
    tau: Union[float, Literal["auto"]] = 0.18
    """Mask threshold in (0, 1] (1 = global supervision), or auto (see docs/pipeline.md)."""
    lam: float = 0.1
    """Depth loss weight of the masked model."""
    iters: int = 30000
    """Iterations of each training stage; Splatfacto's schedules follow (the paper: 50000)."""
    seed: int = 0
    """Training seed."""
    prior_backend: Literal["pydnet", "depth-anything-v2", "precomputed"] = "pydnet"
    """Monocular network of the prior stage, skipped when SCENE/priors/NAME is complete (precomputed: only reuses
    the maps that `reliable-depth prior --backend precomputed` wrote under --prior-name)."""
    prior_checkpoint: Optional[Path] = None
    """Weights for the prior backend."""
    prior_name: Optional[str] = None
    """Which SCENE/priors/NAME (default: the backend's name)."""
    prior_model: str = "small"
    """Depth Anything V2 variant when no --prior-checkpoint."""
    space: Optional[Literal["depth", "disparity"]] = None
    """Alignment space (default from the prior's sense)."""
    fit: Literal["lsq", "robust"] = "lsq"
    """Alignment fit."""
    max_depth: float = 80.0
    """Clip of the aligned prior (metres for LiDAR anchors, COLMAP units for COLMAP anchors)."""
    anchors: str = "lidar_depth"
    """Anchor folder: lidar_depth (prepare-kitti) or colmap_depth (colmap-anchors)."""
    mask_kind: Literal["low", "high", "random", "dim"] = "low"
    """Mask kind for the masked model (see docs/masks.md)."""
    mask_seed: int = 0
    """Seed of --mask-kind random."""
    overrides: tyro.conf.Suppress[Dict[str, object]] = field(default_factory=dict)
    """Dotted TrainerConfig paths set in both trainings (a sweep's per-method overrides)."""
    device: Optional[str] = None
    """cuda or cpu (default: cuda when available)."""
    save_every: int = 2000
    """Checkpoint interval of the training stages (a killed training resumes from its last checkpoint)."""
    validate_split: Literal["train", "test"] = "test"
    """Views of the mask validation."""
    taus_for_validation: Tuple[float, ...] = (0.14, 0.16, 0.18, 0.20, 0.22, 1.0)
    """Thresholds of the mask validation table."""

    def check(self) -> None:
        if self.method not in METHODS:
            raise DataError(f"method: unknown method {self.method!r} (choose from {', '.join(METHODS)})")
        if self.tau != "auto" and not (isinstance(self.tau, (int, float)) and 0 < float(self.tau) <= 1):
            raise DataError(f"tau: must be in (0, 1] or 'auto', got {self.tau!r}")
        if not (isinstance(self.lam, (int, float)) and self.lam >= 0 and math.isfinite(self.lam)):
            raise DataError(f"lam: must be a finite number >= 0, got {self.lam!r}")
        if not (isinstance(self.iters, int) and self.iters >= 1):
            raise DataError(f"iters: must be a positive integer, got {self.iters!r}")
        if not (Path(self.data) / "transforms.json").exists():
            raise DataError(f"data: {self.data} is not a scene (no transforms.json); run prepare-kitti first")


def ensure_prior(scene: Path, manifest: Manifest, p: PipelineSettings, log=print) -> Dict:
    """Stages 1-2: raw prior (if missing) and its alignment (if missing or made with other settings)."""
    from reliable_depth.alignment import ALIGNED_DIR, align_scene
    from reliable_depth.prior import PyDNetBackend, run_prior

    name = p.prior_name or p.prior_backend

    def prior_stage():
        record_path = scene / "priors" / name / "prior.json"
        if record_path.exists():  # a finished prior run is reused without loading its network
            record = read_json(record_path)
            if record.get("status") == "complete" and record.get("backend") == p.prior_backend:
                return {
                    "outputs": {"folder": str(record_path.parent), "sense": record["sense"]},
                    "paths": [record_path],
                }
        if p.prior_backend == "pydnet":
            backend = PyDNetBackend(p.prior_checkpoint)
        elif p.prior_backend == "depth-anything-v2":
            from reliable_depth.prior import DepthAnythingV2Backend

            backend = DepthAnythingV2Backend(p.prior_checkpoint, p.prior_model)
        else:
            raise DataError(
                f"prior_backend: {p.prior_backend!r} cannot run inside the pipeline; run `reliable-depth "
                "prior` first and pass prior_name"
            )
        run = run_prior(scene, backend, name)
        return {"outputs": {"folder": str(run.folder), "sense": backend.sense}, "paths": [run.folder / "prior.json"]}

    prior = run_stage(
        manifest,
        "prior",
        {"scene": str(scene), "backend": p.prior_backend, "checkpoint": p.prior_checkpoint, "name": name},
        prior_stage,
        log,
    )

    def align_stage():
        rec = align_scene(scene, prior=name, space=p.space, fit=p.fit, max_depth=p.max_depth, anchors_dir=p.anchors)
        o = rec["overall"]
        log(f"       alignment ({o['space']} space, {o['fit']}): MAE {o['mae']:.2f} m over {o['frames_ok']} frames")
        return {
            "outputs": {k: o[k] for k in ("space", "fit", "mae", "abs_rel", "rmse", "frames_ok")},
            "paths": [scene / ALIGNED_DIR / "alignment.json"],
        }

    align = run_stage(
        manifest,
        "align",
        {"prior": prior, "space": p.space, "fit": p.fit, "max_depth": p.max_depth, "anchors": p.anchors},
        align_stage,
        log,
    )
    return {"prior": prior, "align": align}


def train_stage(manifest: Manifest, stage: str, s: TrainSettings, out_dir: Path, upstream: Dict, log=print) -> Dict:
    def fn():
        config_path = train(s, out_dir)
        ckpt = final_checkpoint(config_path, s.iters)
        if not ckpt.exists():
            raise RuntimeError(f"{ckpt}: training ended without its final checkpoint")
        return {"outputs": {"config": str(config_path), "checkpoint": str(ckpt)}, "paths": [config_path, ckpt]}

    return run_stage(manifest, stage, {"train": s.key_dict(), "upstream": upstream}, fn, log)


def eval_stage(manifest: Manifest, stage: str, trained: Dict, out_dir: Path, log=print) -> Dict:
    def fn():
        out = Path(out_dir) / "eval.json"
        record = evaluate(Path(trained["config"]), out, Path(out_dir) / "eval_images")
        return {"outputs": {"eval": str(out), "results": record["results"]}, "paths": [out]}

    return run_stage(manifest, stage, {"trained": trained}, fn, log)


def mask_name_for(p: PipelineSettings, tau: float, kind: str, mask_seed: int, rgb_key: str) -> str:
    return f"{p.method}-{rgb_key[:8]}-{kind}-tau{tau:g}" + (f"-seed{mask_seed}" if kind == "random" else "")


def mask_stage(
    manifest: Manifest, stage: str, p: PipelineSettings, rgb: Dict, tau: float, kind: str, mask_seed: int, log=print
) -> Dict:
    from reliable_depth.masks import build_mask

    name = mask_name_for(p, tau, kind, mask_seed, settings_key(rgb))

    def fn():
        meta = build_mask(Path(rgb["config"]), tau, name, kind, mask_seed)
        log(f"       mask {name}: {meta['overall_fraction']:.1%} of training pixels")
        mask_json = Path(p.data) / "masks" / name / "mask.json"
        return {
            "outputs": {"name": name, "fraction": meta["overall_fraction"], "tau": tau, "kind": kind},
            "paths": [mask_json],
        }

    return run_stage(manifest, stage, {"rgb": rgb, "tau": tau, "kind": kind, "seed": mask_seed}, fn, log)


def auto_tau(scene: Path, rgb_config: Path, grid=None, min_coverage: float = 0.9) -> Dict:
    """Pick tau from the RGB-only model's validation views (see docs/pipeline.md for the criterion).

    For each tau of the grid the low-error mask is laid over the validation views' anchor pixels; among the taus
    that keep at least `min_coverage` of those pixels, the one with the largest MAE ratio (outside / inside) of the
    aligned prior wins. If no tau separates (ratio <= 1), tau = 1: the photometric error says nothing about the
    prior here, so the mask should not be used.
    """
    from reliable_depth.io import read_depth
    from reliable_depth.masks import load_renders, render_views, split_stats

    grid = tuple(grid or [round(0.10 + 0.02 * i, 2) for i in range(11)])
    folder, _ = render_views(rgb_config, "test")
    meta = read_json(Path(scene) / "transforms.json")
    stems = [Path(f).stem for f in meta["val_filenames"]]
    errors, _ = load_renders(folder, "test", stems)
    prior = [read_depth(Path(scene) / "depth_prior" / f"{s}.npy") for s in stems]
    lidar = [read_depth(Path(scene) / "lidar_depth" / f"{s}.npy") for s in stems]
    rows = [{"tau": t, **split_stats([e < t for e in errors], prior, lidar)} for t in grid]
    ok = [r for r in rows if r["mask_fraction"] >= min_coverage and math.isfinite(r["ratio"]) and r["ratio"] > 1]
    best = max(ok, key=lambda r: r["ratio"]) if ok else None
    return {
        "tau": best["tau"] if best else 1.0,
        "criterion": f"max MAE ratio with coverage >= {min_coverage}",
        "grid": [{k: r[k] for k in ("tau", "mask_fraction", "ratio", "mae_in", "mae_out")} for r in rows],
    }


def run_pipeline(p: PipelineSettings, log=print) -> Dict:
    """The whole protocol for one (tau, lambda); returns the summary written to RUN/summary.json."""
    from reliable_depth.masks import loads_shared, validate_masks
    from reliable_depth.report import mask_validation_tables

    p.check()
    out = Path(p.output)
    out.mkdir(parents=True, exist_ok=True)
    manifest = Manifest(out / "manifest.json")
    scene = Path(p.data)
    upstream = ensure_prior(scene, manifest, p, log)
    base = dict(
        method=p.method,
        scene=scene,
        iters=p.iters,
        seed=p.seed,
        overrides=p.overrides,
        device=p.device,
        save_every=p.save_every,
    )
    rgb_settings = TrainSettings(depth_lambda=0.0, mask_name=None, **base)
    rgb = train_stage(manifest, "train_rgb", rgb_settings, out / "rgb", upstream, log)
    # The RGB-only model's readers (auto tau, the mask, its evaluation, the mask's validation) share one load, and
    # all run before the second training: the mask's validation is known before that training is paid for.
    with loads_shared():
        tau = p.tau
        auto = None
        if tau == "auto":
            auto = run_stage(
                manifest, "auto_tau", {"rgb": rgb}, lambda: {"outputs": auto_tau(scene, Path(rgb["config"]))}, log
            )
            tau = auto["tau"]
            log(f"       auto tau = {tau:g} ({auto['criterion']})")
        mask = mask_stage(manifest, "mask", p, rgb, float(tau), p.mask_kind, p.mask_seed, log)
        rgb_eval = eval_stage(manifest, "eval_rgb", rgb, out / "rgb", log)

        def validation():
            result = validate_masks(scene, mask["name"], p.validate_split, p.taus_for_validation)
            write_json(out / "validation" / "validation.json", result)
            mask_validation_tables(result, out / "validation")
            return {
                "outputs": {"json": str(out / "validation" / "validation.json")},
                "paths": [out / "validation" / "validation.json"],
            }

        run_stage(
            manifest,
            "validate",
            {"mask": mask, "split": p.validate_split, "taus": p.taus_for_validation},
            validation,
            log,
        )
    masked_settings = TrainSettings(depth_lambda=p.lam, mask_name=mask["name"], **base)
    masked = train_stage(manifest, "train_masked", masked_settings, out / "masked", {**upstream, "mask": mask}, log)
    masked_eval = eval_stage(manifest, "eval_masked", masked, out / "masked", log)
    summary = {
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(p).items()},
        "tau": tau,
        "auto_tau": auto,
        "alignment": upstream["align"],
        "rgb_only": rgb_eval["results"],
        "masked": masked_eval["results"],
        "mask": mask,
    }
    write_json(out / "summary.json", summary)
    for name, res, lam, t, kind in (
        ("rgb", rgb_eval, 0.0, None, None),
        ("masked", masked_eval, p.lam, tau, p.mask_kind),
    ):
        write_result(
            out / name / "result.json",
            scene,
            p.method,
            p.seed,
            t,
            lam,
            kind,
            p.mask_seed,
            p.iters,
            res["results"],
            mask.get("fraction") if name == "masked" else None,
            out / name,
            mask["name"] if name == "masked" else None,
        )
    return summary


def write_result(
    path: Path,
    scene: Path,
    method: str,
    seed: int,
    tau,
    lam: float,
    kind,
    mask_seed: int,
    iters: int,
    metrics: Dict,
    mask_fraction,
    run_folder: Path,
    mask_name: Optional[str] = None,
) -> None:
    """The record the report reads: one trained model's settings and test metrics."""
    meta = read_json(Path(scene) / "transforms.json")
    write_json(
        path,
        {
            "scene": meta.get("reliable_depth", {}).get("sequence", Path(scene).name),
            "scene_path": str(scene),
            "method": method,
            "seed": seed,
            "tau": tau,
            "lambda": lam,
            "mask_kind": kind,
            "mask_seed": mask_seed if kind == "random" else None,
            "iters": iters,
            "mask_fraction": mask_fraction,
            "mask_name": mask_name,
            "metrics": metrics,
            "run": str(run_folder),
        },
    )
