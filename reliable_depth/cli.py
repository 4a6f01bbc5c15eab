"""`reliable-depth`: the package's own commands (one tyro subcommand per stage)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Tuple, Union

import tyro
from typing_extensions import Annotated

from reliable_depth.data.kitti import KittiFragment
from reliable_depth.data.scene import DEFAULT_ALIGNED_DIR
from reliable_depth.io import DataError
from reliable_depth.paper import PAPER_TAU, VALIDATION_TAUS
from reliable_depth.protocol.config import AlignConfig, FitConfig, MaskConfig, PipelineConfig, PriorConfig
from reliable_depth.protocol.run import run_pipeline


@dataclass(kw_only=True)
class PrepareKitti(KittiFragment):
    """Convert a KITTI odometry sequence into a nerfstudio scene (images, poses, split, LiDAR depth, seed points)."""

    output: Path
    """Scene folder to write."""

    def main(self) -> None:
        meta = self.prepare(self.output)
        print(
            f"{self.output}: {len(meta['train_filenames'])} train / {len(meta['test_filenames'])} test frames at "
            f"{meta['w']}x{meta['h']}, {meta['reliable_depth']['num_seed_points']} seed points"
        )


@dataclass(kw_only=True)
class Prior(PriorConfig):
    """Run a monocular network over every image of a scene; raw maps to SCENE/priors/NAME/ (resumable).

    Takes the pipeline's prior settings whole (`PriorConfig`), plus where precomputed maps come from."""

    data: Path
    """Scene folder (transforms.json)."""
    maps: Optional[Path] = None
    """Folder of <image stem>.npy (float) or 16-bit .png maps for --backend precomputed."""
    sense: Optional[Literal["disparity", "depth"]] = None
    """Whether precomputed maps grow with disparity or with depth (required for precomputed)."""
    batch_size: int = 4
    """Images per forward pass (Depth Anything; the TFLite PyDNet runs one at a time)."""
    device: Optional[str] = None
    """Torch device for Depth Anything (default: cuda when available, else cpu)."""
    overwrite: bool = False
    """Recompute every frame, replacing maps from another backend."""

    def main(self) -> None:
        from reliable_depth.prior import PrecomputedBackend, run_prior

        if self.backend == "precomputed":
            if self.maps is None or self.sense is None:
                raise DataError("--backend precomputed needs --maps DIR and --sense disparity|depth")
            backend = PrecomputedBackend(self.maps, self.sense)
        else:
            backend = self.setup(self.device, self.batch_size)
        run = run_prior(self.data, backend, self.name, self.overwrite)
        print(f"{run.folder}: {len(run.computed)} computed, {len(run.skipped)} already done ({backend.sense}-like)")


@dataclass(kw_only=True)
class _ScenePrior:
    """Which raw prior of a scene."""

    data: Path
    """Scene folder."""
    prior: Optional[str] = None
    """Which SCENE/priors/NAME (the only one if omitted)."""


@dataclass(kw_only=True)
class _PriorFit(_ScenePrior, FitConfig):
    """Which raw prior of a scene, and how its per-image scale and shift are fitted (the alignment reports)."""


@dataclass(kw_only=True)
class Align(_ScenePrior, AlignConfig):
    """Fit a per-image scale and shift of a raw prior to the metric anchors; aligned depth to SCENE/depth_prior/.

    Takes the pipeline's alignment settings whole (`AlignConfig`), plus the anchor subsampling of the reports."""

    num_anchors: Optional[int] = None
    """Fit on this many random anchors per frame (all if omitted); the rest are scored as held out."""
    seed: int = 0
    """Seed for --num-anchors."""
    output: str = DEFAULT_ALIGNED_DIR
    """Output folder name inside the scene (what reliable-depth-data --depth-dir reads)."""

    def main(self) -> None:
        from reliable_depth.report import fmt

        rec = self.run(self.data, self.prior, self.output, self.num_anchors, self.seed)
        o = rec["overall"]
        print(
            f"aligned {o['prior']} ({o['sense']}-like) in {o['space']} space with {o['fit']}: {o['frames_ok']} ok, "
            f"{o['frames_failed']} failed; MAE {fmt(o['mae'], 2)} m, AbsRel {fmt(o['abs_rel'])}, "
            f"RMSE {fmt(o['rmse'], 2)} m ({o['seconds']:.2f} s)"
        )
        for stem, f in rec["frames"].items():
            if f["status"] != "ok":
                print(f"  {stem}: not aligned: {f['status']}")
        if o["frames_ok"] == 0:
            raise DataError(f"{self.data}: no frame could be aligned")


@dataclass
class AnchorDensity(_PriorFit):
    """Alignment MAE against all valid LiDAR pixels vs anchors per frame (the paper's anchor-density table)."""

    output: Optional[Path] = None
    """Folder for anchor_density.md/.csv (default SCENE/reports)."""
    seeds: Tuple[int, ...] = (0, 1, 2)
    """Anchor subsampling seeds."""

    def main(self) -> None:
        from reliable_depth.alignment import anchor_density
        from reliable_depth.report import anchor_density_report

        rows = anchor_density(self.data, self.prior, self.space, self.fit, seeds=self.seeds)
        print(anchor_density_report(rows, self.output or self.data / "reports"))


