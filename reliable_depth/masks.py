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

Renders are cached per checkpoint in SCENE/renders/<key>/ so that several masks from one model render it once.
"""

from __future__ import annotations

import hashlib
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional, Tuple

import numpy as np
import torch
from tqdm import tqdm

from reliable_depth.data.dataparser import MASKS_DIR
from reliable_depth.io import DataError, atomic_path, read_depth, read_json, write_json, write_mask, write_npy

MaskKind = Literal["low", "high", "random", "dim"]
RENDERS_DIR = "renders"


_LOADED: Optional[Dict] = None


@contextmanager
def loads_shared() -> Iterator[None]:
    """Inside the block, `load_pipeline` loads each run once: the mask, the RGB-only evaluation and the mask's
    validation read one model instead of loading it three times (about 0.3 s a load on the GPU at 1242x375, a third
    of the pipeline's time outside training). Nothing is kept after the block, so no model stays on the GPU during
    the next training."""
    global _LOADED
    outer = _LOADED
    _LOADED = {} if outer is None else outer
    try:
        yield
    finally:
        _LOADED = outer


def _checkpoints_key(config_path: Path) -> Tuple:
    ckpts = config_path.parent / "nerfstudio_models"
    files = sorted(ckpts.glob("step-*.ckpt")) if ckpts.is_dir() else []
    return (str(config_path.resolve()), *((f.name, f.stat().st_mtime_ns) for f in files))


def load_pipeline(config_path: Path):
    """The trained pipeline of a run (either method) with its datasets, via nerfstudio's eval_setup."""
    from nerfstudio.utils.eval_utils import eval_setup

    config_path = Path(config_path)
    if not config_path.exists():
        raise DataError(f"{config_path}: run config not found")
    key = _checkpoints_key(config_path) if _LOADED is not None else None
    if key is not None and key in _LOADED:
        return _LOADED[key]
    config, pipeline, checkpoint, step = eval_setup(config_path, test_mode="test")
    loaded = (config, pipeline, Path(checkpoint), step)
    if key is not None:
        _LOADED[key] = loaded
    return loaded


def _render_key(checkpoint: Path) -> str:
    stat = checkpoint.stat()
    return hashlib.sha1(f"{checkpoint.resolve()}:{stat.st_size}:{stat.st_mtime_ns}".encode()).hexdigest()[:12]


def render_views(config_path: Path, split: str = "train") -> Tuple[Path, Dict]:
    """Render every view of `split` with a trained model; per-pixel error e and z-depth to SCENE/renders/KEY/.

    Returns (folder, record). Views already rendered for this checkpoint are reused.
    """
    config, pipeline, checkpoint, step = load_pipeline(config_path)
    dm = pipeline.datamanager
    dataset = dm.train_dataset if split == "train" else dm.eval_dataset
    scene = Path(config.pipeline.datamanager.data or config.pipeline.datamanager.dataparser.data)
    scene = scene.parent if scene.suffix == ".json" else scene
    folder = scene / RENDERS_DIR / _render_key(checkpoint)
    record = {
        "config": str(config_path),
        "checkpoint": str(checkpoint),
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


def model_z_depth(outputs: Dict[str, torch.Tensor]) -> torch.Tensor:
    """Rendered camera z-depth: Splatfacto's depth is z already; NeRF depth is distance along the ray."""
    depth = outputs["depth"]
    if "directions_norm" in outputs:
        return depth / outputs["directions_norm"]
    return depth


def load_renders(folder: Path, split: str, stems: List[str]) -> Tuple[List[np.ndarray], List[np.ndarray]]:
    errors, depths = [], []
    for s in stems:
        data = np.load(folder / split / f"{s}.npz")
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
    prior_dir: str = "depth_prior",
) -> Dict:
    """Build one mask set from an RGB-only run and write it into the run's scene; returns mask.json's content."""
    if not 0 < tau <= 1:
        raise DataError(f"tau must be in (0, 1], got {tau}")
    folder, record = render_views(config_path, "train")
    scene = folder.parent.parent
    stems = sorted(p.stem for p in (folder / "train").glob("*.npz"))
    errors, rendered = load_renders(folder, "train", stems)
    low = [e < tau for e in errors]
    counts = [int(m.sum()) for m in low]
    info: Dict = {"kind": kind, "tau": tau, "seed": seed if kind == "random" else None}
    if kind == "low":
        masks = low
    elif kind in ("high", "random"):
        masks = matched_masks(errors, counts, kind, seed)
    elif kind == "dim":
        prior = [read_depth(scene / prior_dir / f"{s}.npy") for s in stems]
        frac = target_fraction if target_fraction is not None else sum(counts) / sum(e.size for e in errors)
        masks, epsilon = dim_masks(prior, rendered, frac)
        info.update({"target_fraction": frac, "epsilon_m": epsilon, "prior_dir": prior_dir})
    else:
        raise DataError(f"unknown mask kind {kind!r}")
    out = scene / MASKS_DIR / name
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
        "checkpoint": record["checkpoint"],
        "config": record["config"],
        "step": record["step"],
        "renders": str(folder),
    }
    write_json(out / "mask.json", meta)
    return meta


