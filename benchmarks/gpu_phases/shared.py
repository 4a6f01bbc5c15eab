"""What the phases share: the run context, the unpacked and aligned scene, and trainings one phase reuses from
another (the pipeline's models when the pipeline phase ran in the same work folder, short trainings otherwise)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Optional

from benchmarks.common import save_json

SCENE_MARK = ".bench_unpacked"
"""Written into WORK/scene after unpacking: later phases of the same run reuse the scene (and what earlier phases
derived inside it: masks, renders) instead of unpacking it again."""


@dataclass
class Context:
    """One phase's run: where things are, how big, and the record it writes."""

    phase: str
    scene_pack: Path
    """The packed scene (benchmarks/scenes.py: lidar_sparse.npz, pydnet_raw.npz, images, transforms.json)."""
    work: Path
    """Scratch folder shared by the phases of one run (the unpacked scene, trainings)."""
    out: Path
    """Where OUT/<phase>.json goes."""
    smoke: bool = False
    """Tiny settings, to check the code (on the CPU too, where gsplat's CUDA parity is skipped)."""
    device: str = "cpu"
    log: Callable[[str], None] = print
    record: Dict = field(default_factory=dict)
    """What the phase measured, under gpu_bench.json's top-level keys (written by `save`)."""
    header: Dict = field(default_factory=dict)
    """Set by benchmarks.gpu: machine, start time, rasterizer calls, status."""

    def size(self, full, smoke):
        """`smoke` in a smoke run, else `full`."""
        return smoke if self.smoke else full

    @property
    def path(self) -> Path:
        return self.out / f"{self.phase}.json"

    def save(self) -> None:
        """Write OUT/<phase>.json now (a phase saves as it goes: a later failure keeps what was measured)."""
        head = {"phase": self.phase, "smoke": self.smoke, "device": self.device, **self.header}
        save_json(self.path, {**head, "results": self.record})

    def sync(self) -> None:
        if self.device == "cuda":
            import torch

            torch.cuda.synchronize()


def scene(ctx: Context) -> Path:
    """WORK/scene, unpacked from the pack once per work folder. Every gpu run starts in an empty one (gpu.start): a
    reused folder would hand a timed phase what an earlier run derived (a mask the pipeline then skips building)."""
    from benchmarks.scenes import unpack_scene

    folder = ctx.work / "scene"
    if not (folder / SCENE_MARK).exists():
        ctx.work.mkdir(parents=True, exist_ok=True)
        folder = unpack_scene(ctx.scene_pack, ctx.work)
        (folder / SCENE_MARK).write_text(str(Path(ctx.scene_pack).resolve()) + "\n")
    return folder


def aligned_scene(ctx: Context) -> Path:
    """The scene with its PyDNet-KITTI prior aligned into SCENE/depth_prior (reliable-depth align's defaults)."""
    from reliable_depth.alignment import align_scene

    folder = scene(ctx)
    if not (folder / "depth_prior" / "alignment.json").exists():
        align_scene(folder, prior="pydnet")
    return folder


@dataclass
class BenchTraining:
    """A splatfacto-masked training of the bench scene: the protocol's TrainConfig, its supervision (None: RGB-only),
    mask and depth folder."""

    train: Any
    supervision: Any
    mask: Optional[str]
    depth_dir: str


def settings(
    ctx: Context,
    iters: int,
    lam: float,
    mask: Optional[str] = None,
    depth_dir: str = "depth_prior",
    splatfacto=None,
) -> BenchTraining:
    """Seed 0, no intermediate checkpoints; lam 0 is the RGB-only model (no depth target read). `splatfacto`: a
    `SplatfactoOptions` (default: the method's)."""
    from reliable_depth.protocol.config import SplatfactoOptions, SupervisionConfig, TrainConfig

    # init lidar: the recorded timings' setting (the protocol's default is random since flow2)
    train = TrainConfig(
        iters=iters,
        seed=0,
        device=ctx.device,
        save_every=10**9,
        init="lidar",
        splatfacto=splatfacto or SplatfactoOptions(),
    )
    return BenchTraining(train, SupervisionConfig(lam=lam) if lam > 0 else None, mask, depth_dir)


def bench_config(ctx: Context, s: BenchTraining, folder: Path):
    """The nerfstudio TrainerConfig of `s`, writing under `folder`."""
    from reliable_depth.protocol.training import trainer_config

    lam = s.supervision.lam if s.supervision is not None else None
    return trainer_config(s.train, aligned_scene(ctx), folder, ctx.device, lam, None, s.mask, s.depth_dir)


def bench_train(ctx: Context, s: BenchTraining, folder: Path) -> Path:
    """Train `s` under `folder` (a second call resumes or reuses it); returns its config.yml."""
    from reliable_depth.protocol.training import train

    return train(bench_config(ctx, s, folder), "bench", log=ctx.log)


def pipeline_models(ctx: Context) -> Optional[Dict]:
    """The pipeline phase's RGB-only model, mask and masked model, when it ran in this work folder."""
    from reliable_depth.io import read_json

    run = ctx.work / "pipeline"
    try:
        base, top = read_json(run / "rgb" / "manifest.json"), read_json(run / "manifest.json")
        rgb = base["stages"]["train_rgb"]["outputs"]["config"]
        masked = top["stages"]["train_masked"]["outputs"]["config"]
        mask = top["stages"]["mask"]["outputs"]["name"]
        depth_dir = base["stages"]["align"]["outputs"]["depth_dir"]
    except (KeyError, ValueError):  # DataError (no manifest) is a ValueError
        return None
    rgb_config, masked_config = (run / "rgb" / rgb), (run / masked)
    if not (rgb_config.exists() and masked_config.exists()):
        return None
    return {
        "source": "pipeline phase",
        "rgb_config": rgb_config,
        "masked_config": masked_config,
        "mask_name": mask,
        "depth_dir": depth_dir,
    }


def short_models(ctx: Context) -> Dict:
    """An RGB-only model, its tau 0.18 mask and a masked model of 500 iterations each (smoke: 10), trained here when
    the pipeline phase did not run first (train() resumes: a second phase in the same run reuses them)."""
    from reliable_depth.masks import build_mask

    iters = ctx.size(500, 10)
    folder = ctx.work / "short"
    rgb = bench_train(ctx, settings(ctx, iters, 0.0), folder / "rgb")
    mask = "timing_tau0.18"
    build_mask(rgb, 0.18, mask)  # renders are cached per checkpoint: a second phase rebuilds it in a second
    masked = bench_train(ctx, settings(ctx, iters, 0.1, mask), folder / "masked")
    return {
        "source": f"short trainings ({iters} iterations)",
        "rgb_config": rgb,
        "masked_config": masked,
        "mask_name": mask,
        "depth_dir": "depth_prior",
    }


def models(ctx: Context) -> Dict:
    """The pipeline's models if it ran, else the short trainings."""
    return pipeline_models(ctx) or short_models(ctx)
