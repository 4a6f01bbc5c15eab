"""Step 2 of the method: the fixed photometric reliability mask from an RGB-only model, and its ablation variants.

e(u) = mean over RGB of |I_hat(u) - I(u)| in [0, 1] from the RGB-only model's render of each training view.
Kinds, each written to SCENE/masks/NAME/<stem>.png (255 = supervise) with SCENE/masks/NAME/mask.json:

- low:    e < tau (the paper's mask; tau = 1 keeps every pixel).
- high:   per frame, the same number of pixels as `low`, taken from the highest errors.
- random: per frame, the same number of pixels as `low`, uniformly at random (seeded).
- dim:    a static proxy of the depth-inconsistency mask of "In Depth We Trust": pixels whose aligned prior agrees
          with the RGB-only model's rendered z-depth, |d_prior - d_render| < epsilon (metres), over pixels with a
          valid prior; epsilon is the quantile that makes the mask cover `target_fraction` of all training pixels
          (by default the low mask's fraction at tau), so the two are compared at a matched pixel count.

Renders are cached per checkpoint content in SCENE/renders/<sha>/ so that several masks from one model render it
once. Loading a run and its checkpoint checks live in reliable_depth.checkpoints.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple

import numpy as np
import torch
from tqdm import tqdm

from reliable_depth.checkpoints import load_pipeline, read_run_config, run_checkpoint
from reliable_depth.data.scene import DEFAULT_ALIGNED_DIR, LIDAR_DIR, MASKS_DIR, RENDERS_DIR, Scene
from reliable_depth.depth_metrics import depth_errors
from reliable_depth.io import (
    DataError,
    atomic_path,
    ensure_writable_dir,
    file_hash,
    json_number,
    read_depth,
    read_json,
    relative,
    write_json,
    write_mask,
    write_npy,
)
from reliable_depth.paper import PAPER_TAU, VALIDATION_TAUS

MaskKind = Literal["low", "high", "random", "dim"]


def reliable(error, tau):
    """The paper's mask rule: a pixel is reliable where its photometric error is below tau (`error < tau`)."""
    return error < tau


def run_scene(config) -> Path:
    """The scene folder a run was trained on."""
    scene = Path(config.pipeline.datamanager.data or config.pipeline.datamanager.dataparser.data)
    return scene.parent if scene.suffix == ".json" else scene


def render_views(config_path: Path, split: str = "train") -> Tuple[Path, Dict]:
    """Render every view of `split` with a trained model; per-pixel error e and z-depth to SCENE/renders/KEY/.

    Returns (folder, record). Views already rendered for this checkpoint are reused.
    """
    config, pipeline, checkpoint, step = load_pipeline(config_path)
    dm = pipeline.datamanager
    dataset = dm.train_dataset if split == "train" else dm.eval_dataset
    scene = run_scene(config)
    folder = scene / RENDERS_DIR / file_hash(checkpoint)[:16]  # by content: a moved run keeps its renders
    ensure_writable_dir(folder / split, "render folder")
    record = {
        "config": relative(config_path, folder),
        "checkpoint": relative(checkpoint, folder),
        "step": int(step),
        "method": config.method_name,
        "scale": float(dataset.metadata["dataparser_scale"]),
    }
    stems = [Path(f).stem for f in dataset.image_filenames]
    todo = [i for i, s in enumerate(stems) if not (folder / split / f"{s}.npz").exists()]
    model = pipeline.model
    model.eval()
    for i in tqdm(todo, desc=f"render {split} views", unit="view"):
        camera = dataset.cameras[i : i + 1].to(model.device)
        with torch.no_grad():
            out = model.get_outputs_for_camera(camera)
        image = dataset.get_image_float32(i)
        rgb = out["rgb"].detach().cpu()
        if rgb.shape[:2] != image.shape[:2]:
            raise DataError(
                f"{dataset.image_filenames[i]}: render {tuple(rgb.shape[:2])} vs image {tuple(image.shape[:2])}"
            )
        error = (rgb - image[..., :3]).abs().mean(-1).numpy().astype(np.float32)
        z = model_z_depth(out).cpu().numpy()[..., 0] / record["scale"]  # metres
        with atomic_path(folder / split / f"{stems[i]}.npz") as tmp:
            np.savez(tmp, error=error, depth=z.astype(np.float32))
    write_json(folder / "render.json", record)
    return folder, record


def _resolve(value: str, folder: Path) -> Path:
    """A path stored by `relative` (or an absolute one) as a path usable from the current directory.

    mask.json's paths are relative to the spelled folders (io.relative without resolve): this textual join is
    their inverse even where a folder on the way is a symbolic link.
    """
    return Path(os.path.normpath(Path(folder) / value))