def mask_record(scene: Path, name: str) -> Dict:
    return read_json(Path(scene) / MASKS_DIR / name / "mask.json")


def _error_stats(err: np.ndarray, gt: np.ndarray) -> Dict[str, float]:
    if err.size == 0:
        return {"mae": float("nan"), "abs_rel": float("nan"), "rmse": float("nan")}
    return {
        "mae": float(np.abs(err).mean()),
        "abs_rel": float((np.abs(err) / gt).mean()),
        "rmse": float(np.sqrt((err**2).mean())),
    }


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
            fr.append(np.abs(e[sel]).mean() if sel.any() else np.nan)
    e_in, e_out = np.concatenate(err_in), np.concatenate(err_out)
    g_in, g_out = np.concatenate(gt_in), np.concatenate(gt_out)
    n_valid = len(e_in) + len(e_out)
    result = {
        "n_inside": int(len(e_in)),
        "n_outside": int(len(e_out)),
        "mask_fraction": float(len(e_in) / n_valid) if n_valid else float("nan"),
        **{f"{k}_in": v for k, v in _error_stats(e_in, g_in).items()},
        **{f"{k}_out": v for k, v in _error_stats(e_out, g_out).items()},
    }
    result["ratio"] = result["mae_out"] / result["mae_in"] if len(e_in) and len(e_out) else float("nan")
    nan = float("nan")
    result.update(
        {
            "mann_whitney_p": nan,
            "welch_p": nan,
            "wilcoxon_p": nan,
            "paired_t_p": nan,
            "cohens_d": nan,
            "n_frames_paired": 0,
        }
    )
    if len(e_in) > 1 and len(e_out) > 1:
        a_in, a_out = np.abs(e_in), np.abs(e_out)
        result["mann_whitney_p"] = float(stats.mannwhitneyu(a_in, a_out, alternative="two-sided").pvalue)
        result["welch_p"] = float(stats.ttest_ind(a_in, a_out, equal_var=False).pvalue)
        pooled = np.sqrt(
            ((len(a_in) - 1) * a_in.var(ddof=1) + (len(a_out) - 1) * a_out.var(ddof=1)) / (len(a_in) + len(a_out) - 2)
        )
        result["cohens_d"] = float((a_out.mean() - a_in.mean()) / pooled) if pooled > 0 else nan
        f_in, f_out = np.array(frame_in), np.array(frame_out)
        both = np.isfinite(f_in) & np.isfinite(f_out)
        result["n_frames_paired"] = int(both.sum())
        if both.sum() >= 2:
            result["wilcoxon_p"] = float(stats.wilcoxon(f_in[both], f_out[both]).pvalue)
            result["paired_t_p"] = float(stats.ttest_rel(f_in[both], f_out[both]).pvalue)
    return result


def validate_masks(
    scene: Path,
    mask_name: str,
    split: str = "train",
    taus: Tuple[float, ...] = (0.14, 0.16, 0.18, 0.20, 0.22, 1.0),
    prior_dir: str = "depth_prior",
    lidar_dir: str = "lidar_depth",
    dim_tau: Optional[float] = None,
) -> Dict:
    """Validate the photometric mask of `mask_name`'s RGB-only model at every tau on `split`, and compare it with
    the static DIM proxy at a matched pixel fraction."""
    scene = Path(scene)
    record = mask_record(scene, mask_name)
    folder = Path(record["renders"])
    if not (folder / split).is_dir() or not any((folder / split).glob("*.npz")):
        folder, _ = render_views(Path(record["config"]), split)
    meta = read_json(scene / "transforms.json")
    key = "train_filenames" if split == "train" else "test_filenames"
    stems = [Path(f).stem for f in meta[key]]
    errors, rendered = load_renders(folder, split, stems)
    prior = [read_depth(scene / prior_dir / f"{s}.npy") for s in stems]
    lidar = [read_depth(scene / lidar_dir / f"{s}.npy") for s in stems]
    rows = []
    for tau in taus:
        rows.append({"tau": tau, **split_stats([e < tau for e in errors], prior, lidar)})
    dim_tau = dim_tau if dim_tau is not None else record.get("tau", 0.18)
    photometric = [e < dim_tau for e in errors]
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
