"""`reliable-depth sweep`: the paper's grids (tau x lambda x seeds x scenes x methods) and the matched-ratio ablation.

One RGB-only baseline per (scene, method, seed) is trained and reused for every tau; masks are built from it;
each masked model is one job. Jobs run in sequence, one per local GPU in parallel, or as Slurm jobs through
submitit. Every job is a resumable pipeline run (its own manifest), so a rerun skips what is finished, and the
results table is rewritten after each job.
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import yaml

from reliable_depth.data.kitti import KittiFragment
from reliable_depth.io import DataError, read_json, write_json, write_text
from reliable_depth.pipeline import (
    METHODS,
    Manifest,
    PipelineSettings,
    TrainSettings,
    ensure_prior,
    eval_stage,
    mask_stage,
    train_stage,
    write_result,
)


@dataclass
class SceneSpec:
    name: str
    """Label used in tables."""
    data: Optional[str] = None
    """A prepared scene folder (nerfstudio transforms.json with lidar_depth/ or other anchors)."""
    kitti: Optional[KittiFragment] = None
    """Or: prepare the scene from KITTI odometry into OUTPUT/scenes/NAME."""


@dataclass
class PriorSpec:
    backend: str = "pydnet"
    """pydnet or depth-anything-v2, or precomputed with `name`: maps that `reliable-depth prior --backend precomputed`
    already wrote under SCENE/priors/NAME."""
    checkpoint: Optional[str] = None
    """Weights for the backend."""
    model: str = "small"
    """Depth Anything V2 variant when no checkpoint is given (small, base, large, metric-outdoor-*)."""
    name: Optional[str] = None
    """Name under SCENE/priors/ (default: the backend)."""
    space: Optional[str] = None
    """depth or disparity (default: from the prior's sense)."""
    fit: str = "lsq"
    """lsq or robust."""
    max_depth: float = 80.0
    """Clip of the aligned prior (metres for LiDAR anchors; COLMAP units for COLMAP anchors)."""
    anchors: str = "lidar_depth"
    """Anchor folder of each scene: lidar_depth (prepare-kitti) or colmap_depth (colmap-anchors)."""


@dataclass
class AblationSpec:
    tau: float = 0.18
    """tau of the matched-ratio ablation."""
    lam: float = 0.1
    """lambda of the matched-ratio ablation."""
    kinds: List[str] = field(default_factory=lambda: ["high", "random"])
    """Mask kinds compared with the low-error mask at the same pixel count."""
    mask_seeds: List[int] = field(default_factory=lambda: [0, 1, 2])
    """Seeds of the random mask."""


@dataclass
class SlurmSpec:
    partition: Optional[str] = None
    """Slurm partition."""
    timeout_min: int = 240
    """Time limit per job."""
    gpus_per_node: int = 1
    """GPUs per job."""
    cpus_per_task: int = 8
    """CPUs per job."""
    mem_gb: int = 32
    """Memory per job."""
    folder: str = "slurm_logs"
    """submitit log folder (inside the sweep output)."""


@dataclass
class SweepConfig:
    name: str
    """Sweep name."""
    output: str
    """Output folder (scenes/, runs/, report/)."""
    scenes: List[SceneSpec]
    """Scenes of the grid."""
    methods: List[str] = field(default_factory=lambda: ["splatfacto-masked"])
    """Backbones."""
    taus: List[float] = field(default_factory=lambda: [0.14, 0.16, 0.18, 0.20, 0.22, 1.0])
    """Mask thresholds (1.0 = global supervision)."""
    lambdas: List[float] = field(default_factory=lambda: [0.05, 0.10, 0.15])
    """Depth loss weights (lambda = 0 is the shared RGB-only baseline)."""
    seeds: List[int] = field(default_factory=lambda: [0])
    """Training seeds."""
    iters: int = 50000
    """Iterations per training run."""
    prior: PriorSpec = field(default_factory=PriorSpec)
    """Depth prior."""
    ablation: Optional[AblationSpec] = None
    """Matched-ratio ablation (omit to skip)."""
    executor: str = "sequential"
    """sequential | local-gpus | slurm | submitit-local."""
    slurm: SlurmSpec = field(default_factory=SlurmSpec)
    """Slurm settings for executor slurm."""
    overrides: Dict[str, Dict[str, Any]] = field(default_factory=dict)
    """Per method: {dotted TrainerConfig path: value}, e.g. pipeline.model.num_downscales."""
    device: Optional[str] = None
    """cuda or cpu (default: cuda when available)."""


EXECUTORS = ("sequential", "local-gpus", "slurm", "submitit-local")


def _build(cls, data: Any, where: str):
    """Instantiate a dataclass from YAML data, rejecting unknown keys with the key's full path."""
    if not isinstance(data, dict):
        raise DataError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise DataError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(fields)})")
    kwargs = {}
    for name, f in fields.items():
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
                raise DataError(f"{where}: missing key {name!r}")
            continue
        value, sub = data[name], f"{where}.{name}"
        kind = {"prior": PriorSpec, "ablation": AblationSpec, "slurm": SlurmSpec, "kitti": KittiFragment}.get(name)
        if kind is not None and value is not None:
            value = _build(kind, value, sub)
        elif name == "scenes":
            if not isinstance(value, list) or not value:
                raise DataError(f"{sub}: expected a non-empty list of scenes")
            value = [_build(SceneSpec, v, f"{sub}[{i}]") for i, v in enumerate(value)]
        kwargs[name] = value
    return cls(**kwargs)


