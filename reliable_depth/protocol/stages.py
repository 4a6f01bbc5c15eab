"""The protocol's stages, each `(At, its config, upstream records) -> record`: what it reads (files by content,
upstream stages), what it writes, and how it builds. docs/pipeline.md lists them with their keys."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from reliable_depth import checkpoints
from reliable_depth.data.scene import CLIPPED_DIR, Scene
from reliable_depth.io import DataError, file_hash, json_number, read_json, relative, write_bytes, write_json
from reliable_depth.protocol.config import (
    AlignConfig,
    MaskConfig,
    PriorConfig,
    TrainConfig,
    ValidationConfig,
)
from reliable_depth.protocol.graph import (
    Job,
    Log,
    Records,
    Roots,
    canonical,
    labelled,
    output,
    recorded_below,
    run_stage,
)
from reliable_depth.protocol.training import TIMING_FILE, evaluate, train, trainer_config


@dataclass
class At:
    """Where a group of stages runs: the scene, the folder whose manifest records them, the log."""

    scene: Scene
    records: Records
    log: Log = print

    def roots(self) -> Roots:
        """The two folders the records' file labels are relative to: the run folder and the scene."""
        return Roots(self.records.folder, self.scene.root)

    def run(self, stage: str, build, settings=None, reads=None, upstream=(), kind=None, share=None) -> Dict:
        return run_stage(self.records, self.roots(), stage, build, settings, reads, upstream, self.log, kind, share)

    def rel(self, path: Path) -> str:
        """A path as the records store it: relative to their folder (the run folder can move)."""
        return relative(path, self.records.folder, resolve=True)  # real places: a run folder may be reached by a link

    def views(self, folder: Path, split: str, label: str, suffix: str = ".npy") -> Dict[str, Path]:
        """{label/<stem><suffix>: file} of a split's views in `folder` (a label, not the folder's keyed name, so
        that the same content under another folder name gives the same key)."""
        return labelled(folder, self.scene.per_view(folder, split, suffix), f"{label}:")

    def images(self, split: str) -> Dict[str, Path]:
        return labelled(self.scene.root, self.scene.images(split), "scene:")

    def depth(self, depth_dir: str, split: str) -> Dict[str, Path]:
        """An aligned prior's maps and clip masks of a split."""
        folder = self.scene.root / depth_dir
        return {**self.views(folder, split, "depth"), **self.views(folder / CLIPPED_DIR, split, "clipped", ".png")}

    def ground_truth(self, split: str) -> Dict[str, Path]:
        lidar = self.scene.lidar_dir
        return self.views(lidar, split, "lidar") if lidar.is_dir() else {}


def prior_stage(at: At, cfg: PriorConfig, device: str) -> Dict:
    """Stage 1: raw maps of every image in SCENE/priors/NAME/, keyed by the network's identity and the images."""
    from reliable_depth.prior import (
        network_identity,
        prior_key,
        reusable_prior_key,
        run_prior,
        same_network,
        scene_images,
    )

    root, name = at.scene.root, cfg.folder_name()
    folder = at.scene.prior_dir(name)
    images = scene_images(root)
    maps = [folder / f"{p.stem}.npy" for p in images]
    precomputed = cfg.backend == "precomputed"
    identity = {"backend": "precomputed", "name": name} if precomputed else network_identity(**_network(cfg))

    def build(job: Job):
        if precomputed:
            prior_key(root, name)  # a complete run over the current images, or a DataError
            bad = job.stale or [m for m in maps if not m.is_file()]
            if bad:
                raise DataError(f"{bad[0]}: precomputed map missing or changed; rerun `reliable-depth prior` for it")
        else:
            # Recomputed below (run_prior computes the maps that are not there).
            for m in job.stale + _changed_since(job, identity, reads, folder):
                m.unlink(missing_ok=True)
            if reusable_prior_key(root, name, identity) is None or not all(m.is_file() for m in maps):
                # The same network's maps of unchanged images are kept (run_prior keys each map on its image's
                # sha1 in prior.json, its own record for the `prior` command; the graph's record, above, decides
                # first); only another network's folder is overwritten.
                other = (folder / "prior.json").exists() and not same_network(root, name, identity)
                at.log(f"       prior: {cfg.backend} into {folder}")
                run_prior(root, cfg.setup(device), name, overwrite=other)
        return {"name": name, "sense": read_json(folder / "prior.json")["sense"]}, maps

    reads = labelled(root, images, "scene:")
    return at.run("prior", build, settings=identity, reads=reads)