def model_z_depth(outputs: Dict[str, torch.Tensor]) -> torch.Tensor:
    """Rendered camera z-depth: Splatfacto's depth is z already; NeRF depth is distance along the ray."""
    depth = outputs["depth"]
    if "directions_norm" in outputs:
        return depth / outputs["directions_norm"]
    return depth


def load_renders(folder: Path, split: str, stems: List[str]) -> Tuple[List[np.ndarray], List[np.ndarray]]:
    errors, depths = [], []
    for s in stems:
        path = folder / split / f"{s}.npz"
        if not path.is_file():
            raise DataError(f"{path}: render of view {s} not found; rebuild the mask (build-mask)")
        data = np.load(path)
        errors.append(data["error"])
        depths.append(data["depth"])
    return errors, depths


def matched_masks(errors: List[np.ndarray], counts: List[int], kind: MaskKind, seed: int = 0) -> List[np.ndarray]:
    """Per frame, exactly `counts[f]` pixels: the highest errors (kind "high") or random ones (kind "random")."""
    rng = np.random.default_rng(seed)
    masks = []
    for e, n in zip(errors, counts):
        flat = np.zeros(e.size, bool)
        if n > 0:
            if kind == "high":
                flat[np.argpartition(-e.reshape(-1), n - 1)[:n]] = True
            else:
                flat[rng.choice(e.size, n, replace=False)] = True
        masks.append(flat.reshape(e.shape))
    return masks


def dim_masks(
    prior: List[np.ndarray], rendered: List[np.ndarray], target_fraction: float
) -> Tuple[List[np.ndarray], float]:
    """Static DIM proxy: |prior - rendered z| < epsilon where the prior is valid; epsilon matches the fraction."""
    diffs = [np.where(p > 0, np.abs(p - r), np.inf) for p, r in zip(prior, rendered)]
    flat = np.concatenate([d.reshape(-1) for d in diffs])
    k = int(round(target_fraction * flat.size))
    finite = np.sort(flat[np.isfinite(flat)])
    if k <= 0 or len(finite) == 0:
        return [np.zeros_like(d, bool) for d in diffs], 0.0
    k = min(k, len(finite))
    # Mask the k smallest differences; epsilon sits between the k-th and the next one.
    epsilon = float(finite[k - 1]) if k == len(finite) else float(0.5 * (finite[k - 1] + finite[k]))
    return [d < epsilon if k < len(finite) else d <= epsilon for d in diffs], epsilon


def build_mask(
    config_path: Path,
    tau: float,
    name: str,
    kind: MaskKind = "low",
    seed: int = 0,
    target_fraction: Optional[float] = None,
    prior_dir: str = DEFAULT_ALIGNED_DIR,
    key: Optional[str] = None,
) -> Dict:
    """Build one mask set from an RGB-only run and write it into the run's scene; returns mask.json's content.

    Arguments, the run's config and checkpoint and the output folders are checked before the model is loaded.
    mask.json stores its config, checkpoint and renders paths relative to its own folder (`mask_record` resolves
    them), the content hash of each mask PNG (files) and, when given, the protocol's stage `key`: a description for
    its readers. Whether a mask folder is built is the mask stage's graph record's to say (the folder's own
    manifest.json, protocol.graph.run_stage's `share`), never mask.json's."""
    check_taus((tau,), "--tau")
    if kind not in ("low", "high", "random", "dim"):
        raise DataError(f"--kind must be low, high, random or dim, got {kind!r}")
    if not name or Path(name).name != name or name in (".", ".."):
        raise DataError(f"--name {name!r}: must be a plain folder name (no slashes)")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise DataError(f"--seed must be an integer, got {seed!r}")
    if target_fraction is not None and not (isinstance(target_fraction, (int, float)) and 0 < target_fraction <= 1):
        raise DataError(f"--target-fraction must be in (0, 1], got {target_fraction!r}")
    config = read_run_config(config_path)
    run_checkpoint(config_path, config)
    scene = run_scene(config)
    out = ensure_writable_dir(scene / MASKS_DIR / name, "mask folder")
    ensure_writable_dir(scene / RENDERS_DIR, "render folder")
    if kind == "dim":
        if not (scene / prior_dir).is_dir() or not any((scene / prior_dir).glob("*.npy")):
            raise DataError(f"{scene / prior_dir}: aligned prior not found (--kind dim needs --prior-dir)")
    folder, record = render_views(config_path, "train")
    stems = sorted(p.stem for p in (folder / "train").glob("*.npz"))
    errors, rendered = load_renders(folder, "train", stems)
    low = [reliable(e, tau) for e in errors]
    counts = [int(m.sum()) for m in low]
    info: Dict = {"kind": kind, "tau": tau, "seed": seed if kind == "random" else None}
    if kind == "low":
        masks = low
    elif kind in ("high", "random"):
        masks = matched_masks(errors, counts, kind, seed)
    else:
        prior = [read_depth(scene / prior_dir / f"{s}.npy") for s in stems]
        frac = target_fraction if target_fraction is not None else sum(counts) / sum(e.size for e in errors)
        masks, epsilon = dim_masks(prior, rendered, frac)
        info.update({"target_fraction": frac, "epsilon_m": epsilon, "prior_dir": prior_dir})
    for s, m in zip(stems, masks):
        write_mask(out / f"{s}.png", m)
    for s, e in zip(stems, errors):
        write_npy(out / "errors" / f"{s}.npy", e)
    fractions = {s: float(m.mean()) for s, m in zip(stems, masks)}
    total = sum(m.size for m in masks)
    meta = {
        **info,
        "frames": fractions,
        "overall_fraction": float(sum(m.sum() for m in masks) / total),
        "low_fraction": float(sum(counts) / total),
        "n_pixels": int(total),
        "checkpoint": relative(_resolve(record["checkpoint"], folder), out),
        "config": relative(config_path, out),
        "step": record["step"],
        "renders": relative(folder, out),
        "paths_relative_to": "this file's folder",
        "files": {f"{s}.png": file_hash(out / f"{s}.png") for s in stems},
        **({"key": key} if key is not None else {}),
    }
    write_json(out / "mask.json", meta)
    return meta


