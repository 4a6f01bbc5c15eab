"""What the study adds to a trained model once its job has finished (a study with `between: true` and/or
`diagnostics: true`, e.g. configs/study/length.yaml):

- `between`: its metrics on the second test set, the frames the subsample skips (transforms.json's
  `between_filenames`), through the protocol's own evaluation (reliable_depth.protocol.training.evaluate) of a copy
  of its config.yml whose test split reads them (`eval_filenames: between`);
- `diagnostics` (docs/study_length_plan.md, "Diagnostics per length"): the Gaussian count of the final checkpoint;
  for the RGB-only model its metrics on its own training views (how converged it is); for a supervised model its
  mask's coverage and the prior's error against LiDAR inside vs outside the mask on the training views it gates.

Both are resumable: a model folder's between_eval.json / train_eval.json is reused while it names the checkpoint's
current sha256, so a rerun evaluates nothing again and an edited checkpoint is evaluated afresh.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

from reliable_depth.io import read_json, write_json, write_text

BETWEEN_CONFIG = "config_between.yml"
BETWEEN_JSON = "between_eval.json"
TRAIN_JSON = "train_eval.json"
KEEP = ("psnr", "psnr_std", "ssim", "ssim_std", "lpips", "depth_abs_rel", "depth_rmse", "depth_mae")
"""The metrics a record keeps of an evaluation (the rest are speeds and pixel counts)."""
MASK_STATS = ("n_inside", "n_outside", "mae_in", "mae_out", "abs_rel_in", "abs_rel_out", "rmse_in", "rmse_out")


def model_record(folder: Path) -> Dict:
    """The training record of the model a job folder's result.json describes: a supervised run's train_masked, else
    the baseline's train_rgb (reliable_depth.protocol.graph.Records, the stage records' public reader)."""
    from reliable_depth.protocol.graph import Records

    records = Records(Path(folder), writable=False)
    record = records.get("train_masked") or records.get("train_rgb")
    if record is None:
        raise FileNotFoundError(f"{folder}: no trained model recorded in its manifest.json")
    return record


def model_config(folder: Path) -> Path:
    return Path(folder) / model_record(folder)["outputs"]["config"]


def checkpoint_of(folder: Path) -> Path:
    """The checkpoint the model of a job folder loads (checkpoints.run_checkpoint: its newest, checked)."""
    from reliable_depth.checkpoints import run_checkpoint

    return run_checkpoint(model_config(folder))


def between_config(config_path: Path) -> Path:
    """A copy of a run's config.yml whose test split is the between frames, written beside it: the loader takes the
    run folder, and so the checkpoints, from where the config file lies (checkpoints.here: output_dir is replaced by
    the file's folder when the two differ), so a copy elsewhere would find no checkpoint."""
    import yaml

    config = yaml.load(Path(config_path).read_text(), Loader=yaml.Loader)
    config.pipeline.datamanager.dataparser.eval_filenames = "between"
    out = Path(config_path).with_name(BETWEEN_CONFIG)
    write_text(out, yaml.dump(config))
    return out


def _current(path: Path, sha: str) -> Optional[Dict]:
    """A model folder's evaluation record, if it is of the checkpoint with this sha256."""
    if path.is_file():
        record = read_json(path)
        if record.get("checkpoint_sha256") == sha:
            return record
    return None


def _kept(record: Dict, **extra) -> Dict:
    results = record["results"]
    return {**{k: results[k] for k in KEEP if k in results}, **extra, "checkpoint_sha256": record["checkpoint_sha256"]}


def between_metrics(folder: Path, images_dir: Optional[Path] = None, checkpoint: Optional[Path] = None) -> Dict:
    """The model's metrics on its scene's between frames (`frames`: how many), evaluated once per checkpoint
    content; `images_dir`: also write the eval images there (a new evaluation only). `checkpoint`: the folder's
    `checkpoint_of`, when the caller has it (each is a full checkpoint check)."""
    from reliable_depth.protocol.graph import file_hash
    from reliable_depth.protocol.training import evaluate

    folder = Path(folder)
    out = folder / BETWEEN_JSON
    record = _current(out, file_hash(checkpoint or checkpoint_of(folder)))
    record = record or evaluate(between_config(model_config(folder)), out, images_dir)
    frames = read_json(_scene(folder) / "transforms.json")["between_filenames"]
    return _kept(record, frames=len(frames))


def _scene(folder: Path) -> Path:
    return (Path(folder) / read_json(Path(folder) / "result.json")["scene_path"]).resolve()


def gaussian_count(checkpoint: Path) -> Optional[int]:
    """The number of Gaussians in a Splatfacto checkpoint (None for a model without them)."""
    import torch

    import reliable_depth.compat  # noqa: F401  (numpy scalars allowed in weights-only loads)

    state = torch.load(checkpoint, map_location="cpu", weights_only=True, mmap=True)["pipeline"]
    means = next((v for k, v in state.items() if k.endswith("gauss_params.means")), None)
    return None if means is None else int(means.shape[0])


def train_view_metrics(folder: Path, checkpoint: Optional[Path] = None) -> Dict:
    """The model's image metrics on its own training views: nerfstudio's averaging over (camera, batch) pairs, as
    ns-eval's over the test views, once per checkpoint content (TRAIN_JSON). `checkpoint`: as in between_metrics."""
    from reliable_depth.checkpoints import load_pipeline
    from reliable_depth.protocol.graph import file_hash

    folder = Path(folder)
    sha = file_hash(checkpoint or checkpoint_of(folder))
    record = _current(folder / TRAIN_JSON, sha)
    if record is None:
        _, pipeline, _, _ = load_pipeline(model_config(folder))
        dm = pipeline.datamanager
        cameras = dm.train_dataset.cameras.to(dm.device)
        # Splatfacto's full-image datamanager caches its views; Mip-NeRF-360's ray datamanager reads them from the set
        cached = getattr(dm, "cached_train", None)
        data = cached if cached is not None else [dm.train_dataset[i] for i in range(len(dm.train_dataset))]
        views = [(cameras[i : i + 1], {**d, "image": d["image"].to(dm.device)}) for i, d in enumerate(data)]
        results = pipeline.get_average_image_metrics(views, "train", get_std=True)
        record = {"checkpoint_sha256": sha, "views": len(views), "results": results}
        write_json(folder / TRAIN_JSON, record)
    return _kept(record, views=record["views"])


def mask_diagnostics(folder: Path) -> Dict:
    """A supervised model's mask: its tau and coverage (the mask stage's fraction) and the aligned prior's error
    against LiDAR inside vs outside it on the training views (reliable_depth.masks.split_stats, the paper's mask
    validation, on the views the mask gates); tau 1 (global) has no mask: everything is inside."""
    from reliable_depth.data.scene import Scene
    from reliable_depth.io import read_depth, read_mask
    from reliable_depth.masks import split_stats

    folder = Path(folder)
    result = read_json(folder / "result.json")
    out = {"tau": result.get("tau"), "coverage": result.get("mask_fraction")}
    scene = Scene.at(_scene(folder))
    stems = scene.stems("train")
    depth_dir = model_record(folder)["outputs"].get("depth_dir")
    if not depth_dir or scene.ground_truth_dir() is None:
        return out
    prior = [read_depth(scene.root / depth_dir / f"{s}.npy") for s in stems]
    lidar = [read_depth(scene.lidar_dir / f"{s}.npy") for s in stems]
    name = result.get("mask_name")
    masks = [read_mask(scene.mask_dir(name) / f"{s}.png") if name else p >= 0 for s, p in zip(stems, prior)]
    stats = split_stats(masks, prior, lidar)
    return {**out, "lidar_fraction_inside": stats["mask_fraction"], **{k: stats[k] for k in MASK_STATS}}


def diagnostics(folder: Path, baseline: bool, checkpoint: Optional[Path] = None) -> Dict:
    """The length study's diagnostics of one model (see the module's docstring); `checkpoint`: as in
    between_metrics."""
    from reliable_depth.protocol.graph import file_hash

    checkpoint = checkpoint or checkpoint_of(folder)
    out: Dict = {"gaussians": gaussian_count(checkpoint), "checkpoint_sha256": file_hash(checkpoint)}
    if baseline:
        out["train_views"] = train_view_metrics(folder, checkpoint)
    else:
        out["mask"] = mask_diagnostics(folder)
    return out


def stale(record: Dict, folder: Path, checkpoint: Optional[Path] = None) -> bool:
    """Whether a study record's extras are of another checkpoint than the model folder's current one (`checkpoint`:
    as in between_metrics)."""
    from reliable_depth.protocol.graph import file_hash

    sha = file_hash(checkpoint or checkpoint_of(folder))
    return any((record.get(k) or {}).get("checkpoint_sha256") != sha for k in ("between", "diagnostics") if k in record)
