"""`reliable-depth sweep`: grids (scenes x methods x inits x seeds x variants x taus x lambdas) and the matched-ratio
ablation, every job one call of the protocol (`reliable_depth.protocol.run.run_protocol`).

One RGB-only baseline per (scene, method, init, seed) is trained and shared by every supervised job of its group; it
also builds the group's masks, so jobs running in parallel never write the same files. A supervised job starts only
after its baseline finished. Jobs run in sequence, N at a time on each local GPU (`executor: local-gpus`,
`jobs_per_gpu`), or as Slurm jobs through submitit. Every stage is keyed on its settings and the content of its
inputs (see reliable_depth/protocol/graph.py), so a rerun skips exactly what is finished under the same settings
and redoes what a changed config touches; results.md is rewritten after each job.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Optional, Tuple, Union

import yaml

from reliable_depth.data.kitti import KittiFragment
from reliable_depth.decode import decode, decode_partial, to_plain
from reliable_depth.depth_options import DepthLossOptions
from reliable_depth.gpu_slots import _visible_devices, auto_jobs_per_gpu, free_gpu_memory
from reliable_depth.io import DataError, read_json, write_json, write_text
from reliable_depth.paper import PAPER_TAU, VALIDATION_TAUS
from reliable_depth.protocol.config import (
    AlignConfig,
    MaskConfig,
    Method,
    PipelineConfig,
    PriorConfig,
    SupervisionConfig,
    TrainConfig,
    ValidationConfig,
    check_depth,
    overrides_migration,
)
from reliable_depth.protocol.run import Layout, run_protocol

Executor = Literal["sequential", "local-gpus", "slurm", "submitit-local"]


@dataclass
class SceneSpec:
    name: str
    """Label used in tables."""
    data: Optional[str] = None
    """A prepared scene folder (nerfstudio transforms.json with lidar_depth/ or other anchors)."""
    kitti: Optional[KittiFragment] = None
    """Or: prepare the scene from KITTI odometry into OUTPUT/scenes/NAME."""


@dataclass
class VariantSpec:
    """One way of supervising depth: model settings of the supervised model (the depth loss form, schedule...)."""

    name: str
    """Label in tables and folder names."""
    model: Dict[str, Any] = field(default_factory=dict)
    """Depth settings of the supervised model laid over the defaults (fields of `DepthLossOptions`, the protocol's
    supervision.depth), e.g. {depth_loss: pearson, depth_trim: 0.05}."""
    lambdas: Optional[List[float]] = None
    """This variant's lambda grid (default: the sweep's lambdas); loss forms differ in scale."""

    def check(self, where: str) -> None:
        self.model = decode_partial(DepthLossOptions, self.model, f"{where}.model")

    def depth(self) -> DepthLossOptions:
        """`model` laid over the default depth settings."""
        return dataclasses.replace(DepthLossOptions(), **self.model)

    def supervision(self, lam: float) -> SupervisionConfig:
        return SupervisionConfig(lam=lam, depth=self.depth())


@dataclass
class AblationSpec:
    tau: float = PAPER_TAU
    """tau of the matched-ratio ablation."""
    lam: float = 0.1
    """lambda of the matched-ratio ablation."""
    kinds: List[Literal["high", "random", "dim"]] = field(default_factory=lambda: ["high", "random"])
    """Mask kinds compared with the low-error mask at the same pixel count."""
    mask_seeds: List[int] = field(default_factory=lambda: [0, 1, 2])
    """Seeds of the random mask."""
    variant: Optional[str] = None
    """Which variant the ablation uses (default: the first)."""


@dataclass
class SlurmSpec:
    partition: Optional[str] = None
    """Slurm partition."""
    timeout_min: int = 240
    """Time limit per array task."""
    gpus_per_node: int = 1
    """GPUs per task."""
    cpus_per_task: int = 8
    """CPUs per task."""
    mem_gb: int = 32
    """Memory per task."""
    folder: str = "slurm_logs"
    """submitit log folder (inside the sweep output)."""


@dataclass
class SweepConfig:
    """A sweep (configs/*.yaml). Defaults are the paper's grid: taus 0.14-0.22 and 1 (global), lambdas 0.05-0.15,
    the MSE depth loss, random init. The study's recommended recipe is configs/recommended.yaml (`reliable-depth
    sweep --config configs/recommended.yaml`)."""

    name: str
    """Sweep name."""
    output: str
    """Output folder (scenes/, runs/, results.md)."""
    scenes: List[SceneSpec]
    """Scenes of the grid."""
    methods: List[Method] = field(default_factory=lambda: ["splatfacto-masked"])
    """Backbones."""
    inits: List[Literal["lidar", "random"]] = field(default_factory=lambda: ["random"])
    """Initialisations (train.init; default random: the paper's "no ground-truth depth" setting); each has its own
    RGB-only baseline. lidar applies to splatfacto-masked only: mipnerf360-masked, which has no seed points, runs
    random alone."""
    taus: List[Union[float, Literal["auto"]]] = field(default_factory=lambda: list(VALIDATION_TAUS))
    """Mask thresholds (1.0 = global supervision; auto = chosen per baseline on its training views)."""
    lambdas: List[float] = field(default_factory=lambda: [0.05, 0.10, 0.15])
    """Depth loss weights (lambda = 0 is the shared RGB-only baseline)."""
    seeds: List[int] = field(default_factory=lambda: [0])
    """Training seeds."""
    variants: List[VariantSpec] = field(default_factory=lambda: [VariantSpec(name="mse")])
    """Depth-supervision variants (model settings of the supervised model); default: the paper's MSE."""
    prior: PriorConfig = field(default_factory=PriorConfig)
    """Depth prior (stage 1)."""
    align: AlignConfig = field(default_factory=AlignConfig)
    """Alignment (stage 2)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Training settings of every job (train.method, train.init and train.seed come from the grid)."""
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    """Mask validation and the auto-tau criterion."""
    ablation: Optional[AblationSpec] = None
    """Matched-ratio ablation (omit to skip)."""
    executor: Executor = "sequential"
    """sequential | local-gpus (jobs_per_gpu processes per visible GPU; on a CPU-only machine cpu_jobs processes of
    cpu_threads threads each) | slurm | submitit-local."""
    jobs_per_gpu: Union[int, Literal["auto"]] = 1
    """Trainings at once on each GPU (local-gpus, slurm array tasks); auto: from the card's free memory and the
    first baseline's measured peak, never oversubscribing."""
    cpu_jobs: Union[int, Literal["auto"]] = "auto"
    """local-gpus on a machine without a GPU: trainings at once. auto: one per core (os.cpu_count()), or jobs_per_gpu
    where that is set above 1 (its meaning on a CPU before this field). One per core with one thread each is the
    fastest layout measured on the 2-core CPU (docs/benchmarks.md, "Sweep throughput on the CPU")."""
    cpu_threads: Union[int, Literal["auto"]] = "auto"
    """Threads of each CPU training (its OMP_NUM_THREADS); auto: the cores shared out, max(1, cores // cpu_jobs)."""
    slurm: SlurmSpec = field(default_factory=SlurmSpec)
    """Slurm settings for executor slurm."""

    def check(self, where: str) -> None:
        if not self.scenes:
            raise DataError(f"{where}.scenes: expected a non-empty list of scenes")
        names = [s.name for s in self.scenes]
        for i, s in enumerate(self.scenes):
            if (s.data is None) == (s.kitti is None):
                raise DataError(f"{where}.scenes[{i}]: give exactly one of 'data' or 'kitti'")
            if names.count(s.name) > 1:
                raise DataError(f"{where}.scenes[{i}].name: {s.name!r} is used twice")
        for key in ("methods", "inits", "taus", "lambdas", "seeds", "variants"):
            if not getattr(self, key):
                raise DataError(f"{where}.{key}: expected a non-empty list")
        for i, t in enumerate(self.taus):
            if t != "auto" and not 0 < t <= 1:
                raise DataError(f"{where}.taus[{i}]: {t!r} is not a threshold in (0, 1] or auto")
        for i, lam in enumerate(self.lambdas):
            if lam <= 0:
                raise DataError(f"{where}.lambdas[{i}]: {lam!r} is not a positive depth weight (0 is the baseline)")
        for i, s in enumerate(self.seeds):
            if s < 0:
                raise DataError(f"{where}.seeds[{i}]: {s!r} is not a non-negative integer seed")
        vnames = [v.name for v in self.variants]
        for i, v in enumerate(self.variants):
            if vnames.count(v.name) > 1 or not v.name or "/" in v.name:
                raise DataError(f"{where}.variants[{i}].name: {v.name!r} is empty, has '/' or is used twice")
            for m in self.methods:
                check_depth(v.depth(), 1.0, m, f"{where}.variants[{i}].model")
            for j, lam in enumerate(v.lambdas or []):
                if lam <= 0:
                    raise DataError(f"{where}.variants[{i}].lambdas[{j}]: {lam!r} is not a positive depth weight")
        if "mipnerf360-masked" in self.methods and "random" not in self.inits:
            raise DataError(
                f"{where}.inits: lidar applies to splatfacto-masked only (mipnerf360-masked has no seed points)"
            )
        for key in ("jobs_per_gpu", "cpu_jobs", "cpu_threads"):
            value = getattr(self, key)
            if value != "auto" and value < 1:
                raise DataError(f"{where}.{key}: {value!r} is not a positive integer or auto")
        if self.ablation is not None:
            a = self.ablation
            if not 0 < a.tau < 1:
                raise DataError(f"{where}.ablation.tau: {a.tau!r} is not a threshold in (0, 1)")
            if a.lam <= 0:
                raise DataError(f"{where}.ablation.lam: {a.lam!r} is not a positive depth weight")
            for i, s in enumerate(a.mask_seeds):
                if s < 0:
                    raise DataError(f"{where}.ablation.mask_seeds[{i}]: {s!r} is not a non-negative integer seed")
            if a.variant is not None and a.variant not in vnames:
                raise DataError(f"{where}.ablation.variant: {a.variant!r} is not one of the variants {vnames}")


def load_sweep_config(path: Path) -> SweepConfig:
    """Parse and check a sweep config; every problem is reported (with the key's path) before anything runs."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: sweep config not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise DataError(f"{path}: not valid YAML ({err})") from err
    if isinstance(data, dict) and "overrides" in data:
        raise overrides_migration(str(path), data["overrides"])
    return decode(SweepConfig, data, str(path))


def check_inputs(cfg: SweepConfig) -> None:
    """Input paths exist (before any training)."""
    for i, s in enumerate(cfg.scenes):
        if s.data is not None and not (Path(s.data) / "transforms.json").exists():
            raise DataError(f"scenes[{i}].data: {s.data} is not a prepared scene (no transforms.json)")
        if s.kitti is not None and not (Path(s.kitti.root) / "sequences" / s.kitti.sequence).is_dir():
            raise DataError(f"scenes[{i}].kitti: no sequence {s.kitti.sequence!r} under {s.kitti.root}")
    cfg.prior.check_files("prior")


@dataclass
class Job:
    """One unit of work: the RGB-only baseline of a group, or one supervised model."""

    kind: str  # "baseline" or "supervised"
    scene: str
    scene_path: str
    method: str
    init: str
    seed: int
    baseline: str
    run: Optional[str] = None
    variant: Optional[str] = None
    tau: Optional[Union[float, str]] = None
    lam: Optional[float] = None
    mask_kind: Optional[str] = None
    mask_seed: int = 0

    def group(self) -> str:
        return f"{self.scene}/{self.method}/{self.init}/seed{self.seed}"

    def cell(self) -> str:
        tau = self.tau if self.tau == "auto" else f"{self.tau:g}"
        return f"{self.variant}-{self.mask_kind}-tau{tau}-lam{self.lam:g}" + (
            f"-mseed{self.mask_seed}" if self.mask_kind == "random" else ""
        )

    def label(self) -> str:
        return f"{self.group()}/" + ("rgb" if self.kind == "baseline" else self.cell())


def plan(cfg: SweepConfig) -> Tuple[List[Job], List[Job]]:
    """Baseline jobs and supervised jobs of the grid plus the ablation."""
    out = Path(cfg.output)
    baselines, supervised = [], []
    for s in cfg.scenes:
        scene_path = str(Path(s.data) if s.data else out / "scenes" / s.name)
        for method in cfg.methods:
            for init in cfg.inits if method == "splatfacto-masked" else ["random"]:
                for seed in cfg.seeds:
                    group = out / "runs" / s.name / method / init / f"seed{seed}"
                    base = Job("baseline", s.name, scene_path, method, init, seed, str(group / "rgb"))
                    baselines.append(base)
                    cells = []
                    for v in cfg.variants:
                        cells += [
                            (v.name, tau, lam, "low", 0) for tau in cfg.taus for lam in (v.lambdas or cfg.lambdas)
                        ]
                    if cfg.ablation is not None:
                        a = cfg.ablation
                        vname = a.variant or cfg.variants[0].name
                        cells.append((vname, a.tau, a.lam, "low", 0))
                        for kind in a.kinds:
                            for ms in a.mask_seeds if kind == "random" else [0]:
                                cells.append((vname, a.tau, a.lam, kind, ms))
                    for vname, tau, lam, kind, ms in dict.fromkeys(cells):
                        job = dataclasses.replace(
                            base, kind="supervised", variant=vname, tau=tau, lam=lam, mask_kind=kind, mask_seed=ms
                        )
                        job.run = str(group / job.cell())
                        supervised.append(job)
    return baselines, supervised


def pipeline_config(cfg: SweepConfig, job: Job) -> PipelineConfig:
    """The protocol's settings of one job: the sweep's stage settings with the job's grid values."""
    variant = next((v for v in cfg.variants if v.name == job.variant), cfg.variants[0])
    train = dataclasses.replace(cfg.train, method=job.method, init=job.init, seed=job.seed)
    tau = 1.0 if job.tau is None else job.tau
    return PipelineConfig(
        data=Path(job.scene_path),
        output=Path(job.run or job.baseline),
        prior=cfg.prior,
        align=cfg.align,
        train=train,
        mask=MaskConfig(tau=tau, kind=job.mask_kind or "low", seed=job.mask_seed),
        validation=cfg.validation,
        supervision=variant.supervision(job.lam or 0.0),
    )


def group_masks(cfg: SweepConfig, baseline: Job, supervised: List[Job]) -> Tuple[Tuple[float, str, int], ...]:
    """The fixed-tau masks the supervised jobs of `baseline`'s group need (auto is chosen per job)."""
    masks = [
        (float(j.tau), j.mask_kind, j.mask_seed)
        for j in supervised
        if j.group() == baseline.group() and j.tau != "auto" and j.mask_kind != "dim"
    ]
    return tuple(dict.fromkeys(masks))


def run_job(cfg: SweepConfig, job: Job, log=print, masks: Tuple = ()) -> Dict:
    """Run one job through the protocol (each stage resumable and keyed) and return its result record."""
    pc = pipeline_config(cfg, job)
    if job.kind == "baseline":
        run_protocol(pc, Layout(baseline=Path(job.baseline)), log, masks_for_group=masks)
        return read_json(Path(job.baseline) / "result.json")
    layout = Layout(baseline=Path(job.baseline), run=Path(job.run), supervised=Path(job.run))
    run_protocol(pc, layout, log, variant=job.variant)
    return read_json(Path(job.run) / "result.json")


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
    cols = ["scene", "method", "init", "seed", "variant", "mask", "tau", "lambda"]
    rows = [
        {
            "scene": r["scene"],
            "method": r["method"],
            "init": r.get("init", "lidar"),
            "seed": r["seed"],
            "variant": r.get("variant") or "",
            "mask": r["mask_kind"] or "RGB-only",
            "tau": r["tau"],
            "lambda": r["lambda"],
            **{m: r["metrics"].get(m) for m in METRICS},
        }
        for r in runs
    ]
    md = markdown_table(rows, [*cols, *METRICS], headers=[*cols, *METRIC_HEADERS], digits={"tau": 2, "lambda": 3})
    write_text(Path(cfg.output) / "results.md", md)


def run_sweep(config_path: Path, log=print) -> List[Job]:
    return run_sweep_config(load_sweep_config(config_path), log)


def run_sweep_config(cfg: SweepConfig, log=print) -> List[Job]:
    check_inputs(cfg)
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "sweep.json", to_plain(cfg))  # what worker processes (local-gpus, submitit) decode
    prepare_scenes(cfg, log)
    baselines, supervised = plan(cfg)
    log(f"sweep {cfg.name}: {len(baselines)} baselines, {len(supervised)} supervised runs, executor {cfg.executor}")
    execute(cfg, baselines, supervised, log)
    update_table(cfg)
    return baselines + supervised


class JobFailures(RuntimeError):
    """Some jobs failed (the others ran to the end); the message lists each with its log."""


def execute(cfg: SweepConfig, baselines: List[Job], supervised: List[Job], log=print) -> None:
    if cfg.executor == "sequential":
        failures = []
        for job in baselines + supervised:
            if job.kind == "supervised" and any(
                f[0].kind == "baseline" and f[0].group() == job.group() for f in failures
            ):
                failures.append((job, "its baseline failed"))
                continue
            log(f"[job ] {job.label()}")
            try:
                run_job(cfg, job, log, group_masks(cfg, job, supervised) if job.kind == "baseline" else ())
            except DataError:
                raise
            except Exception as err:  # noqa: BLE001 - one failed job must not stop the others
                failures.append((job, f"{type(err).__name__}: {err}"))
                log(f"[fail] {job.label()}: {type(err).__name__}: {err}")
            update_table(cfg)
        _raise_failures(failures)
    elif cfg.executor == "local-gpus":
        run_local(cfg, baselines, supervised, log)
    else:
        _run_submitit(cfg, baselines, supervised, log)


def _raise_failures(failures) -> None:
    if failures:
        lines = "\n".join(f"  {job.label()}: {why}" for job, why in failures)
        raise JobFailures(f"{len(failures)} job(s) failed:\n{lines}")


def cpu_layout(cfg: SweepConfig) -> Tuple[int, int]:
    """(trainings at once, threads each) of local-gpus on a machine without a GPU, from the core count."""
    cores = os.cpu_count() or 1
    if cfg.cpu_jobs != "auto":
        jobs = int(cfg.cpu_jobs)
    elif cfg.jobs_per_gpu != "auto" and cfg.jobs_per_gpu > 1:
        jobs = int(cfg.jobs_per_gpu)
    else:
        jobs = cores
    threads = max(1, cores // jobs) if cfg.cpu_threads == "auto" else int(cfg.cpu_threads)
    return jobs, threads


def _spawn(
    cfg: SweepConfig, job: Job, device: Optional[str], masks: Tuple, threads: Optional[int] = None
) -> Tuple[subprocess.Popen, Any, Path]:
    folder = Path(job.run or job.baseline)
    folder.mkdir(parents=True, exist_ok=True)
    spec = folder / "job.json"
    write_json(spec, {"job": dataclasses.asdict(job), "masks": [list(m) for m in masks]})
    env = dict(os.environ)
    if device is not None:
        env["CUDA_VISIBLE_DEVICES"] = device
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    log_path = folder / "job.log"
    log_file = open(log_path, "a")  # noqa: SIM115 - closed when the process ends
    proc = subprocess.Popen(
        [sys.executable, "-m", "reliable_depth.sweep", str(Path(cfg.output) / "sweep.json"), str(spec)],
        env=env,
        stdout=log_file,
        stderr=subprocess.STDOUT,
    )
    return proc, log_file, log_path


def run_local(
    cfg: SweepConfig,
    baselines: List[Job],
    supervised: List[Job],
    log=print,
    deadline: Optional[float] = None,
    on_done: Optional[Callable[[Job, bool], None]] = None,
) -> Dict:
    """jobs_per_gpu processes on each visible GPU (or jobs_per_gpu CPU processes), fed from one queue.

    Baselines are queued first and a supervised job starts only after its group's baseline succeeded; a failed job
    is reported and the others go on. No job starts after `deadline` (time.time()); `on_done(job, ok)` is called as
    each job ends. Returns wall time, per-job wall times and the slot count (for the throughput benchmark).
    """
    Path(cfg.output).mkdir(parents=True, exist_ok=True)
    write_json(Path(cfg.output) / "sweep.json", to_plain(cfg))  # what the worker processes decode
    devices = _visible_devices()
    per_gpu = cfg.jobs_per_gpu
    queue = list(baselines) + list(supervised)
    done_groups: Dict[str, bool] = {}
    running: Dict[Tuple[Optional[str], int], Tuple[Job, subprocess.Popen, Any, Path, float]] = {}
    failures, times = [], {}
    if per_gpu == "auto":
        per_gpu = _measured_jobs_per_gpu(cfg, queue, supervised, devices, done_groups, failures, log, on_done)
    threads = None
    if devices == [None]:
        per_gpu, threads = cpu_layout(cfg)
    slots = [(d, i) for d in devices for i in range(int(per_gpu))]
    log(
        f"[local] {len(slots)} slot(s): {len(devices)} device(s) x {per_gpu}"
        + (f", {threads} thread(s) each" if threads else "")
    )
    t_start = time.perf_counter()
    while queue or running:
        if deadline is not None and time.time() > deadline and queue:
            log(f"[stop] deadline reached: {len(queue)} job(s) not started")
            queue.clear()
        for slot in [s for s in slots if s not in running]:
            ready = next(
                (j for j in queue if j.kind == "baseline" or done_groups.get(j.group()) is True),
                None,
            )
            blocked = [j for j in queue if j.kind == "supervised" and done_groups.get(j.group()) is False]
            for j in blocked:
                queue.remove(j)
                failures.append((j, "its baseline failed"))
            if ready is None:
                break
            queue.remove(ready)
            masks = group_masks(cfg, ready, supervised) if ready.kind == "baseline" else ()
            proc, f, path = _spawn(cfg, ready, slot[0], masks, threads)
            running[slot] = (ready, proc, f, path, time.perf_counter())
            log(f"[{'gpu' + slot[0] if slot[0] is not None else 'cpu'}.{slot[1]}] {ready.label()}")
        time.sleep(0.5)
        _collect_finished(cfg, running, times, done_groups, failures, log, on_done)
        if not running and queue and all(j.kind == "supervised" and j.group() not in done_groups for j in queue):
            failures += [(j, "its baseline was not queued") for j in queue]  # reported, not silently dropped
            break
    wall = time.perf_counter() - t_start
    _raise_failures(failures)
    return {"wall_seconds": wall, "job_seconds": times, "slots": len(slots), "jobs_per_gpu": per_gpu}


def _measured_jobs_per_gpu(cfg, queue, supervised, devices, done_groups, failures, log, on_done) -> int:
    """jobs_per_gpu "auto": the first queued job runs alone, and its peak GPU memory against the free memory sets the
    count (1 on a CPU, or when that job fails; the job is taken off `queue` and recorded like any other)."""
    per_gpu = 1
    if devices != [None] and queue:
        first = queue.pop(0)
        log(f"[auto] {first.label()} alone, to measure one job's peak memory")
        proc, f, path = _spawn(cfg, first, devices[0], group_masks(cfg, first, supervised))
        proc.wait()
        f.close()
        ok = proc.returncode == 0
        done_groups[first.group()] = ok
        if not ok:
            failures.append((first, f"exit {proc.returncode}; see {path}"))
        else:
            peak = read_json(Path(first.baseline) / "result.json").get("peak_gpu_memory_bytes")
            per_gpu = auto_jobs_per_gpu(peak, free_gpu_memory(devices[0]))
            log(f"[auto] peak {peak / 2**30 if peak else float('nan'):.2f} GiB -> jobs_per_gpu {per_gpu}")
        update_table(cfg)
        if on_done is not None:
            on_done(first, ok)
    return per_gpu


def _collect_finished(cfg, running, times, done_groups, failures, log, on_done) -> None:
    """Each job of `running` that has ended leaves its slot with its time, its outcome (a baseline's frees or blocks
    its group) and a refreshed table, so the next free slot can start another."""
    for slot, (job, proc, f, path, t0) in list(running.items()):
        if proc.poll() is None:
            continue
        f.close()
        del running[slot]
        times[job.label()] = time.perf_counter() - t0
        ok = proc.returncode == 0
        if job.kind == "baseline":
            done_groups[job.group()] = ok
        if not ok:
            failures.append((job, f"exit {proc.returncode}; see {path}"))
            log(f"[fail] {job.label()} (exit {proc.returncode}; see {path})")
        else:
            log(f"[done] {job.label()} in {times[job.label()]:.1f} s")
        update_table(cfg)
        if on_done is not None:
            on_done(job, ok)


def _run_submitit(cfg: SweepConfig, baselines: List[Job], supervised: List[Job], log=print) -> None:
    """Slurm (or submitit's local executor): baselines as one array, then the supervised jobs as a second one.

    jobs_per_gpu > 1 packs that many jobs into one array task (run side by side in it on its GPU).
    """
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
    n = 1 if cfg.jobs_per_gpu == "auto" else int(cfg.jobs_per_gpu)
    failures = []
    for phase in (baselines, supervised):
        packs = [phase[i : i + n] for i in range(0, len(phase), n)]
        futures = [(pack, executor.submit(_run_pack, cfg, pack, supervised)) for pack in packs]
        for pack, fut in futures:
            try:
                for label, why in fut.result():
                    failures.append((next(j for j in pack if j.label() == label), why))
            except Exception as err:  # noqa: BLE001
                failures += [(j, f"{type(err).__name__}: {err}") for j in pack]
            log(f"[done] {', '.join(j.label() for j in pack)} (submitit job {fut.job_id})")
            update_table(cfg)
    _raise_failures(failures)


def _run_pack(cfg: SweepConfig, pack: List[Job], supervised: List[Job]) -> List[Tuple[str, str]]:
    """Inside one array task: its jobs side by side (each its own process) on the task's GPU."""
    procs = [(j, *_spawn(cfg, j, None, group_masks(cfg, j, supervised) if j.kind == "baseline" else ())) for j in pack]
    failed = []
    for job, proc, f, path in procs:
        proc.wait()
        f.close()
        if proc.returncode != 0:
            failed.append((job.label(), f"exit {proc.returncode}; see {path}"))
    return failed


def _worker_main() -> None:
    """Entry of one subprocess job: python -m reliable_depth.sweep SWEEP_JSON JOB_JSON."""
    cfg = decode(SweepConfig, read_json(Path(sys.argv[1])), sys.argv[1])
    spec = read_json(Path(sys.argv[2]))
    run_job(cfg, Job(**spec["job"]), masks=tuple(tuple(m) for m in spec["masks"]))


__all__ = ["SweepConfig", "run_sweep", "AlignConfig", "PriorConfig", "ValidationConfig", "TrainConfig"]

if __name__ == "__main__":
    _worker_main()