def mask_record(scene: Path, name: str) -> Dict:
    """mask.json of a mask set, with its config, checkpoint and renders paths resolved against its folder."""
    folder = Path(scene) / MASKS_DIR / name
    record = read_json(folder / "mask.json")
    for key in ("config", "checkpoint", "renders"):
        if isinstance(record.get(key), str):
            record[key] = str(_resolve(record[key], folder))
    return record


def check_taus(taus, flag: str = "--taus") -> None:
    """Each tau a finite number in (0, 1] (the error e lies in [0, 1]; tau = 1 keeps every pixel)."""
    if len(taus) == 0:
        raise DataError(f"{flag}: need at least one threshold")
    for tau in taus:
        ok = not isinstance(tau, bool) and isinstance(tau, (int, float, np.number)) and np.isfinite(tau)
        if not ok or not 0 < tau <= 1:
            raise DataError(f"{flag}: {tau!r} is not a threshold in (0, 1]")


def _error_stats(err: np.ndarray, gt: np.ndarray) -> Dict[str, Optional[float]]:
    """depth_errors with None (JSON's null) for a side of the mask with no scored pixel."""
    if err.size == 0:
        return {"mae": None, "abs_rel": None, "rmse": None}
    return depth_errors(err, gt)


def split_stats(masks: List[np.ndarray], prior: List[np.ndarray], lidar: List[np.ndarray]) -> Dict:
    """The paper's mask validation of one mask set: aligned-prior error vs LiDAR inside vs outside the mask.

    Pixel level: Mann-Whitney U and Welch t on |error|, Cohen's d; frame level: Wilcoxon signed-rank and paired t
    on per-frame MAE (frames with pixels on both sides). Statistics from scipy.stats.
    """
    from scipy import stats

    err_in, err_out, gt_in, gt_out, frame_in, frame_out = [], [], [], [], [], []
    for m, p, g in zip(masks, prior, lidar):
        valid = (g > 0) & (p > 0)
        e = p.astype(np.float64) - g
        for sel, errs, gts, fr in ((valid & m, err_in, gt_in, frame_in), (valid & ~m, err_out, gt_out, frame_out)):
            errs.append(e[sel])
            gts.append(g[sel].astype(np.float64))
            fr.append(depth_errors(errs[-1], gts[-1])["mae"])  # NaN where the frame has no pixel on this side
    e_in, e_out = np.concatenate(err_in), np.concatenate(err_out)
    g_in, g_out = np.concatenate(gt_in), np.concatenate(gt_out)
    n_valid = len(e_in) + len(e_out)
    result = {
        "n_inside": int(len(e_in)),
        "n_outside": int(len(e_out)),
        "mask_fraction": float(len(e_in) / n_valid) if n_valid else None,
        **{f"{k}_in": v for k, v in _error_stats(e_in, g_in).items()},
        **{f"{k}_out": v for k, v in _error_stats(e_out, g_out).items()},
    }
    both_sides = len(e_in) and len(e_out) and result["mae_in"] > 0
    result["ratio"] = result["mae_out"] / result["mae_in"] if both_sides else None
    # None where a statistic is undefined (one side empty or too small): "n/a" in the tables and in JSON.
    result.update(
        {
            "mann_whitney_p": None,
            "welch_p": None,
            "wilcoxon_p": None,
            "paired_t_p": None,
            "cohens_d": None,
            "n_frames_paired": 0,
        }
    )
    if len(e_in) > 1 and len(e_out) > 1:
        a_in, a_out = np.abs(e_in), np.abs(e_out)
        result["mann_whitney_p"] = json_number(stats.mannwhitneyu(a_in, a_out, alternative="two-sided").pvalue)
        result["welch_p"] = json_number(stats.ttest_ind(a_in, a_out, equal_var=False).pvalue)
        pooled = np.sqrt(
            ((len(a_in) - 1) * a_in.var(ddof=1) + (len(a_out) - 1) * a_out.var(ddof=1)) / (len(a_in) + len(a_out) - 2)
        )
        result["cohens_d"] = json_number((a_out.mean() - a_in.mean()) / pooled) if pooled > 0 else None
        f_in, f_out = np.array(frame_in), np.array(frame_out)
        both = np.isfinite(f_in) & np.isfinite(f_out)
        result["n_frames_paired"] = int(both.sum())
        if both.sum() >= 2:
            result["wilcoxon_p"] = json_number(stats.wilcoxon(f_in[both], f_out[both]).pvalue)
            result["paired_t_p"] = json_number(stats.ttest_rel(f_in[both], f_out[both]).pvalue)
    return result