@dataclass
class PriorReport(_PriorFit):
    """Aligned-prior quality vs LiDAR (all and held-out anchors), scatter plot and depth panels as PNG."""

    output: Optional[Path] = None
    """Report folder (default SCENE/reports)."""
    holdout: float = 0.2
    """Share of anchors held out of the fit and scored separately."""

    def main(self) -> None:
        from reliable_depth.report import prior_report

        out = prior_report(
            self.data, self.output or self.data / "reports", self.prior, self.space, self.fit, self.holdout
        )
        print(out["markdown"])


@dataclass(kw_only=True)
class BuildMask(MaskConfig):
    """Render the training views of an RGB-only run and write a fixed reliability mask set into its scene.

    Takes the pipeline's mask settings whole (`MaskConfig`; tau auto is the pipeline's, chosen with its validation
    settings), plus the mask's name and what kind dim needs."""

    load_config: Path
    """config.yml of the RGB-only run (either method)."""
    name: Optional[str] = None
    """Mask set name under SCENE/masks/ (default: KIND_tauTAU, plus _seedS for random)."""
    target_fraction: Optional[float] = None
    """Pixel fraction of --kind dim (default: the low mask's fraction at tau)."""
    prior_dir: str = DEFAULT_ALIGNED_DIR
    """Aligned prior folder (for --kind dim)."""

    def main(self) -> None:
        from reliable_depth.masks import build_mask

        self.check("mask")
        if self.tau == "auto":
            raise DataError("--tau auto: chosen by `reliable-depth pipeline` on its training views; give a number here")
        name = self.name or self.label()
        meta = build_mask(self.load_config, self.tau, name, self.kind, self.seed, self.target_fraction, self.prior_dir)
        extra = f", epsilon {meta['epsilon_m']:.2f} m" if self.kind == "dim" else ""
        print(f"mask {name}: {meta['overall_fraction']:.1%} of {meta['n_pixels']} training pixels{extra}")


@dataclass
class ValidateMask:
    """Aligned-prior error vs LiDAR inside vs outside the photometric mask, with significance tests, per tau."""

    data: Path
    """Scene folder."""
    mask: str
    """A mask set built by build-mask: its RGB-only model's renders are thresholded at each tau."""
    split: Literal["train", "test"] = "train"
    """Views to validate on (test views are rendered on demand)."""
    taus: Tuple[float, ...] = VALIDATION_TAUS
    """Thresholds."""
    output: Optional[Path] = None
    """Folder for the tables (default SCENE/reports/validate_MASK_SPLIT)."""
    prior_dir: str = DEFAULT_ALIGNED_DIR
    """Aligned prior folder."""

    def main(self) -> None:
        from reliable_depth.io import write_json
        from reliable_depth.masks import validate_masks
        from reliable_depth.report import mask_validation_tables

        out = self.output or self.data / "reports" / f"validate_{self.mask}_{self.split}"
        result = validate_masks(self.data, self.mask, self.split, self.taus, self.prior_dir)
        write_json(out / "validation.json", result)
        print(mask_validation_tables(result, out))


@dataclass
class Pipeline(PipelineConfig):
    """The whole protocol on one scene: prior -> alignment -> RGB-only model -> mask at tau -> its evaluation and the
    mask's validation -> depth-supervised model from a fresh initialisation -> its evaluation. Resumable: finished
    stages are skipped; a stage whose settings or inputs changed runs again (docs/pipeline.md). The defaults are the
    paper's setting (MSE depth loss, lambda 0.1, tau 0.18, random init: no ground-truth geometry at the start); the
    study's recommended recipe is configs/recommended.yaml
    (`reliable-depth sweep --config configs/recommended.yaml`)."""

    def main(self) -> None:
        from reliable_depth.report import markdown_table, validation_tables

        summary = run_pipeline(self)
        if (self.output / "validation" / "validation.json").exists():
            print(validation_tables(self.output / "validation") or "mask validation: n/a (no ground-truth depth)")
        keys = ("psnr", "ssim", "lpips", "depth_abs_rel", "depth_rmse")
        rows = [
            {"run": "RGB-only", **{k: summary["rgb_only"].get(k) for k in keys}},
            {
                "run": f"masked (tau {summary['tau']:g}, lambda {self.supervision.lam:g})",
                **{k: summary["masked"].get(k) for k in keys},
            },
        ]
        print(markdown_table(rows, ["run", *keys], headers=["run", "PSNR", "SSIM", "LPIPS", "AbsRel", "RMSE (m)"]))


@dataclass
class Sweep:
    """Run a sweep config (grid over tau x lambda x seeds x scenes x methods, plus the matched-ratio ablation).

    `executor: local-gpus` on a machine without a GPU runs `cpu_jobs` trainings at once with `cpu_threads` threads
    each; both default to auto: one training per core, one thread each (2.7x the trainings per hour of one training
    on both cores, measured on this 2-core machine under load, docs/benchmarks.md)."""

    config: Path
    """YAML sweep config (see configs/)."""

    def main(self) -> None:
        from reliable_depth.sweep import run_sweep

        run_sweep(self.config)