def _changed_since(job: Job, identity: Dict, reads: Dict[str, Path], folder: Path) -> List[Path]:
    """The maps (in `folder`) of the images whose content differs from what the prior stage's previous record read
    with the same network: the graph's record of the image hashes, not prior.json's per-image sha1, decides which
    maps are made again (a first run has no record: prior.json's keys decide)."""
    previous = job.previous
    if previous is None or canonical(previous.get("settings")) != canonical(identity):
        return []
    before = previous.get("reads", {})
    return [folder / f"{p.stem}.npy" for label, p in reads.items() if before.get(label) != file_hash(p)]


def _network(cfg: PriorConfig) -> Dict:
    return {"backend": cfg.backend, "checkpoint": cfg.checkpoint, "model": cfg.model}


def align_stage(at: At, cfg: AlignConfig, prior: Dict) -> Dict:
    """Stage 2: the aligned prior, into SCENE/aligned/<key>/ (its own folder per key)."""
    from reliable_depth.prior import scene_images

    scene = at.scene
    anchors = scene.anchors_dir(cfg.anchors)
    if not anchors.is_dir():
        raise DataError(f"{anchors}: anchor folder not found (align.anchors {cfg.anchors!r})")
    stems = [p.stem for p in scene_images(scene.root)]
    reads = labelled(anchors, [anchors / f"{s}.npy" for s in stems], "anchors:")

    def build(job: Job):
        check_sizes(scene, stems, anchors)
        folder_name = scene.aligned_dir_name(job.key[:12])
        o = cfg.run(scene.root, prior["name"], folder_name)["overall"]
        if not o["frames_ok"]:
            raise DataError(f"{scene.root}: no frame could be aligned (see {scene.root / folder_name}/alignment.json)")
        at.log(f"       alignment ({o['space']} space, {o['fit']}): MAE {o['mae']:.2f} over {o['frames_ok']} frames")
        out = scene.root / folder_name
        files = [out / f"{s}.npy" for s in stems] + [out / CLIPPED_DIR / f"{s}.png" for s in stems]
        values = {k: o.get(k) for k in ("space", "fit", "mae", "abs_rel", "rmse", "frames_ok")}
        return {**values, "depth_dir": folder_name}, files

    return at.run("align", build, settings=cfg, reads=reads, upstream=[prior])


def check_sizes(scene: Scene, stems: List[str], anchors: Path) -> None:
    """Each image is the size of its anchor map (a DataError naming the image otherwise: the alignment would only see
    a prior map, made at the image's size, that does not match the anchors)."""
    from PIL import Image

    images = {p.stem: p for p in scene.all_images()}
    for stem in stems:
        if stem not in images:
            continue
        with Image.open(images[stem]) as image:
            width, height = image.size
        shape = np.load(anchors / f"{stem}.npy", mmap_mode="r").shape[:2]
        if shape != (height, width):
            raise DataError(
                f"{images[stem]}: image is {width}x{height} but its anchor map {anchors / (stem + '.npy')} is "
                f"{shape[1]}x{shape[0]} (replaced or re-prepared at another size?)"
            )


def train_stage(
    at: At,
    stage: str,
    cfg: TrainConfig,
    device: str,
    out_dir: Path,
    lam: Optional[float] = None,
    model: Optional[Dict[str, Any]] = None,
    mask: Optional[Dict] = None,
    depth_dir: Optional[str] = None,
) -> Dict:
    """Stages 3 and 7: a training keyed on its settings and on the content of every scene file it trains on (poses,
    training images, seed points; the supervised model - `lam`, `model`: `trainer_config`'s - also its depth targets
    and mask)."""
    scene = at.scene
    files = [scene.transforms]
    if cfg.method == "splatfacto-masked" and cfg.init == "lidar":
        files += scene.seed_points()
    reads = {**labelled(scene.root, files, "scene:"), **at.images("train")}
    settings = cfg.key_settings()
    if lam is not None:
        settings.update(lam=lam, model=model or {})
        reads.update(at.depth(depth_dir, "train"))
        if mask is not None:
            reads.update(at.views(scene.mask_dir(mask["name"]), "train", "mask", ".png"))
    config = trainer_config(cfg, scene.root, out_dir, device, lam, model, mask["name"] if mask else None, depth_dir)
    config_depth_dir = config.pipeline.datamanager.dataparser.depth_dir  # what its evaluation loads

    def build(job: Job):
        timing = Path(config.get_base_dir()) / TIMING_FILE
        before = timing.read_bytes() if job.stale and timing.is_file() else None
        recorded = (job.previous["key"], recorded_below(job.previous, at.roots(), out_dir)) if job.previous else None
        config_path = train(config, job.key, job.stale, at.log, cfg.keep_stale, recorded, job.basis)
        ckpt = checkpoints.final(config_path, cfg.iters)
        if not ckpt.exists():
            raise RuntimeError(f"{ckpt}: training ended without its final checkpoint")
        recorded = (at.records.get(stage) or {}).get("files", {})
        if before is not None and recorded.get(at.roots().label(ckpt)) == file_hash(ckpt):
            # The retrain reproduced the recorded model: its record (result.json's speed) stays the one that made it.
            write_bytes(timing, before)
        return {"config": at.rel(config_path), "checkpoint": at.rel(ckpt), "depth_dir": config_depth_dir}, [ckpt]

    record = at.run(stage, build, settings, reads)
    if at.records.writable and checkpoints.repair_run_config(output(record, "config"), scene.root, config_depth_dir):
        at.log(f"       {record['config']}: paths, prior folder and load_step brought up to date (ns-eval reads them)")
    # A skipped training's record names the alignment folder it was trained from; its maps of the training views are
    # the current folder's by content (they are in the key), so it is the current folder that its evaluation reads.
    return {**record, "depth_dir": config_depth_dir}