def validate_masks(
    scene: Path,
    mask_name: str,
    split: str = "train",
    taus: Tuple[float, ...] = VALIDATION_TAUS,
    prior_dir: str = DEFAULT_ALIGNED_DIR,
    lidar_dir: str = LIDAR_DIR,
    dim_tau: Optional[float] = None,
    config_path: Optional[Path] = None,
) -> Dict:
    """Validate the photometric mask of `mask_name`'s RGB-only model at every tau on `split`, and compare it with
    the static DIM proxy at a matched pixel fraction. Arguments are checked before anything is read.

    `config_path`: the RGB-only run (default: the one mask.json names) whose renders are thresholded."""
    scene = Path(scene)
    check_taus(taus)
    if split not in ("train", "test"):
        raise DataError(f"--split must be train or test, got {split!r}")
    if dim_tau is not None:
        check_taus((dim_tau,), "dim_tau")
    record = mask_record(scene, mask_name)
    folder = Path(record["renders"])
    config_path = Path(config_path or record["config"])
    for d in (prior_dir, lidar_dir):
        if not (scene / d).is_dir():
            raise DataError(f"{scene / d}: folder not found (validate-mask compares {prior_dir} with {lidar_dir})")
    stems = Scene.at(scene).stems(split)
    if not all((folder / split / f"{s}.npz").is_file() for s in stems):
        folder, _ = render_views(config_path, split)
    errors, rendered = load_renders(folder, split, stems)
    prior = [read_depth(scene / prior_dir / f"{s}.npy") for s in stems]
    lidar = [read_depth(scene / lidar_dir / f"{s}.npy") for s in stems]
    rows = []
    for tau in taus:
        rows.append({"tau": tau, **split_stats([reliable(e, tau) for e in errors], prior, lidar)})
    dim_tau = dim_tau if dim_tau is not None else record.get("tau", PAPER_TAU)
    photometric = [reliable(e, dim_tau) for e in errors]
    frac = float(sum(m.sum() for m in photometric) / sum(m.size for m in photometric))
    dims, epsilon = dim_masks(prior, rendered, frac)
    comparison = [
        {
            "mask": "photometric (ours)",
            "threshold": f"tau={dim_tau:g}",
            "fraction": frac,
            **split_stats(photometric, prior, lidar),
        },
        {
            "mask": "DIM proxy",
            "threshold": f"eps={epsilon:.1f}m",
            "fraction": float(sum(m.sum() for m in dims) / sum(m.size for m in dims)),
            **split_stats(dims, prior, lidar),
        },
    ]
    return {
        "split": split,
        "mask": mask_name,
        "frames": len(stems),
        "taus": rows,
        "dim_comparison": comparison,
        "epsilon_m": epsilon,
        "checkpoint": record["checkpoint"],
    }