@dataclass
class Report:
    """Tables (Markdown + CSV) and figures (PNG) in the layout of the paper from a folder of runs."""

    runs: Path
    """Folder searched for result.json files (a sweep's runs/ or a pipeline's output)."""
    output: Path
    """Report folder."""
    ablation_tau: float = PAPER_TAU
    """tau of the matched-ratio ablation table."""
    ablation_lambda: Optional[float] = None
    """lambda of the ablation and multi-sequence tables (default: the ablation runs' lambda)."""

    def main(self) -> None:
        from reliable_depth.report import experiment_report

        tables = experiment_report(self.runs, self.output, self.ablation_tau, self.ablation_lambda)
        for name, md in tables.items():
            print(f"## {name}\n{md}")


@dataclass
class Demo:
    """The protocol on the bundled real KITTI frames, then the report (CPU: about 10 min on 2 cores)."""

    output: Path = Path("demo_out")
    """Output folder (scene, runs, report)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto uses a GPU (gsplat CUDA, larger settings) when one is visible."""

    def main(self) -> None:
        from reliable_depth.demo import run_demo

        print(run_demo(self.output, self.device))


@dataclass
class ColmapAnchors:
    """Sparse anchor depth maps from a COLMAP model (each image's observed 3-D points), for COLMAP scenes."""

    data: Path
    """Scene folder (e.g. from ns-process-data; transforms.json and colmap/sparse/0)."""
    colmap_dir: Optional[Path] = None
    """COLMAP model folder (default: SCENE/colmap/sparse/0 or SCENE/sparse/0)."""
    output: str = "colmap_depth"
    """Anchor folder to write; pass it to `align --anchors`."""

    def main(self) -> None:
        from reliable_depth.data.colmap import colmap_anchor_maps

        summary = colmap_anchor_maps(self.data, self.colmap_dir, self.output)
        print(f"{self.data / self.output}: {summary['mean']:.0f} anchors per image from {summary['model']}")


@dataclass
class Clean:
    """Remove what runs set aside below a run or sweep folder: trainings of other settings (model.stale-<key>), torn
    checkpoints (torn_checkpoints/) and temporary files of killed saves. Finished models and records stay."""

    run: tyro.conf.Positional[Path]
    """Run or sweep output folder."""

    def main(self) -> None:
        from reliable_depth.protocol.graph import locked
        from reliable_depth.protocol.training import clean

        if not self.run.is_dir():
            raise DataError(f"{self.run}: run folder not found")
        with locked(self.run):  # not while a run writes there
            removed = clean(self.run)
        for path in removed:
            print(f"removed {path}")
        print(f"{self.run}: {len(removed)} set-aside item(s) removed")


Commands = Union[
    Annotated[PrepareKitti, tyro.conf.subcommand("prepare-kitti")],
    Annotated[ColmapAnchors, tyro.conf.subcommand("colmap-anchors")],
    Annotated[Prior, tyro.conf.subcommand("prior")],
    Annotated[Align, tyro.conf.subcommand("align")],
    Annotated[AnchorDensity, tyro.conf.subcommand("anchor-density")],
    Annotated[PriorReport, tyro.conf.subcommand("prior-report")],
    Annotated[BuildMask, tyro.conf.subcommand("build-mask")],
    Annotated[ValidateMask, tyro.conf.subcommand("validate-mask")],
    Annotated[Pipeline, tyro.conf.subcommand("pipeline")],
    Annotated[Sweep, tyro.conf.subcommand("sweep")],
    Annotated[Report, tyro.conf.subcommand("report")],
    Annotated[Demo, tyro.conf.subcommand("demo")],
    Annotated[Clean, tyro.conf.subcommand("clean")],
]


MIGRATIONS = {
    "--supervision.model": "the supervised model's depth settings are typed fields now: --supervision.depth.FIELD "
    "VALUE (e.g. --supervision.depth.depth-loss pearson --supervision.depth.depth-trim 0.05; see pipeline --help)",
}
"""Flags that were removed, with the one line that says what replaced them."""


def check_removed_flags(argv) -> None:
    for arg in argv:
        flag = arg.split("=", 1)[0].replace("_", "-")
        for old, new in MIGRATIONS.items():
            if flag == old.replace("_", "-"):
                raise DataError(f"{old}: {new}")


def entrypoint() -> None:
    from reliable_depth.sweep import JobFailures

    try:
        check_removed_flags(sys.argv[1:])
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    command = tyro.cli(Commands)  # type: ignore[arg-type]
    try:
        command.main()
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except JobFailures as err:  # the jobs' own errors were logged as they failed
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print(
            "interrupted; finished stages and checkpoints are kept: rerun the same command to resume", file=sys.stderr
        )
        sys.exit(130)


if __name__ == "__main__":
    entrypoint()