def eval_stage(at: At, stage: str, trained: Dict, out_dir: Path) -> Dict:
    """Stages 4 and 8: ns-eval's metrics of the exact checkpoint file a training recorded, on the test views."""
    ckpt = output(trained, "checkpoint")
    reads = {"checkpoint": ckpt, **at.images("test"), **at.ground_truth("test")}
    if trained.get("depth_dir") is not None:  # the folder its config.yml names: the eval images show the prior
        reads.update(at.depth(trained["depth_dir"], "test"))

    def build(job: Job):
        out = Path(out_dir) / "eval.json"
        record = evaluate(output(trained, "config"), out, Path(out_dir) / "eval_images")
        checkpoints.pin(ckpt, stage)
        return {"eval": at.rel(out), "results": record["results"], "checkpoint_sha256": record["checkpoint_sha256"]}, [
            out
        ]

    return at.run(stage, build, reads=reads, upstream=[trained])


def result_stage(at: At, stage: str, record: Dict, evaluation: Dict, path: Path) -> Dict:
    """What `report` reads (RUN/<model>/result.json, `record`: RunResult.record(path)): an output like any other,
    rebuilt when edited."""

    def build(job: Job):
        write_json(path, record)
        return {"result": at.rel(path)}, [path]

    return at.run(stage, build, settings=record, upstream=[evaluation])


def render_stage(at: At, rgb: Dict, split: str) -> None:
    """The RGB-only model's renders of a split's views (SCENE/renders/<checkpoint sha>/<split>/<stem>.npz: per-pixel
    photometric error and z-depth), which the masks, tau auto and the validation are cut from: an output recorded with
    its hashes, so a damaged render is rendered again instead of becoming a mask. Renders are a function of the
    checkpoint and the images, which their readers' keys already hold, so the readers run after this stage has made
    them current and do not key on them."""
    from reliable_depth.masks import render_views

    ckpt = output(rgb, "checkpoint")

    def build(job: Job):
        for path in job.stale:  # render_views renders every view whose file is missing
            path.unlink(missing_ok=True)
        folder = at.scene.renders_dir(file_hash(ckpt)[:16])
        files = at.scene.per_view(folder / split, split, ".npz")
        if not all(f.is_file() for f in files):  # (a sweep's jobs find the baseline's renders: no model load)
            folder = render_views(output(rgb, "config"), split)[0]
        return {"folder": relative(folder, at.scene.root)}, at.scene.per_view(folder / split, split, ".npz")

    reads = {"checkpoint": ckpt, **at.images(split)}
    at.run(f"render_{split}", build, reads=reads, upstream=[rgb])


def mask_name(method: str, cfg: MaskConfig, key: str) -> str:
    seed = f"-seed{cfg.seed}" if cfg.kind == "random" else ""
    return f"{method}-{cfg.kind}-tau{float(cfg.tau):g}{seed}-{key[:10]}"