def _numbers(values, where: str, ok, what: str) -> None:
    if not isinstance(values, list) or not values:
        raise DataError(f"{where}: expected a non-empty list")
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not ok(v):
            raise DataError(f"{where}[{i}]: {v!r} is not {what}")


def load_sweep_config(path: Path) -> SweepConfig:
    """Parse and check a sweep config; every problem is reported before anything runs."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: sweep config not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise DataError(f"{path}: not valid YAML ({err})") from err
    cfg = _build(SweepConfig, data, str(path))
    _numbers(cfg.taus, f"{path}.taus", lambda v: 0 < v <= 1, "a threshold in (0, 1]")
    _numbers(cfg.lambdas, f"{path}.lambdas", lambda v: v > 0, "a positive depth weight (lambda 0 is the baseline)")
    _numbers(cfg.seeds, f"{path}.seeds", lambda v: isinstance(v, int) and v >= 0, "a non-negative integer seed")
    if not isinstance(cfg.iters, int) or cfg.iters < 1:
        raise DataError(f"{path}.iters: {cfg.iters!r} is not a positive integer")
    for i, m in enumerate(cfg.methods):
        if m not in METHODS:
            raise DataError(f"{path}.methods[{i}]: unknown method {m!r} (choose from {', '.join(METHODS)})")
    if cfg.executor not in EXECUTORS:
        raise DataError(f"{path}.executor: {cfg.executor!r} is not one of {', '.join(EXECUTORS)}")
    if cfg.prior.fit not in ("lsq", "robust"):
        raise DataError(f"{path}.prior.fit: {cfg.prior.fit!r} is not lsq or robust")
    if cfg.prior.space not in (None, "depth", "disparity"):
        raise DataError(f"{path}.prior.space: {cfg.prior.space!r} is not depth or disparity")
    names = [s.name for s in cfg.scenes]
    for i, s in enumerate(cfg.scenes):
        if (s.data is None) == (s.kitti is None):
            raise DataError(f"{path}.scenes[{i}]: give exactly one of 'data' or 'kitti'")
        if names.count(s.name) > 1:
            raise DataError(f"{path}.scenes[{i}].name: {s.name!r} is used twice")
    if cfg.ablation is not None:
        a = cfg.ablation
        _numbers([a.tau], f"{path}.ablation.tau", lambda v: 0 < v < 1, "a threshold in (0, 1)")
        _numbers([a.lam], f"{path}.ablation.lam", lambda v: v > 0, "a positive depth weight")
        for i, k in enumerate(a.kinds):
            if k not in ("high", "random", "dim"):
                raise DataError(f"{path}.ablation.kinds[{i}]: {k!r} is not high, random or dim")
    for m, over in cfg.overrides.items():
        if m not in METHODS:
            raise DataError(f"{path}.overrides: unknown method {m!r}")
        if not isinstance(over, dict):
            raise DataError(f"{path}.overrides.{m}: expected a mapping of dotted config paths")
    return cfg


def check_inputs(cfg: SweepConfig) -> None:
    """Input paths exist and overrides name real config fields (before any training)."""
    from reliable_depth.pipeline import trainer_config

    for i, s in enumerate(cfg.scenes):
        if s.data is not None and not (Path(s.data) / "transforms.json").exists():
            raise DataError(f"scenes[{i}].data: {s.data} is not a prepared scene (no transforms.json)")
        if s.kitti is not None and not (Path(s.kitti.root) / "sequences" / s.kitti.sequence).is_dir():
            raise DataError(f"scenes[{i}].kitti: no sequence {s.kitti.sequence!r} under {s.kitti.root}")
    for m, over in cfg.overrides.items():
        trainer_config(
            TrainSettings(
                method=m, scene=Path("."), iters=cfg.iters, depth_lambda=0.0, mask_name=None, seed=0, overrides=over
            ),
            Path("/tmp/_check"),
        )


@dataclass
class Job:
    """One unit of work: the RGB-only baseline of a group, or one masked model."""

    kind: str  # "baseline" or "masked"
    scene: str
    scene_path: str
    method: str
    seed: int
    run: str
    tau: Optional[float] = None
    lam: Optional[float] = None
    mask_kind: Optional[str] = None
    mask_seed: int = 0

    def label(self) -> str:
        if self.kind == "baseline":
            return f"{self.scene}/{self.method}/seed{self.seed}/rgb"
        return f"{self.scene}/{self.method}/seed{self.seed}/{self.mask_kind}-tau{self.tau:g}-lam{self.lam:g}" + (
            f"-mseed{self.mask_seed}" if self.mask_kind == "random" else ""
        )


def plan(cfg: SweepConfig) -> Tuple[List[Job], List[Job]]:
    """Baseline jobs and masked jobs of the grid plus the ablation."""
    out = Path(cfg.output)
    baselines, masked = [], []
    for s in cfg.scenes:
        scene_path = str(Path(s.data) if s.data else out / "scenes" / s.name)
        for method in cfg.methods:
            for seed in cfg.seeds:
                group = out / "runs" / s.name / method / f"seed{seed}"
                baselines.append(Job("baseline", s.name, scene_path, method, seed, str(group / "rgb")))
                cells = [(tau, lam, "low", 0) for tau in cfg.taus for lam in cfg.lambdas]
                if cfg.ablation is not None:
                    a = cfg.ablation
                    cells.append((a.tau, a.lam, "low", 0))
                    for kind in a.kinds:
                        for ms in a.mask_seeds if kind == "random" else [0]:
                            cells.append((a.tau, a.lam, kind, ms))
                for tau, lam, kind, ms in dict.fromkeys(cells):
                    job = Job("masked", s.name, scene_path, method, seed, "", tau, lam, kind, ms)
                    job.run = str(group / job.label().split("/")[-1])
                    masked.append(job)
    return baselines, masked


def pipeline_settings(cfg: SweepConfig, job: Job) -> PipelineSettings:
    return PipelineSettings(
        data=Path(job.scene_path),
        method=job.method,
        seed=job.seed,
        iters=cfg.iters,
        output=Path(job.run),
        prior_backend=cfg.prior.backend,
        prior_checkpoint=Path(cfg.prior.checkpoint) if cfg.prior.checkpoint else None,
        prior_name=cfg.prior.name,
        prior_model=cfg.prior.model,
        space=cfg.prior.space,
        fit=cfg.prior.fit,
        max_depth=cfg.prior.max_depth,
        anchors=cfg.prior.anchors,
        overrides=dict(cfg.overrides.get(job.method, {})),
        device=cfg.device,
    )


def run_job(cfg: SweepConfig, job: Job, log=print) -> Dict:
    """Run one job (resumable through its manifest) and write its result.json."""
    p = pipeline_settings(cfg, job)
    group = Path(job.run).parent
    base_manifest = Manifest(group / "rgb" / "manifest.json")
    upstream = ensure_prior(Path(job.scene_path), base_manifest, p, log)
    common = dict(
        method=job.method,
        scene=Path(job.scene_path),
        iters=cfg.iters,
        seed=job.seed,
        overrides=p.overrides,
        device=cfg.device,
    )
    rgb = train_stage(
        base_manifest,
        "train_rgb",
        TrainSettings(depth_lambda=0.0, mask_name=None, **common),
        group / "rgb",
        upstream,
        log,
    )
    if job.kind == "baseline":
        ev = eval_stage(base_manifest, "eval_rgb", rgb, group / "rgb", log)
        write_result(
            group / "rgb" / "result.json",
            Path(job.scene_path),
            job.method,
            job.seed,
            None,
            0.0,
            None,
            0,
            cfg.iters,
            ev["results"],
            None,
            group / "rgb",
        )
        return ev
    manifest = Manifest(Path(job.run) / "manifest.json")
    # The mask is recorded in this job's own manifest: parallel jobs never write the same file.
    mask = mask_stage(manifest, "mask", p, rgb, job.tau, job.mask_kind, job.mask_seed, log)
    trained = train_stage(
        manifest,
        "train_masked",
        TrainSettings(depth_lambda=job.lam, mask_name=mask["name"], **common),
        Path(job.run),
        {**upstream, "mask": mask},
        log,
    )
    ev = eval_stage(manifest, "eval_masked", trained, Path(job.run), log)
    write_result(
        Path(job.run) / "result.json",
        Path(job.scene_path),
        job.method,
        job.seed,
        job.tau,
        job.lam,
        job.mask_kind,
        job.mask_seed,
        cfg.iters,
        ev["results"],
        mask["fraction"],
        Path(job.run),
        mask["name"],
    )
    return ev


def prepare_scenes(cfg: SweepConfig, log=print) -> None:
    for s in cfg.scenes:
        if s.kitti is None:
            continue
        out = Path(cfg.output) / "scenes" / s.name
        if (out / "transforms.json").exists():
            log(f"[skip] scene {s.name}: prepared")
            continue
        s.kitti.prepare(out)


def update_table(cfg: SweepConfig) -> None:
    """Rewrite OUTPUT/results.md from every finished run (called after each job)."""
    from reliable_depth.report import METRIC_HEADERS, METRICS, collect_results, markdown_table

    runs = collect_results(Path(cfg.output) / "runs")
    rows = [
        {
            "scene": r["scene"],
            "method": r["method"],
            "seed": r["seed"],
            "mask": r["mask_kind"] or "RGB-only",
            "tau": r["tau"],
            "lambda": r["lambda"],
            **{m: r["metrics"].get(m) for m in METRICS},
        }
        for r in runs
    ]
    md = markdown_table(
        rows,
        ["scene", "method", "seed", "mask", "tau", "lambda", *METRICS],
        headers=["scene", "method", "seed", "mask", "tau", "lambda", *METRIC_HEADERS],
        digits={"tau": 2, "lambda": 2},
    )
    write_text(Path(cfg.output) / "results.md", md)


def _worker_main() -> None:
    """Entry of one subprocess job: python -m reliable_depth.sweep CONFIG JOB_JSON."""
    cfg = load_sweep_config(Path(sys.argv[1]))
    job = Job(**read_json(Path(sys.argv[2])))
    run_job(cfg, job)


def run_sweep(config_path: Path, log=print) -> List[Job]:
    cfg = load_sweep_config(config_path)
    check_inputs(cfg)
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    prepare_scenes(cfg, log)
    baselines, masked = plan(cfg)
    log(f"sweep {cfg.name}: {len(baselines)} baselines, {len(masked)} masked runs, executor {cfg.executor}")
    for phase in (baselines, masked):
        execute(cfg, Path(config_path), phase, log)
    update_table(cfg)
    return baselines + masked


def execute(cfg: SweepConfig, config_path: Path, jobs: List[Job], log=print) -> None:
    todo = [j for j in jobs if not (Path(j.run) / "result.json").exists()]
    for j in jobs:
        if j not in todo:
            log(f"[skip] {j.label()}: finished")
    if cfg.executor == "sequential":
        for j in todo:
            log(f"[job ] {j.label()}")
            run_job(cfg, j, log)
            update_table(cfg)
    elif cfg.executor == "local-gpus":
        _run_local_gpus(cfg, config_path, todo, log)
    else:
        import submitit

        folder = Path(cfg.output) / cfg.slurm.folder
        if cfg.executor == "slurm":
            executor = submitit.AutoExecutor(folder=folder)
            executor.update_parameters(
                timeout_min=cfg.slurm.timeout_min,
                gpus_per_node=cfg.slurm.gpus_per_node,
                cpus_per_task=cfg.slurm.cpus_per_task,
                mem_gb=cfg.slurm.mem_gb,
                slurm_partition=cfg.slurm.partition,
            )
        else:
            executor = submitit.LocalExecutor(folder=folder)
            executor.update_parameters(timeout_min=cfg.slurm.timeout_min)
        futures = [(j, executor.submit(run_job, cfg, j, _quiet)) for j in todo]
        for j, fut in futures:
            fut.result()  # raises with the job's traceback if it failed
            log(f"[done] {j.label()} (submitit job {fut.job_id})")
            update_table(cfg)


def _quiet(*_args, **_kwargs) -> None:
    pass


def _run_local_gpus(cfg: SweepConfig, config_path: Path, jobs: List[Job], log=print) -> None:
    """One job per visible GPU at a time, each in its own process pinned with CUDA_VISIBLE_DEVICES."""
    import torch

    gpus = list(range(torch.cuda.device_count()))
    if not gpus:
        raise DataError("executor local-gpus: no CUDA device visible")
    pending, running = list(jobs), {}
    while pending or running:
        for gpu in [g for g in gpus if g not in running]:
            if not pending:
                break
            job = pending.pop(0)
            spec = Path(job.run) / "job.json"
            write_json(spec, dataclasses.asdict(job))
            env = dict(os.environ, CUDA_VISIBLE_DEVICES=str(gpu))
            log_file = open(Path(job.run) / "job.log", "w")  # noqa: SIM115 - closed when the process ends
            proc = subprocess.Popen(
                [sys.executable, "-m", "reliable_depth.sweep", str(config_path), str(spec)],
                env=env,
                stdout=log_file,
                stderr=subprocess.STDOUT,
            )
            running[gpu] = (job, proc, log_file)
            log(f"[gpu{gpu}] {job.label()}")
        time.sleep(2)
        for gpu, (job, proc, log_file) in list(running.items()):
            if proc.poll() is not None:
                log_file.close()
                del running[gpu]
                if proc.returncode != 0:
                    raise RuntimeError(f"{job.label()} failed on GPU {gpu}; see {Path(job.run) / 'job.log'}")
                update_table(cfg)


if __name__ == "__main__":
    _worker_main()