def mask_stage(at: At, stage: str, cfg: MaskConfig, method: str, rgb: Dict, depth_dir: str) -> Dict:
    """Stage 5: the fixed mask from the RGB-only checkpoint's training-view renders, SCENE/masks/<name>-<key>/.

    Jobs of a sweep (and runs of one setting) share a mask folder: its manifest.json holds the stage's graph record
    (`run_stage`'s `share`), and a record there of this key whose files still have their recorded hashes is taken as
    built. mask.json is the mask's description (fractions, the run it was cut from), never consulted for that."""
    from reliable_depth.masks import build_mask

    scene = at.scene
    ckpt = output(rgb, "checkpoint")
    render_stage(at, rgb, "train")
    reads = {"checkpoint": ckpt, **at.images("train")}
    if cfg.kind == "dim":
        reads.update(at.depth(depth_dir, "train"))
    settings = {"method": method, "tau": float(cfg.tau), "kind": cfg.kind, "seed": cfg.seed}

    def build(job: Job):
        name = mask_name(method, cfg, job.key)
        folder = scene.mask_dir(name)
        files = scene.per_view(folder, "train", ".png")
        if job.found is not None and (folder / "mask.json").is_file():  # built by another run (its record)
            checkpoints.pin(ckpt, f"mask {name}")
            at.log(f"       mask {name}: built by another run (its record in {folder / 'manifest.json'})")
            return job.found["outputs"], files
        rgb_config = output(rgb, "config")
        meta = build_mask(rgb_config, float(cfg.tau), name, cfg.kind, cfg.seed, prior_dir=depth_dir, key=job.key)
        checkpoints.pin(ckpt, f"mask {name}")
        at.log(f"       mask {name}: {meta['overall_fraction']:.1%} of training pixels")
        values = {"name": name, "fraction": meta["overall_fraction"], "tau": float(cfg.tau), "kind": cfg.kind}
        return values, files

    def share(key: str) -> Path:
        return scene.mask_dir(mask_name(method, cfg, key))

    return at.run(stage, build, settings=settings, reads=reads, upstream=[rgb], kind="mask", share=share)


def auto_tau_stage(at: At, cfg: ValidationConfig, rgb: Dict, depth_dir: str) -> Dict:
    """tau from the RGB-only model's training-view renders (`auto_tau`)."""
    scene = at.scene
    if scene.ground_truth_dir() is None:
        raise DataError(f"{scene.root}: tau auto needs ground-truth depth ({scene.lidar_dir.name}/) for every image")
    ckpt = output(rgb, "checkpoint")
    render_stage(at, rgb, "train")
    reads = {"checkpoint": ckpt, **at.images("train"), **at.depth(depth_dir, "train"), **at.ground_truth("train")}
    settings = {"grid": cfg.auto_grid, "min_coverage": cfg.auto_min_coverage}

    def build(job: Job):
        return auto_tau(scene, output(rgb, "config"), depth_dir, cfg.auto_grid, cfg.auto_min_coverage), []

    return at.run("auto_tau", build, settings=settings, reads=reads, upstream=[rgb])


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
    from reliable_depth.masks import load_renders, reliable, render_views, split_stats

    gt_dir = scene.ground_truth_dir()
    folder, _ = render_views(rgb_config, "train")
    stems = scene.stems("train")
    errors, _ = load_renders(folder, "train", stems)
    prior = [read_depth(scene.root / depth_dir / f"{s}.npy") for s in stems]
    gt = [read_depth(gt_dir / f"{s}.npy") for s in stems]
    rows = [{"tau": t, **split_stats([reliable(e, t) for e in errors], prior, gt)} for t in grid]
    keys = ("mask_fraction", "ratio", "mae_in", "mae_out")
    rows = [{"tau": r["tau"], **{k: json_number(r[k]) for k in keys}} for r in rows]  # n/a (NaN or None) -> None
    ok = [r for r in rows if (r["mask_fraction"] or 0) >= min_coverage and (r["ratio"] or 0) > 1]
    best = max(ok, key=lambda r: r["ratio"]) if ok else None
    return {
        "tau": best["tau"] if best else 1.0,
        "criterion": f"max MAE ratio on the training views with coverage >= {min_coverage}",
        "grid": rows,
    }


def validate_stage(
    at: At, cfg: ValidationConfig, mask: Dict, rgb: Dict, depth_dir: str, out: Path, log: Log = print
) -> Dict:
    """Stage 6: the mask's validation (RUN/validation/validation.json), or n/a (one line) on a scene without
    ground-truth depth. Its tables are the report's (report.validation_tables): the protocol never calls the report."""
    from reliable_depth.masks import validate_masks

    scene = at.scene
    has_gt = scene.ground_truth_dir() is not None
    ckpt = output(rgb, "checkpoint")
    render_stage(at, rgb, cfg.split)
    reads = {"checkpoint": ckpt, **at.images(cfg.split)}
    if has_gt:
        reads.update({**at.depth(depth_dir, cfg.split), **at.ground_truth(cfg.split)})

    def build(job: Job):
        target = out / "validation" / "validation.json"
        if not has_gt:
            at.log(f"       validation: n/a ({scene.root} has no ground-truth depth in {scene.lidar_dir.name}/)")
            write_json(target, {"status": "n/a", "reason": "no ground-truth depth", "mask": mask["name"]})
            return {"json": at.rel(target), "status": "n/a"}, [target]
        config = output(rgb, "config")
        result = validate_masks(scene.root, mask["name"], cfg.split, cfg.taus, prior_dir=depth_dir, config_path=config)
        write_json(target, result)
        return {"json": at.rel(target), "status": "ok"}, [target]

    return at.run("validate", build, settings=cfg, reads=reads, upstream=[mask])
